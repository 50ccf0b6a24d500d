"""Eq. (11)'s p_i on theta_i, on theta_id, or forward only: pure NF under the paper's on-board loop.

    PYTHONPATH=. python experiments/p_axis.py [MINUTES]     # 300 by default, ~25 s on one core

Prints, per encounter (paper3, paper6, random-8-s1) and variant, the minimum speed (negative: flown
backwards), the minimum separation and the arrival times (docs/model.md, control law, item 3).
"""
import sys, time, torch
from nftorch.physics.control import ControlGains
from nftorch.scenario import resolve_scenario
from nftorch.simulation import ModelConfig, simulate

VARIANTS = {
    "forward_only": ControlGains(k_theta=1.0),
    "p on theta_i (printed formula)": ControlGains(k_theta=1.0, forward_only=False),
    "p on theta_id (printed prose)": ControlGains(k_theta=1.0, forward_only=False, p_axis="desired"),
}
minutes = float(sys.argv[1]) if len(sys.argv) > 1 else 300.0
for name in ("paper3", "paper6", "random-8-s1"):
    sc = resolve_scenario(name)
    out = {}
    for label, gains in VARIANTS.items():
        t = time.time()
        res = simulate(sc, minutes, ModelConfig.paper(gains=gains))
        tr, m = res.trajectory, res.metrics
        u = tr.speeds_kt[0]
        act = tr.active[0]
        umin = float(torch.where(act, u, torch.full_like(u, float("inf"))).min())
        arr = [None if v is None else round(v, 1) for v in m.arrival_time_min.values()]
        out[label] = arr
        print(f"{name:12s} {label:32s} min speed {umin:7.1f} kt  backwards {'yes' if umin < 0 else 'no '}  "
              f"min sep {m.min_separation_nm:6.1f} nm  arrivals {arr}  ({time.time() - t:.1f}s)", flush=True)
    print(f"{name:12s} theta_id arrivals == forward_only arrivals: {out['p on theta_id (printed prose)'] == out['forward_only']}")
