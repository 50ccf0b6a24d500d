"""Ablation: sampled against gradient-refined waypoints (and the learned proposal, when present).

    python experiments/ablation.py                       # defaults: ~8 min on 2 cores (2 workers)
    python experiments/ablation.py --quick --out /tmp/a  # tiny budget (smoke test)

Methods (rows):

    (a) sampler            the paper's sampler, ``samples`` proposals per step
    (b) sampler+refine     (a) plus ``refine_steps`` Adam steps on the softened cost (top-k plans)
    (c) sampler, same time the sampler alone with as many proposals as (b) costs in wall time
                           (calibrated in this run on the first scenario, two timed guesses)
    (d) refine only        one candidate (the warm start: previous plan shifted, nominal plan at
                           the first step) refined, no sampling
    (e) learned-30 / -300  the learned proposal of checkpoints/proposal.pt, 30 and ``samples``
                           proposals (only when the checkpoint exists)

Two measurements:

* **closed loop**: every method flies every scenario (paper3, paper6 and ``n_random`` seeded random
  encounters, seeds printed); per method: true (hard) cost per MPC step (mean, median), last
  arrival, extra path against the direct route, minimum separation, losses of separation, speed
  violations, plan time per step. Closed loops diverge, so per-step costs are not from the same
  states;
* **same states**: every method plans one step from the identical states (the states method (a)
  visited, every ``state_stride``-th step of every scenario); the per-step hard costs are then
  directly comparable (ratio to (a), win rate).

Writes ``table.md``, ``results.json`` and plots into ``--out`` and prints the table. The runs and
probes are independent and go to ``workers`` processes (one torch thread each); every run is seeded
by its configuration, so the numbers do not depend on the number of workers (only the plan times
do: with 2 workers both cores are busy).
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import fmt, init_worker, markdown_table, parse_args, run_jobs  # noqa: E402

from nftorch import MPCConfig, MPCPlanner, paper3, paper6, random_encounter  # noqa: E402
from nftorch import plots  # noqa: E402
from nftorch.io import atomic_write_text, savefig_atomic, write_result_json  # noqa: E402
from nftorch.refine import RefineConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    """Ablation of the MPC optimiser: sampler, refinement, equal-time sampler, refinement alone."""

    samples: int = 300
    """proposals per MPC step for the sampler rows"""
    refine_steps: int = 3
    """Adam steps of the refinement rows"""
    refine_top_k: int = 4
    """best sampled plans refined per step"""
    refine_lr: float = 0.3
    """refinement learning rate (logit space)"""
    n_random: int = 20
    """seeded random encounters (3-6 aircraft) besides paper3 and paper6"""
    first_seed: int = 500
    """seed of the first random encounter"""
    cost: str = "distance"
    """MPC cost of every row"""
    max_minutes: float = 90.0
    """closed-loop time cap"""
    state_stride: int = 6
    """same-state comparison: every k-th step of method (a)'s runs"""
    proposal: str = "checkpoints/proposal.pt"
    """learned proposal checkpoint (rows skipped when missing)"""
    seed: int = 0
    """planner seed"""
    workers: int = 2
    """worker processes for the runs and probes (1: all in this process)"""
    out: str = "experiments/results/ablation"
    """output directory"""
    quick: bool = False
    """tiny budget for the smoke test"""


def scenarios(args: Args):
    found = [paper3(), paper6()] if not args.quick else [paper3()]
    for k in range(args.n_random if not args.quick else 1):
        found.append(random_encounter(3 + k % 4, seed=args.first_seed + k))
    return found


