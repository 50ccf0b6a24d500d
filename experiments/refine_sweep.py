"""Cost against plan time: more samples, or more refinement? (a sweep beside the ablation)

    python experiments/refine_sweep.py                       # the default resolver (issue 34)
    python experiments/refine_sweep.py --preset paper        # issue 5's sweep: ~6 min on 2 cores
    python experiments/refine_sweep.py --quick --out /tmp/s  # tiny budget (smoke test)

Every configuration plans one MPC step from the same states: those the plain sampler (the first of
``samples``) visits in closed loop on the preset's encounters (the ablation's: ``--preset default``
its dense and N = 20-30 encounters, ``--preset paper`` paper3, paper6 and ``n_random`` seeded random
encounters; every ``state_stride``-th step), exactly as the ablation's same-state probes. Two
families:

    sampler        ``samples`` (paper: {300, 1000, 3000, 10000}; default: {60, 120, 240, 480} in
                   the default's rounds of 30), no refinement
    refine s/k     the first sample count, then ``s`` Adam steps on the top ``k`` sampled plans
                   (paper: s in {1, 3, 10}, k in {1, 4, 16}, every step; default: s in {1, 3, 6},
                   k in {1, 4}, on the steps ``refine_when`` names)

Per configuration: median ratio of the best hard cost to the 300-sample sampler's on the same
state, the share of states where it is strictly lower, and the mean plan time per step. Writes
``table.md``, ``results.json`` and ``pareto.png`` (cost ratio against plan time) into ``--out``.
Probes go to ``workers`` processes of one torch thread each (plan times are measured with all
workers busy).
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation import _rounds, _run, probes_from_runs, same_state_costs, scenarios  # noqa: E402
from common import fmt, git_commit, init_worker, markdown_table, parse_args, run_jobs  # noqa: E402

from nftorch import MPCConfig, MPCPlanner  # noqa: E402
from nftorch.io import atomic_write_text, savefig_atomic, write_result_json  # noqa: E402
from nftorch.refine import RefineConfig  # noqa: E402


PRESET_GRIDS = {  # samples, refine steps, top-k, lr of each preset
    "paper": ("300,1000,3000,10000", "1,3,10", "1,4,16", 0.3),
    "default": ("60,120,240,480", "1,3,6", "1,4", 0.1),
}


@dataclass
class Args:
    """Same-state sweep of sample counts and refinement budgets (steps x top-k)."""

    preset: str = "default"
    """planner: default (MPCConfig()) or paper (MPCConfig.paper), see ablation.py"""
    encounters: str = ""
    """comma-separated scenario names; empty: the preset's set (ablation.py)"""
    samples: str = ""
    """sample counts of the sampler-only family, the first the baseline and the refined rows' base (empty: the preset's)"""
    refine_steps: str = ""
    """Adam steps of the refinement family (empty: the preset's)"""
    refine_top_k: str = ""
    """top-k plans refined (empty: the preset's)"""
    refine_lr: float = 0.0
    """refinement learning rate in logit space (0: the preset's)"""
    refine_when: str = "manoeuvre"
    """steps refined (default preset; the paper preset refines every step)"""
    n_random: int = 20
    """paper preset: seeded random encounters (3-6 aircraft) besides paper3 and paper6"""
    first_seed: int = 500
    """paper preset: seed of the first random encounter"""
    cost: str = ""
    """MPC cost (empty: the preset's)"""
    max_minutes: float = 0.0
    """closed-loop time cap of the runs that provide the states (0: the preset's)"""
    state_stride: int = 6
    """every k-th MPC step of the baseline's runs is a probe"""
    seed: int = 0
    """planner seed"""
    workers: int = 2
    """worker processes (1: all in this process)"""
    out: str = ""
    """output directory (empty: the preset's committed results, experiments/results/refine_sweep/default or, for the
    paper preset, experiments/results/refine_sweep)"""
    quick: bool = False
    """tiny budget for the smoke test"""


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def main(argv=None) -> int:
    args = parse_args(Args, argv)
    t_start = time.perf_counter()
    init_worker()
    if args.preset not in PRESET_GRIDS:
        raise SystemExit(f"--preset must be one of {sorted(PRESET_GRIDS)}, got {args.preset!r}")
    grid = PRESET_GRIDS[args.preset]
    paper = args.preset == "paper"
    args = replace(args, samples=args.samples or grid[0], refine_steps=args.refine_steps or grid[1],
                   refine_top_k=args.refine_top_k or grid[2], refine_lr=args.refine_lr or grid[3],
                   refine_when="always" if paper else args.refine_when, cost=args.cost or ("distance" if paper else "detour"),
                   max_minutes=args.max_minutes or (90.0 if paper else 240.0),
                   out=args.out or ("experiments/results/refine_sweep" + ("" if paper else "/default")))
    if args.quick:
        args = replace(args, samples="16,64", refine_steps="1,2", refine_top_k="1,2", max_minutes=15.0, state_stride=2,
                       encounters=args.encounters or ("" if paper else "traffic-4-s7000"))
    samples, steps, top_ks = _ints(args.samples), _ints(args.refine_steps), _ints(args.refine_top_k)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # the preset's planner, as the ablation whose states it replans from
    if paper:
        base = MPCConfig.paper(cost=args.cost, samples=samples[0], seed=args.seed, max_minutes=args.max_minutes,
                               horizon=3 if args.quick else MPCConfig().horizon)
    else:
        base = MPCConfig(cost=args.cost, seed=args.seed, max_minutes=args.max_minutes).with_options(
            samples=samples[0], search_rounds=_rounds(samples[0]))
    scs = scenarios(args)
    print("scenarios:", ", ".join(s.name for s in scs))
    runs = run_jobs(_run, [(base, sc) for sc in scs], args.workers, "baseline runs", "run")
    probes = probes_from_runs(runs, args.state_stride)

    configs: dict[str, tuple[str, MPCConfig]] = {}
    for n in samples:
        configs[f"sampler {n}"] = ("sampler", base.with_options(samples=n) if paper else
                                   base.with_options(samples=n, search_rounds=_rounds(n)))
    for s in steps:
        for k in top_ks:
            refine = RefineConfig(steps=s, top_k=k, lr=args.refine_lr, when=args.refine_when)
            configs[f"refine {s}x top-{k}"] = ("refine", replace(base, refine=refine))
    order = sorted(configs, key=lambda name: -configs[name][1].search.samples)  # the biggest batches first
    done = dict(zip(order, run_jobs(same_state_costs, [(configs[n][1], probes, True) for n in order], args.workers,
                                    "configurations", "config")))
    ref = np.array(done[f"sampler {samples[0]}"][0])
    rows = []
    for name, (family, cfg) in configs.items():
        c, t = np.array(done[name][0]), done[name][1]
        ok = np.isfinite(c) & np.isfinite(ref) & (ref > 0)
        rows.append({"name": name, "family": family, "samples": cfg.search.samples, "refine_steps": cfg.refine.steps,
                     "top_k": cfg.refine.top_k if cfg.refine.steps else 0,
                     "ratio_median": float(np.median(c[ok] / ref[ok])) if ok.any() else math.nan,
                     "ratio_mean": float(np.mean(c[ok] / ref[ok])) if ok.any() else math.nan,
                     "win_rate": float(np.mean(c[ok] < ref[ok] - 1e-9)) if ok.any() else math.nan,
                     "infeasible": int(np.sum(~np.isfinite(c))), "plan_s_per_step": t})

    headers = ["configuration", "samples", "Adam steps", "top-k", "median cost ratio", "mean ratio", "wins",
               "infeasible", "plan s/step"]
    table = [[r["name"], r["samples"], r["refine_steps"], r["top_k"], fmt(r["ratio_median"], ".3f"),
              fmt(r["ratio_mean"], ".3f"), fmt(100 * r["win_rate"], ".0f") + "%", r["infeasible"],
              fmt(r["plan_s_per_step"], ".3f")] for r in rows]
    md = [
        f"# Refinement sweep ({args.preset} preset): cost against plan time, same states", "",
        f"Command: `python experiments/refine_sweep.py{' --quick' if args.quick else ''} --preset {args.preset}` at "
        f"{git_commit() or 'unknown'}; cost `{args.cost}`, horizon {base.horizon}, refinement lr {args.refine_lr} on {args.refine_when} "
        f"steps. {len(probes)} probes: one MPC step in {args.state_stride} "
        f"of the {samples[0]}-sample sampler's closed-loop runs on {len(scs)} scenarios "
        f"({', '.join(sc.name for sc in scs)}). Ratios are to the "
        f"{samples[0]}-sample sampler on the same state (lower is better); *wins*: strictly lower. Wall time "
        f"{(time.perf_counter() - t_start) / 60:.1f} min on {os.cpu_count()} cores, {args.workers} worker "
        "process(es) of 1 torch thread (plan times measured with all workers busy).", "",
        markdown_table(headers, table), "",
    ]
    atomic_write_text(out / "table.md", "\n".join(md) + "\n")
    write_result_json(out / "results.json", {"args": vars(args), "rows": rows, "probes": len(probes),
                                             "scenarios": [s.name for s in scs],
                                             "costs": {n: done[n][0] for n in configs},
                                             "wall_s": time.perf_counter() - t_start})

    fig = Figure(figsize=(7.5, 4.8), layout="constrained")
    ax = fig.add_subplot()
    sam = [r for r in rows if r["family"] == "sampler"]
    ax.plot([r["plan_s_per_step"] for r in sam], [r["ratio_median"] for r in sam], "o-", color="tab:blue",
            label="sampler only (samples)")
    for r in sam:
        ax.annotate(str(r["samples"]), (r["plan_s_per_step"], r["ratio_median"]), textcoords="offset points",
                    xytext=(4, 4), fontsize=8, color="tab:blue")
    for k, colour in zip(top_ks, ("tab:orange", "tab:green", "tab:red", "tab:purple")):
        ref_rows = [r for r in rows if r["family"] == "refine" and r["top_k"] == k]
        ax.plot([r["plan_s_per_step"] for r in ref_rows], [r["ratio_median"] for r in ref_rows], "s--",
                color=colour, label=f"{samples[0]} samples + refine top-{k} (Adam steps)")
        for r in ref_rows:
            ax.annotate(str(r["refine_steps"]), (r["plan_s_per_step"], r["ratio_median"]),
                        textcoords="offset points", xytext=(4, -10), fontsize=8, color=colour)
    ax.set_xscale("log")
    ax.set_xlabel("plan time per MPC step (s, log)")
    ax.set_ylabel(f"median best-cost ratio to sampler {samples[0]}")
    ax.set_title("Same states: more samples or more refinement?")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    savefig_atomic(fig, out / "pareto.png")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
