"""The flattened day flown by nftorch without exit gates (run from a worktree at 5e0dabb: `PYTHONPATH=WT python fly_no_gates.py OUT`, cwd WT): saves the trajectory and the outliers for outliers_near_exit.py and outliers_no_gate.py (`python outliers_no_gate.py OUT outliers_no_gate.png`)."""
import sys, json, math, time, warnings, pickle
sys.path.insert(0, "experiments")
import torch
torch.set_num_threads(1)
import numpy as np
from dataclasses import replace
from nftorch import MPCConfig, MPCPlanner
from nftorch.adsb.importer import import_adsb_window
import recorded_day as rd

out = sys.argv[1]
gate = sys.argv[2] if len(sys.argv) > 2 else None
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    kw = {} if gate is None else {"exit_gate_nm": float(gate)}
    win = import_adsb_window("switzerland", "2018-08-01T05:00", "2018-08-01T22:00", out + "/scenarios", layer=(340, 380), **kw)
sc = win.scenario
minutes = math.ceil(max(f.destination_min for f in win.flights) + 60.0)
cfg = MPCConfig(seed=0)
t0 = time.perf_counter()
run = MPCPlanner(replace(cfg, max_minutes=minutes)).run(sc, progress=False)
wall = time.perf_counter() - t0
traj = run.trajectory
rec = rd.measure(win, rd.recorded_trajectory(win, cfg.model.dt_min), None)
row = rd.measure(win, traj, rec)
print("wall", wall, "los", row["los_pairs"], row["closest_nm"], "over1.3", row["time_ratio_over_1_3"], row["time_ratio_max"], flush=True)
pos = traj.positions_nm[0].numpy().astype(np.float32)
act = traj.active[0].numpy()
ids = list(sc.ids)
keep = {o["id"] for o in row["time_ratio_outliers"]}
idx = [ids.index(i) for i in keep]
np.savez_compressed(out + "/outliers.npz", idx=np.array(idx), pos=pos[idx], act=act[idx])
torch.save({"pos": torch.from_numpy(pos), "act": torch.from_numpy(act)}, out + "/traj.pt")
json.dump({"wall": wall, "plan_s_per_step": run.plan_time_s / max(1, run.mpc_steps), "steps": run.mpc_steps,
           "row": {k: v for k, v in row.items() if k not in ("flight_time_min", "path_length_nm", "fuel_kg")},
           "flight": row["flight_time_min"], "path": row["path_length_nm"]},
          open(out + "/diag.json", "w"), indent=1, default=str)
