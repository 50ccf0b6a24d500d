"""The outliers of fly_no_gates.py's run near their exits (`python outliers_near_exit.py OUT`): lateral offset from the
exit line before and when abeam, closest approach to the destination, neighbours within 10 nm in the 5 min before."""
import json, sys, math
import numpy as np, torch
sys.path.insert(0, "/work/main")
from nftorch import load_scenario
d = sys.argv[1]
sc = load_scenario(d + "/scenarios/switzerland-20180801T0500Z-2200Z.json")
diag = json.load(open(d + "/diag.json"))
T = torch.load(d + "/traj.pt"); pos = T["pos"].numpy(); act = T["act"].numpy()
ids = list(sc.ids)
print("LoS:", diag["row"]["los_events"])
for o in diag["row"]["time_ratio_outliers"]:
    a_i = ids.index(o["id"]); a = sc.aircraft[a_i]
    ks = np.flatnonzero(act[a_i]); p = pos[a_i, ks]
    ex, ey = p[:, 0] - a.dest_x_nm, p[:, 1] - a.dest_y_nm
    h = math.radians(a.dest_heading_deg)
    along = ex*math.cos(h)+ey*math.sin(h); lat = ey*math.cos(h)-ex*math.sin(h)
    ab = np.flatnonzero(along >= 0)
    k_ab = ab[0] if len(ab) else None
    # neighbours within 10 nm in the 5 min before first abeam
    near = set()
    if k_ab is not None:
        for kk in range(max(0, k_ab - 50), k_ab + 1):
            g = ks[kk]
            others = np.flatnonzero(act[:, g]); others = others[others != a_i]
            dd = np.hypot(pos[others, g, 0] - pos[a_i, g, 0], pos[others, g, 1] - pos[a_i, g, 1])
            near |= {ids[j] for j in others[dd < 10.0]}
    # lateral offset 10 and 5 min before abeam (displacement growing?)
    def latat(m):
        return None if k_ab is None or k_ab - m < 0 else round(float(lat[k_ab - m]), 1)
    print(f"{o['id']:8s} {o['ratio']:.2f}x: lateral at abeam-10min {latat(100)}, -5min {latat(50)}, -2min {latat(20)}, abeam {latat(0)}; "
          f"min dist to dest {np.hypot(ex,ey).min():.1f} nm at {np.argmin(np.hypot(ex,ey))*0.1:.1f} of {len(ks)*0.1:.1f} min; neighbours <10 nm in the 5 min before abeam: {sorted(near)}")