def methods(args: Args, base: MPCConfig, same_time_samples: int | None) -> dict[str, MPCConfig]:
    refine = RefineConfig(steps=args.refine_steps, top_k=args.refine_top_k, lr=args.refine_lr)
    rows = {
        "(a) sampler": base,
        "(b) sampler+refine": replace(base, refine=refine),
        "(d) refine only": base.with_options(samples=1, refine=replace(refine, top_k=1)),
    }
    if same_time_samples is not None:
        rows["(c) sampler, same time"] = base.with_options(samples=same_time_samples)
    checkpoint = ROOT / args.proposal if not Path(args.proposal).is_absolute() else Path(args.proposal)
    if checkpoint.exists():
        rows["(e) learned-30"] = base.with_options(samples=30, proposal=str(checkpoint))
        rows[f"(e) learned-{base.search.samples}"] = base.with_options(proposal=str(checkpoint))
    return dict(sorted(rows.items()))


def summarise(runs) -> dict:
    costs = [i.best_cost for r in runs for i in r.plan_infos]
    finite = [c for c in costs if math.isfinite(c)]
    last = [max(v for v in r.metrics.arrival_time_min.values()) if r.metrics.all_arrived else math.nan for r in runs]
    extra = [v for r in runs for v in r.metrics.extra_path_fraction.values() if v is not None]
    steps = sum(r.mpc_steps for r in runs)
    return {
        "cost_mean": statistics.fmean(finite) if finite else math.nan,
        "cost_median": statistics.median(finite) if finite else math.nan,
        "infeasible_steps": len(costs) - len(finite),
        "fallback_steps": sum(len(r.fallback_steps) for r in runs),
        "all_arrived": sum(r.metrics.all_arrived for r in runs),
        "last_arrival_mean_min": float(np.nanmean(last)) if not all(math.isnan(v) for v in last) else math.nan,
        "extra_path_mean": statistics.fmean(extra) if extra else math.nan,
        "min_separation_nm": min(r.metrics.min_separation_nm for r in runs),
        "los": sum(r.metrics.los_count for r in runs),
        "speed_violation_mean": statistics.fmean(r.metrics.speed_violation_fraction for r in runs),
        "plan_time_per_step_s": sum(r.plan_time_s for r in runs) / max(1, steps),
        "mpc_steps": steps,
    }


def _time_per_step(config: MPCConfig, scenario) -> float:
    run = MPCPlanner(config).run(scenario, progress=False)
    return run.plan_time_s / run.mpc_steps


def calibrate_same_time(base: MPCConfig, scenario, samples: int, t_a: float, t_b: float,
                        rounds: int = 3) -> tuple[int, float]:
    """Samples per step at which the sampler alone costs (b)'s plan time ``t_b`` on ``scenario``.

    The plan time is far from proportional to the samples (per-operation overhead dominates small
    batches), so guesses are timed: the first is ``samples * t_b / t_a``, each next one a secant step
    in log-log space through the last two timings (at most x4 / 4 per step), until within 10 % of
    ``t_b`` or after ``rounds`` timings. Returns the samples and their measured time per step.
    """
    points = [(samples, t_a)]
    n = max(samples + 1, round(samples * t_b / t_a))
    for _ in range(rounds):
        t = _time_per_step(base.with_options(samples=n), scenario)
        points.append((n, t))
        if abs(t - t_b) <= 0.1 * t_b:
            break
        (n0, t0), (n1, t1) = points[-2], points[-1]
        power = math.log(t1 / t0) / math.log(n1 / n0) if n1 != n0 and t1 > 0 and t0 > 0 else 1.0
        factor = (t_b / t1) ** (1.0 / max(power, 0.25))
        n = max(samples, round(n1 * min(max(factor, 0.25), 4.0)))
    n_best, t_best = min(points[1:], key=lambda p: abs(p[1] - t_b))
    return n_best, t_best


def _run(config: MPCConfig, scenario):
    return MPCPlanner(config).run(scenario, progress=False)


def probes_from_runs(runs, stride: int) -> list[tuple]:
    """Every ``stride``-th MPC step of ``runs`` as a probe ``(scenario, state, active, previous plan)``."""
    probes = []
    for run in runs:
        states, active = run.step_states(), run.step_active()
        for k in range(0, run.mpc_steps, stride):
            probes.append((run.scenario, states[k], active[k], run.applied_z[k - 1] if k > 0 else None))
    return probes


