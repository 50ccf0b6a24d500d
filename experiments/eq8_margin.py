"""Eq. (8)'s premise, M > |sum_j grad_i Phi_j . J_i|, measured along executed runs (issue 15).

    PYTHONPATH=. python experiments/eq8_margin.py     # ~1.5 min on one core

Prints nftorch.metrics.eq8_margin for pure-NF runs (300 min) and the paper preset's MPC under
cost (13), seed 0, on paper3 and paper6, for three field couplings (docs/model.md, law item 4).
"""
import torch
from nftorch.metrics import eq8_margin
from nftorch.physics.field import FieldParams
from nftorch.planner import MPCPlanner, MPCConfig
from nftorch.scenario import resolve_scenario
from nftorch.simulation import ModelConfig, build_closed_loop, simulate
models = {"sensing (paper preset)": ModelConfig.paper(),
          "product": ModelConfig.paper(field=FieldParams(coupling="product", boundary_range=None)),
          f"default (d_s = {ModelConfig().field.sensing_range * 300:g} nm)": ModelConfig()}
for name in ("paper3", "paper6"):
    sc = resolve_scenario(name)
    for label, model in models.items():
        loop = build_closed_loop(sc, model, torch.float64)
        r = simulate(sc, 300.0, model)
        print(name, "pure NF", label, eq8_margin(r.trajectory, loop), flush=True)
        if name == "paper3" or label.startswith("sensing"):
            r = MPCPlanner(MPCConfig.paper(model=model)).run(sc)
            print(name, "MPC (13) seed 0", label, eq8_margin(r.trajectory, loop), flush=True)
