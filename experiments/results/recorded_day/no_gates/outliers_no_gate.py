"""The flattened day's nine aircraft above 1.3x their direct time without exit gates (nftorch at 5e0dabb,
before windows had exit gates, planner seed 0; the run of fly_no_gates.py): each one's track near its exit, its destination and the 5 nm gate it now has."""
import json, sys, math
import numpy as np, torch
sys.path.insert(0, "/work/main")
from matplotlib.figure import Figure
from nftorch import load_scenario
d, out = sys.argv[1], sys.argv[2]
sc = load_scenario(d + "/scenarios/switzerland-20180801T0500Z-2200Z.json")
diag = json.load(open(d + "/diag.json"))
T = torch.load(d + "/traj.pt"); pos = T["pos"].numpy(); act = T["act"].numpy()
ids = list(sc.ids)
fig = Figure(figsize=(10.5, 10.5), layout="constrained")
for n, o in enumerate(diag["row"]["time_ratio_outliers"]):
    ax = fig.add_subplot(3, 3, n + 1)
    a_i = ids.index(o["id"]); a = sc.aircraft[a_i]
    ks = np.flatnonzero(act[a_i]); p = pos[a_i, ks]
    ax.plot(p[:, 0], p[:, 1], lw=1.0, color="C0", label="flown (no gate)")
    ax.plot(p[0, 0], p[0, 1], "o", color="C0", ms=3)
    # neighbours' tracks over the same time, within 30 nm of the destination
    for j in range(sc.n_aircraft):
        if j == a_i: continue
        kk = ks[act[j, ks]]
        if len(kk) == 0: continue
        q = pos[j, kk]
        close = np.hypot(q[:, 0] - a.dest_x_nm, q[:, 1] - a.dest_y_nm) < 30
        if close.any():
            ax.plot(q[close, 0], q[close, 1], lw=0.5, color="0.6")
    h = math.radians(a.dest_heading_deg); c, s = math.cos(h), math.sin(h)
    ax.plot([a.dest_x_nm - 5 * s, a.dest_x_nm + 5 * s], [a.dest_y_nm + 5 * c, a.dest_y_nm - 5 * c], color="C3", lw=2,
            label="5 nm exit gate")
    ax.add_patch(__import__("matplotlib.patches", fromlist=["Circle"]).Circle((a.dest_x_nm, a.dest_y_nm), 2.0, fill=False, color="C3", lw=0.8))
    ax.plot([a.x_nm, a.dest_x_nm], [a.y_nm, a.dest_y_nm], ls=":", color="k", lw=0.6, label="direct")
    ax.set_xlim(a.dest_x_nm - 35, a.dest_x_nm + 35); ax.set_ylim(a.dest_y_nm - 35, a.dest_y_nm + 35)
    ax.set_aspect("equal"); ax.set_title(f"{o['id']}: {o['ratio']:.2f}x ({o['flight_min']:.0f} of {o['direct_min']:.0f} min)", fontsize=9)
    ax.tick_params(labelsize=7)
    if n == 0: ax.legend(fontsize=6, loc="best")
fig.suptitle("Flattened day, nftorch without exit gates: the 9 aircraft above 1.3x, near their exits (grey: traffic within 30 nm)", fontsize=9)
fig.savefig(out, dpi=60)
print("wrote", out)