def same_state_costs(config: MPCConfig, probes, warmup: bool = False) -> tuple[list[float], float]:
    """Best hard cost of one planning step from each probe (scenario, state, active, previous) and the
    mean plan time per step (after one untimed plan of the first probe if ``warmup``; the planner's
    generator is rewound after it, so the costs are those without warm-up)."""
    planner = MPCPlanner(config)
    if warmup:
        rng = planner.generator.get_state()
        planner.plan(*probes[0], internal=True)
        planner.generator.set_state(rng)
    costs, times = [], []
    for sc, state, active, previous in probes:
        _, info = planner.plan(sc, state, active, previous, internal=True)
        costs.append(info.best_cost)
        times.append(info.plan_time_s)
    return costs, float(np.mean(times))


def main(argv=None) -> int:
    args = parse_args(Args, argv)
    t_start = time.perf_counter()
    init_worker()  # one torch thread per process (two were 40-250x slower under load, docs/performance.md)
    if args.quick:
        args = replace(args, samples=16, refine_steps=1, refine_top_k=2, max_minutes=9.0, state_stride=2)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    horizon = MPCConfig().horizon  # also in quick mode: the committed checkpoint is trained for it
    # the paper's planner: the committed results predate the default resolver (docs/model.md)
    base = MPCConfig.paper(cost=args.cost, samples=args.samples, seed=args.seed, max_minutes=args.max_minutes,
                           horizon=horizon)
    scs = scenarios(args)
    print("scenarios:", ", ".join(s.name for s in scs))

    # calibrate (c): wall time of (b) against (a) on the first scenario

    calib_a = MPCPlanner(base).run(scs[0], progress=False)
    t_a = calib_a.plan_time_s / calib_a.mpc_steps
    calib_b = MPCPlanner(methods(args, base, None)["(b) sampler+refine"]).run(scs[0], progress=False)
    t_b = calib_b.plan_time_s / calib_b.mpc_steps
    same_time, t_c = calibrate_same_time(base, scs[0], args.samples, t_a, t_b)
    print(f"calibration: (a) {t_a:.3f} s/step, (b) {t_b:.3f} s/step -> (c) uses {same_time} samples "
          f"({t_c:.3f} s/step)")

    rows = methods(args, base, same_time)
    jobs = [(name, i) for name in rows for i in range(len(scs))]
    jobs.sort(key=lambda j: rows[j[0]].search.samples == args.samples and rows[j[0]].refine.steps == 0)  # slow first
    runs = run_jobs(_run, [(rows[n], scs[i]) for n, i in jobs], args.workers, "ablation runs", "run")
    results: dict[str, list] = {name: [None] * len(scs) for name in rows}
    for (name, i), run in zip(jobs, runs):
        results[name][i] = run

    # same-state probes from method (a)'s runs
    probes = probes_from_runs(results["(a) sampler"], args.state_stride)
    costs = run_jobs(same_state_costs, [(cfg, probes) for cfg in rows.values()], args.workers, "same-state probes",
                     "method")
    same = {name: c for name, (c, _) in zip(rows, costs)}
    ref = np.array(same["(a) sampler"])

    summary = {name: summarise(runs) for name, runs in results.items()}
    for name in rows:
        c = np.array(same[name])
        ok = np.isfinite(c) & np.isfinite(ref) & (ref > 0)
        summary[name]["same_state_cost_mean"] = float(np.mean(c[np.isfinite(c)])) if np.isfinite(c).any() else math.nan
        summary[name]["same_state_ratio_median"] = float(np.median(c[ok] / ref[ok])) if ok.any() else math.nan
        summary[name]["same_state_win_rate"] = float(np.mean(c[ok] < ref[ok] - 1e-9)) if ok.any() else math.nan
        summary[name]["samples"] = rows[name].search.samples
        summary[name]["refine_steps"] = rows[name].refine.steps

    headers = ["method", "samples", "refine", "same-state cost", "ratio to (a)", "wins vs (a)",
               "closed-loop cost/step mean", "median", "all arrived", "last arrival (min)", "extra path",
               "min sep (nm)", "LoS", "speed viol.", "fallback steps", "plan s/step"]
    table = [[name, s["samples"], s["refine_steps"], fmt(s["same_state_cost_mean"], ".1f"),
              fmt(s["same_state_ratio_median"], ".3f"), fmt(100 * s["same_state_win_rate"], ".0f") + "%",
              fmt(s["cost_mean"], ".1f"), fmt(s["cost_median"], ".1f"), f"{s['all_arrived']}/{len(scs)}",
              fmt(s["last_arrival_mean_min"], ".1f"), fmt(100 * s["extra_path_mean"], ".1f") + "%",
              fmt(s["min_separation_nm"], ".1f"), s["los"], fmt(100 * s["speed_violation_mean"], ".2f") + "%",
              s["fallback_steps"], fmt(s["plan_time_per_step_s"], ".3f")]
             for name, s in summary.items()]
    md = [
        "# Ablation: sampled against gradient-refined waypoints", "",
        f"Command: `python experiments/ablation.py{' --quick' if args.quick else ''}`; cost `{args.cost}`, "
        f"horizon {horizon}, {args.samples} samples, refinement {args.refine_steps} Adam steps on the top "
        f"{args.refine_top_k}, lr {args.refine_lr}. (c) uses {same_time} samples (calibrated on {scs[0].name}: "
        f"(a) {t_a:.3f} s/step, (b) {t_b:.3f} s/step, (c) {t_c:.3f} s/step). Same-state probes: {len(probes)} planning steps from the states (a) visited.",
        f"Wall time {(time.perf_counter() - t_start) / 60:.1f} min on {os.cpu_count()} cores, {args.workers} "
        f"worker process(es) of 1 torch thread (plan times are measured with all workers busy).",
        "", "Scenarios: " + ", ".join(s.name for s in scs), "",
        markdown_table(headers, table), "",
        "*same-state cost*: mean best hard cost of one planning step from identical states; *ratio to (a)*: "
        "median of the per-state ratio; *wins*: share of states where the method found a strictly lower cost. "
        "Closed-loop columns average over all MPC steps of all scenarios (different states per method).", "",
    ]
    atomic_write_text(out / "table.md", "\n".join(md) + "\n")
    per_scenario = {name: [{"scenario": r.scenario.name, "all_arrived": r.metrics.all_arrived,
                            "last_arrival_min": max(r.metrics.arrival_time_min.values(), default=None)
                            if r.metrics.all_arrived else None,
                            "not_arrived": [a for a, t in r.metrics.arrival_time_min.items() if t is None],
                            "min_separation_nm": r.metrics.min_separation_nm, "mpc_steps": r.mpc_steps,
                            "fallback_steps": len(r.fallback_steps)} for r in runs]
                    for name, runs in results.items()}
    write_result_json(out / "results.json", {"args": vars(args), "summary": summary, "same_state": same,
                                             "per_scenario": per_scenario,
                                             "scenarios": [s.name for s in scs],
                                             "calibration": {"a_s_per_step": t_a, "b_s_per_step": t_b,
                                                             "c_samples": same_time, "c_s_per_step": t_c},
                                             "wall_s": time.perf_counter() - t_start})

    fig = Figure(figsize=(9, 4.5), layout="constrained")
    ax = fig.add_subplot()
    names = list(rows)
    data = [np.array(same[n])[np.isfinite(same[n])] for n in names]
    ax.boxplot(data, tick_labels=names, showfliers=False)
    ax.set_ylabel(f"best hard cost of one step, same states ({args.cost}, nm)")
    ax.set_title("Per-step cost from identical states")
    ax.tick_params(axis="x", rotation=20)
    savefig_atomic(fig, out / "same_state_costs.png")
    plots.plot_comparison_trajectories([(n, results[n][0].trajectory) for n in names], scs[0],
                                       out / f"trajectories_{scs[0].name}.png")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
