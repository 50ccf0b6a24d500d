"""Ablation: sampled against gradient-refined waypoints (and the learned proposal, when present).

    python experiments/ablation.py                           # the default resolver (issue 34), long
    python experiments/ablation.py --preset paper            # issue 5's ablation on the paper planner
    python experiments/ablation.py --quick --out /tmp/a      # tiny budget (smoke test)

Methods (rows), all built on the preset's planner (``--preset default``: ``MPCConfig()``, the
flyable vehicle with its local search, rounds and repair; ``--preset paper``: ``MPCConfig.paper``):

    (a) sampler              ``samples`` proposals per step
    (b) sampler+refine       (a) plus ``refine_steps`` Adam steps on the softened cost (top-k
                             plans), on the steps ``refine_when`` names
    (c) sampler, same time   the sampler alone with as many proposals as (b) costs in wall time
                             (calibrated in this run on the first scenario, two timed guesses)
    (d) refine only          paper preset: one candidate (the warm start) refined, no sampling;
        fewer + refine       default preset: ``refined_samples`` proposals (in the default's rounds) and
                             (b)'s refinement, near (a)'s plan time
    (e) learned-30 / -300    the learned proposal of ``--proposal``, 30 and ``samples`` proposals
                             (only when the checkpoint exists and was trained for the preset's
                             planner; a refused checkpoint is named in the table)

Every method flies every scenario with every planner seed of ``--seeds`` (paired: the same
encounters and seeds for every row); the jobs of one encounter and seed are queued together, so the
rows' plan times see the same load.

Two measurements:

* **closed loop**: per method: true (hard) cost per MPC step (mean, median), last arrival, extra
  path against the direct route (mean over aircraft, and the median over the aircraft of the
  N <= 30 encounters), minimum separation, losses of separation, speed violations, fallback steps
  (all, and on the N > 30 encounters and rings), plan time per step, and the paired share of
  encounter-seed runs whose mean extra path is below (a)'s. Closed loops diverge, so per-step
  costs are not from the same states;
* **same states**: every method plans one step from the identical states (the states method (a)
  visited with the first seed, every ``state_stride``-th step of every scenario); the per-step hard
  costs are then directly comparable (ratio to (a), win rate).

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
from common import fmt, git_commit, init_worker, markdown_table, parse_args, run_jobs  # noqa: E402

from nftorch import MPCConfig, MPCPlanner, paper3, paper6, random_encounter  # noqa: E402
from nftorch import plots  # noqa: E402
from nftorch.io import atomic_write_text, savefig_atomic, write_result_json  # noqa: E402
from nftorch.refine import RefineConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


#: the default preset's encounters: the traffic benchmark's seed 7000 (fresh: nothing was tuned on
#: them) at N = 20-30 and in its density family, and a ring of its dense family
DEFAULT_ENCOUNTERS = "traffic-20-s7000,traffic-25-s7000,traffic-30-s7000,traffic-40-s7000,traffic-60-s7000,ring-32"
PRESETS = ("default", "paper")
#: the default preset's refinement, chosen on tuning encounters traffic-20..30 at seeds 7100-7113 (docs/history.md)
DEFAULT_REFINE = dict(top_k=4, lr=0.1)
PAPER_REFINE = dict(top_k=4, lr=0.3)


@dataclass
class Args:
    """Ablation of the MPC optimiser: sampler, refinement, equal-time sampler, fewer samples refined."""

    preset: str = "default"
    """planner the rows are built on: default (MPCConfig(): flyable vehicle, local search, repair) or paper"""
    encounters: str = ""
    """comma-separated scenario names; empty: the preset's set (default: DEFAULT_ENCOUNTERS; paper:
    paper3, paper6 and n_random random encounters)"""
    seeds: str = "0,1"
    """planner seeds: every method flies every encounter with each (paired)"""
    samples: int = 0
    """proposals per MPC step for the sampler rows (0: the preset's, default 60, paper 300)"""
    refine_steps: int = 3
    """Adam steps of the refinement rows"""
    refine_top_k: int = 0
    """best sampled plans refined per step (0: the preset's, 4)"""
    refine_lr: float = 0.0
    """refinement learning rate in logit space (0: the preset's, default 0.1, paper 0.3)"""
    refine_when: str = "manoeuvre"
    """steps refined (always, manoeuvre, fallback; the paper preset refines always)"""
    refined_samples: int = 30
    """default preset, row (d): proposals per step before (b)'s refinement (in the default's round size)"""
    n_random: int = 20
    """paper preset: seeded random encounters (3-6 aircraft) besides paper3 and paper6"""
    first_seed: int = 500
    """paper preset: seed of the first random encounter"""
    cost: str = ""
    """MPC cost of every row (empty: the preset's, default detour, paper distance)"""
    max_minutes: float = 0.0
    """closed-loop time cap (0: the preset's, default 240, paper 90)"""
    state_stride: int = 6
    """same-state comparison: every k-th step of method (a)'s runs"""
    proposal: str = "checkpoints/proposal.pt"
    """learned proposal checkpoint (rows skipped when missing or trained for another planner)"""
    workers: int = 2
    """worker processes for the runs and probes (1: all in this process)"""
    out: str = ""
    """output directory (empty: the preset's committed results, experiments/results/ablation/default or, for the
    paper preset, experiments/results/ablation)"""
    quick: bool = False
    """tiny budget for the smoke test"""


def resolved(args: Args) -> Args:
    """``args`` with the preset's values for the options left at 0 / empty (and the quick budget)."""
    from nftorch.errors import ConfigError

    if args.preset not in PRESETS:
        raise ConfigError(f"--preset must be one of {PRESETS}, got {args.preset!r}")
    paper = args.preset == "paper"
    refine = PAPER_REFINE if paper else DEFAULT_REFINE
    args = replace(args, refine_top_k=args.refine_top_k or refine["top_k"], refine_lr=args.refine_lr or refine["lr"],
                   cost=args.cost or ("distance" if paper else "detour"),
                   samples=args.samples or (MPCConfig.paper() if paper else MPCConfig()).search.samples,
                   max_minutes=args.max_minutes or (90.0 if paper else 240.0),
                   refine_when="always" if paper else args.refine_when,
                   out=args.out or ("experiments/results/ablation" + ("" if paper else "/default")))
    if args.quick:
        args = replace(args, samples=16, refined_samples=8, refine_steps=1, refine_top_k=min(args.refine_top_k, 2),
                       max_minutes=9.0, state_stride=2, seeds=args.seeds.split(",")[0],
                       encounters=args.encounters or ("" if paper else "traffic-4-s7000"))
    return args


def scenarios(args: Args):
    if args.encounters:
        from nftorch.scenario import resolve_scenario

        return [resolve_scenario(name.strip()) for name in args.encounters.split(",") if name.strip()]
    if args.preset == "default":
        return scenarios(replace(args, encounters=DEFAULT_ENCOUNTERS))
    found = [paper3(), paper6()] if not args.quick else [paper3()]
    for k in range(args.n_random if not args.quick else 1):
        found.append(random_encounter(3 + k % 4, seed=args.first_seed + k))
    return found


def base_config(args: Args, seed: int) -> MPCConfig:
    """The preset's planner with ``args``' samples, cost, seed and time cap."""
    horizon = MPCConfig().horizon  # also in quick mode: the committed checkpoints are trained for it
    if args.preset == "paper":
        return MPCConfig.paper(cost=args.cost, samples=args.samples, seed=seed, max_minutes=args.max_minutes,
                               horizon=horizon)
    return MPCConfig(cost=args.cost, seed=seed, max_minutes=args.max_minutes).with_options(samples=args.samples)


def _rounds(samples: int) -> int:
    """The default search's rounds for ``samples`` proposals: rounds of its own size (30: 2 for 60), at least 1."""
    search = MPCConfig().search
    return max(1, min(samples, round(samples * search.rounds / search.samples)))


def learned_rows(args: Args, base: MPCConfig) -> tuple[dict[str, MPCConfig], str | None]:
    """Rows (e), or none and why: the checkpoint is missing or refused by the preset's planner."""
    from nftorch.errors import ConfigError
    from nftorch.proposals import make_proposal

    checkpoint = ROOT / args.proposal if not Path(args.proposal).is_absolute() else Path(args.proposal)
    if not checkpoint.exists():
        return {}, f"no checkpoint at {args.proposal}"
    try:
        make_proposal(str(checkpoint), base)
    except ConfigError as err:
        return {}, str(err).splitlines()[0]
    return {"(e) learned-30": base.with_options(samples=30, proposal=str(checkpoint)),
            f"(e) learned-{base.search.samples}": base.with_options(proposal=str(checkpoint))}, None


def sampler_config(args: Args, base: MPCConfig, samples: int) -> MPCConfig:
    """The sampler alone with ``samples`` proposals a step: row (c), and what its calibration times. The
    default preset searches them in rounds of its own size (:func:`_rounds`)."""
    options = dict(samples=samples)
    if args.preset == "default":
        options["search_rounds"] = _rounds(samples)
    return base.with_options(**options)


def methods(args: Args, base: MPCConfig, same_time_samples: int | None) -> dict[str, MPCConfig]:
    refine = RefineConfig(steps=args.refine_steps, top_k=args.refine_top_k, lr=args.refine_lr, when=args.refine_when)
    rows = {"(a) sampler": base, "(b) sampler+refine": replace(base, refine=refine)}
    if args.preset == "paper":
        rows["(d) refine only"] = base.with_options(samples=1, refine=replace(refine, top_k=1))
    else:
        rows["(d) fewer + refine"] = base.with_options(samples=args.refined_samples,
                                                       search_rounds=_rounds(args.refined_samples), refine=refine)
    if same_time_samples is not None:
        rows["(c) sampler, same time"] = sampler_config(args, base, same_time_samples)
    rows.update(learned_rows(args, base)[0])
    return dict(sorted(rows.items()))


def _dense(scenario) -> bool:
    """An encounter of the dense family: more than 30 aircraft, or a ring."""
    return scenario.n_aircraft > 30 or scenario.name.startswith("ring")


def _mean_extra(run) -> float:
    values = [v for v in run.metrics.extra_path_fraction.values() if v is not None]
    return statistics.fmean(values) if values else math.nan


def summarise(runs) -> dict:
    costs = [i.best_cost for r in runs for i in r.plan_infos]
    finite = [c for c in costs if math.isfinite(c)]
    last = [max(v for v in r.metrics.arrival_time_min.values()) if r.metrics.all_arrived else math.nan for r in runs]
    extra = [v for r in runs for v in r.metrics.extra_path_fraction.values() if v is not None]
    small = [v for r in runs if not _dense(r.scenario) for v in r.metrics.extra_path_fraction.values() if v is not None]
    steps = sum(r.mpc_steps for r in runs)
    return {
        "cost_mean": statistics.fmean(finite) if finite else math.nan,
        "cost_median": statistics.median(finite) if finite else math.nan,
        "infeasible_steps": len(costs) - len(finite),
        "fallback_steps": sum(len(r.fallback_steps) for r in runs),
        "fallback_steps_dense": sum(len(r.fallback_steps) for r in runs if _dense(r.scenario)),
        "all_arrived": sum(r.metrics.all_arrived for r in runs),
        "last_arrival_mean_min": float(np.nanmean(last)) if not all(math.isnan(v) for v in last) else math.nan,
        "extra_path_mean": statistics.fmean(extra) if extra else math.nan,
        "extra_path_median_small": statistics.median(small) if small else math.nan,
        "min_separation_nm": min(r.metrics.min_separation_nm for r in runs),
        "los": sum(r.metrics.los_count for r in runs),
        "speed_violation_mean": statistics.fmean(r.metrics.speed_violation_fraction for r in runs),
        "plan_time_per_step_s": sum(r.plan_time_s for r in runs) / max(1, steps),
        "refined_steps": sum(i.refined for r in runs for i in r.plan_infos),
        "nonfinite_grads": sum(i.nonfinite_grads for r in runs for i in r.plan_infos),
        "mpc_steps": steps,
    }


def _time_per_step(config: MPCConfig, scenario) -> float:
    run = MPCPlanner(config).run(scenario, progress=False)
    return run.plan_time_s / run.mpc_steps


def calibrate_same_time(args: Args, base: MPCConfig, scenario, samples: int, t_a: float, t_b: float,
                        rounds: int = 3) -> tuple[int, float]:
    """Samples per step at which the sampler alone (row (c), :func:`sampler_config`) costs (b)'s plan time
    ``t_b`` on ``scenario``.

    The plan time is far from proportional to the samples (per-operation overhead dominates small
    batches), so guesses are timed: the first is ``samples * t_b / t_a``, each next one a secant step
    in log-log space through the last two timings (at most x4 / 4 per step), until within 10 % of
    ``t_b`` or after ``rounds`` timings. Returns the samples and their measured time per step.
    """
    points = [(samples, t_a)]
    n = max(samples + 1, round(samples * t_b / t_a))
    for _ in range(rounds):
        t = _time_per_step(sampler_config(args, base, n), scenario)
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
    argv = list(sys.argv[1:] if argv is None else argv)
    args = resolved(parse_args(Args, argv))
    t_start = time.perf_counter()
    init_worker()  # one torch thread per process (two were 40-250x slower under load, docs/performance.md)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = [int(v) for v in args.seeds.split(",") if v.strip()]
    if not seeds:
        raise SystemExit("--seeds names no planner seed")
    base = base_config(args, seeds[0])
    scs = scenarios(args)
    print(f"preset {args.preset}; scenarios: {', '.join(s.name for s in scs)}; planner seeds {seeds}")
    learned_note = learned_rows(args, base)[1]
    if learned_note:
        print(f"learned-proposal rows skipped: {learned_note}")

    # calibrate (c): wall time of (b) against (a) on the first scenario, first seed
    calib_a = MPCPlanner(base).run(scs[0], progress=False)
    t_a = calib_a.plan_time_s / calib_a.mpc_steps
    calib_b = MPCPlanner(methods(args, base, None)["(b) sampler+refine"]).run(scs[0], progress=False)
    t_b = calib_b.plan_time_s / calib_b.mpc_steps
    same_time, t_c = calibrate_same_time(args, base, scs[0], args.samples, t_a, t_b)
    print(f"calibration: (a) {t_a:.3f} s/step, (b) {t_b:.3f} s/step -> (c) uses {same_time} samples "
          f"({t_c:.3f} s/step)")

    rows = {seed: methods(args, base_config(args, seed), same_time) for seed in seeds}
    names = list(rows[seeds[0]])
    # one encounter and seed at a time, all its rows together: their plan times see the same load
    jobs = [(name, i, seed) for i in range(len(scs)) for seed in seeds for name in names]
    runs = run_jobs(_run, [(rows[seed][n], scs[i]) for n, i, seed in jobs], args.workers, "ablation runs", "run")
    results: dict[str, list] = {name: [] for name in names}
    paired: dict[str, list] = {name: [] for name in names}
    by_key = {(n, i, seed): run for (n, i, seed), run in zip(jobs, runs)}
    for n, i, seed in jobs:
        results[n].append(by_key[n, i, seed])
        paired[n].append((_mean_extra(by_key[n, i, seed]), _mean_extra(by_key["(a) sampler", i, seed])))

    # same-state probes from method (a)'s runs with the first seed
    probes = probes_from_runs([by_key["(a) sampler", i, seeds[0]] for i in range(len(scs))], args.state_stride)
    costs = run_jobs(same_state_costs, [(rows[seeds[0]][n], probes) for n in names], args.workers,
                     "same-state probes", "method")
    same = {name: c for name, (c, _) in zip(names, costs)}
    ref = np.array(same["(a) sampler"])

    summary = {name: summarise(results[name]) for name in names}
    for name in names:
        c = np.array(same[name])
        ok = np.isfinite(c) & np.isfinite(ref) & (ref > 0)
        summary[name]["same_state_cost_mean"] = float(np.mean(c[np.isfinite(c)])) if np.isfinite(c).any() else math.nan
        summary[name]["same_state_ratio_median"] = float(np.median(c[ok] / ref[ok])) if ok.any() else math.nan
        summary[name]["same_state_win_rate"] = float(np.mean(c[ok] < ref[ok] - 1e-9)) if ok.any() else math.nan
        pairs = [(x, y) for x, y in paired[name] if math.isfinite(x) and math.isfinite(y)]
        summary[name]["paired_extra_win_rate"] = (float(np.mean([x < y - 1e-9 for x, y in pairs]))
                                                  if pairs else math.nan)
        summary[name]["samples"] = rows[seeds[0]][name].search.samples
        summary[name]["refine_steps"] = rows[seeds[0]][name].refine.steps

    n_runs = len(scs) * len(seeds)
    headers = ["method", "samples", "refine", "same-state cost", "ratio to (a)", "wins vs (a)",
               "closed-loop cost/step mean", "median", "all arrived", "last arrival (min)", "extra path mean",
               "extra path median, N <= 30", "extra path below (a)'s", "min sep (nm)", "LoS", "speed viol.",
               "fallback steps", "of which dense", "refined steps", "plan s/step"]
    table = [[name, s["samples"], s["refine_steps"], fmt(s["same_state_cost_mean"], ".1f"),
              fmt(s["same_state_ratio_median"], ".3f"), _pct(s["same_state_win_rate"], ".0f"),
              fmt(s["cost_mean"], ".1f"), fmt(s["cost_median"], ".1f"), f"{s['all_arrived']}/{n_runs}",
              fmt(s["last_arrival_mean_min"], ".1f"), _pct(s["extra_path_mean"], ".2f"),
              _pct(s["extra_path_median_small"], ".2f"), _pct(s["paired_extra_win_rate"], ".0f"),
              fmt(s["min_separation_nm"], ".2f"), s["los"], _pct(s["speed_violation_mean"], ".2f"),
              s["fallback_steps"], s["fallback_steps_dense"], s["refined_steps"], fmt(s["plan_time_per_step_s"], ".3f")]
             for name, s in summary.items()]
    commit = git_commit() or "unknown"
    refined = (f"refinement {args.refine_steps} Adam steps on the top {args.refine_top_k}, lr {args.refine_lr}, "
               f"on {args.refine_when} steps")
    md = [
        f"# Ablation ({args.preset} preset): sampled against gradient-refined waypoints", "",
        f"Command: `{' '.join(['python experiments/ablation.py', *argv])}` (preset {args.preset})"
        f" at {commit}; cost `{args.cost}`, {args.samples} samples, {refined}; planner seeds {seeds} (paired). "
        f"(c) uses {same_time} samples (calibrated on {scs[0].name}: (a) {t_a:.3f} s/step, (b) {t_b:.3f} s/step, "
        f"(c) {t_c:.3f} s/step)" + (f"; (d) {args.refined_samples} samples and (b)'s refinement" if args.preset ==
                                   "default" else "") + f". Same-state probes: {len(probes)} planning steps from "
        "the states (a) visited with the first seed.",
        f"Wall time {(time.perf_counter() - t_start) / 60:.1f} min on {os.cpu_count()} cores, {args.workers} "
        f"worker process(es) of 1 torch thread (plan times are measured with all workers busy; load average at "
        f"the end {_load()}).",
        "", "Scenarios: " + ", ".join(s.name for s in scs), "",
        *([f"Learned-proposal rows skipped: {learned_note}.", ""] if learned_note else []),
        markdown_table(headers, table), "",
        "*same-state cost*: mean best hard cost of one planning step from identical states; *ratio to (a)*: "
        "median of the per-state ratio; *wins*: share of states where the method found a strictly lower cost. "
        "Closed-loop columns: over all MPC steps of all runs (different states per method); *extra path mean*: "
        "over all aircraft of all runs; *median, N <= 30*: over the aircraft of the encounters of at most 30 "
        "aircraft other than rings; *below (a)'s*: share of the (encounter, seed) runs whose mean extra path is "
        "below (a)'s on the same encounter and seed; *of which dense*: fallback steps on the encounters of more "
        "than 30 aircraft and the rings.", "",
    ]
    atomic_write_text(out / "table.md", "\n".join(md) + "\n")
    per_scenario = {name: [{"scenario": r.scenario.name, "seed": r.config.seed, "all_arrived": r.metrics.all_arrived,
                            "last_arrival_min": max(r.metrics.arrival_time_min.values(), default=None)
                            if r.metrics.all_arrived else None,
                            "not_arrived": [a for a, t in r.metrics.arrival_time_min.items() if t is None],
                            "extra_path_mean": _mean_extra(r), "los": r.metrics.los_count,
                            "min_separation_nm": r.metrics.min_separation_nm, "mpc_steps": r.mpc_steps,
                            "fallback_steps": len(r.fallback_steps),
                            "plan_time_per_step_s": r.plan_time_s / max(1, r.mpc_steps)} for r in runs]
                    for name, runs in results.items()}
    write_result_json(out / "results.json", {"args": vars(args), "commit": commit, "summary": summary,
                                             "same_state": same, "per_scenario": per_scenario,
                                             "scenarios": [s.name for s in scs], "seeds": seeds,
                                             "learned_rows_skipped": learned_note,
                                             "calibration": {"a_s_per_step": t_a, "b_s_per_step": t_b,
                                                             "c_samples": same_time, "c_s_per_step": t_c},
                                             "wall_s": time.perf_counter() - t_start})

    fig = Figure(figsize=(9, 4.5), layout="constrained")
    ax = fig.add_subplot()
    data = [np.array(same[n])[np.isfinite(same[n])] for n in names]
    ax.boxplot(data, tick_labels=names, showfliers=False)
    ax.set_ylabel(f"best hard cost of one step, same states ({args.cost}, nm)")
    ax.set_title("Per-step cost from identical states")
    ax.tick_params(axis="x", rotation=20)
    savefig_atomic(fig, out / "same_state_costs.png")
    if args.preset == "default":
        plot_extra_vs_time(summary, results, out / "extra_path_vs_plan_time.png")
    plots.plot_comparison_trajectories([(n, results[n][0].trajectory) for n in names], scs[0],
                                       out / f"trajectories_{scs[0].name}.png")
    print("\n".join(md))
    return 0


def plot_extra_vs_time(summary: dict, results: dict, path: Path) -> None:
    """Each row's mean extra path against its plan time per step, and each run's (faint)."""
    fig = Figure(figsize=(6.5, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for k, (name, s) in enumerate(summary.items()):
        color = f"C{k}"
        xs = [r.plan_time_s / max(1, r.mpc_steps) for r in results[name]]
        ys = [100 * _mean_extra(r) for r in results[name]]
        ax.scatter(xs, ys, s=12, alpha=0.3, color=color)
        ax.scatter([s["plan_time_per_step_s"]], [100 * s["extra_path_mean"]], s=60, color=color, label=name,
                   edgecolor="black")
    ax.set_xlabel("plan time per MPC step (s)")
    ax.set_ylabel("mean extra path (%)")
    ax.set_title("Extra path against plan time (large: row mean; small: one run)")
    ax.legend(fontsize=8)
    savefig_atomic(fig, path)


def _pct(v: float, spec: str) -> str:
    """A fraction as a percentage, ``n/a`` when undefined."""
    return fmt(100 * v, spec) + "%" if math.isfinite(v) else "n/a"


def _load() -> str:
    try:
        return f"{os.getloadavg()[0]:.1f}"
    except OSError:
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
