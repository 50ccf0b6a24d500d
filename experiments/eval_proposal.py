"""Samples-to-quality: the learned proposal against the uniform one on held-out scenarios.

    python experiments/eval_proposal.py                         # checkpoints/proposal.pt
    python experiments/eval_proposal.py --quick                 # after train_proposal.py --quick

The held-out scenarios are the test scenarios of the checkpoint's sidecar (``proposal.json``:
seeds never used for training or validation). Two comparisons, for every budget ``K`` of
``--budgets`` proposals per MPC step:

1. **Per step, from identical states** (closed loops diverge, so this is the clean comparison).
   Start states: every ``--state-every``-th MPC step of the uniform closed loop at the largest
   budget on each held-out scenario. From each state, for each planner seed ``0..seeds-1``, one
   :meth:`MPCPlanner.plan` with ``warm_start=False`` (``K`` candidates from the proposal, one
   batched rollout, the annealing chain with the planner's schedule and the ``correct`` ratio, the
   best chain state). Reported per state:
   the cost the chain returns ("chain", what the planner uses) and, for the learned proposal, the
   best of its ``K`` candidates ("best-of-K", what a pure best-of-K search would get; for the
   uniform proposal the two coincide, since the chain always accepts an improvement when ``g`` is
   flat). Regret = cost minus the best cost any method found from that state (nm of summed
   distance-to-go at the end of the horizon); "feasible" = share of (state, seed) with a feasible
   plan (the mean regret is over those).
2. **Closed loop**: full MPC runs (``MPCConfig().with_options(samples=K, proposal=...)``, warm start on) on every
   held-out scenario: mean per-step cost, arrival, separation and fallback steps.

Writes ``<out>/table.md``, ``<out>/results.json`` and ``<out>/samples_to_quality.png``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.figure import Figure
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import default_out, explicit_options, fmt, markdown_table, parse_args  # noqa: E402

from nftorch import MPCConfig, MPCPlanner, resolve_scenario  # noqa: E402
from nftorch.errors import CheckpointError, ConfigError  # noqa: E402
from nftorch.io import atomic_write_text, dumps_strict, savefig_atomic  # noqa: E402
from nftorch.learned_proposal import load_proposal  # noqa: E402
from nftorch.proposals import PlanContext, UniformProposal  # noqa: E402
from nftorch.simulation import build_closed_loop  # noqa: E402


@dataclass
class Args:
    """Compare the learned and the uniform proposal on held-out scenarios (issue 5)."""

    checkpoint: str = "checkpoints/proposal.pt"
    """the learned proposal (its .json sidecar names the held-out scenarios)"""
    out: str = "experiments/results/proposal"
    """output directory"""
    budgets: str = "10,30,100,300"
    """proposals per MPC step to compare (comma separated)"""
    seeds: int = 3
    """planner seeds per start state in the per-step comparison"""
    state_every: int = 4
    """take every k-th MPC step of the reference closed loops as a start state"""
    n_scenarios: int = 0
    """held-out scenarios to use (0: all in the sidecar)"""
    uniform_weight: float = -1.0
    """weight of the uniform proposal in the defensive mixture (negative: the checkpoint's)"""
    closed_loop: bool = True
    """run the closed-loop comparison (--no-closed-loop to skip)"""
    max_minutes: float = 240.0
    """time cap of each closed-loop run"""
    threads: int = 1
    """torch intra-op threads (0: torch's default; 1 is fastest for these small tensors, and far faster
    than 2 when the cores are shared)"""
    quick: bool = False
    """smoke test: budgets 4,8, 1 seed, 2 scenarios, every 2nd step, max_minutes 9; default checkpoint
    runs/train_proposal/proposal.pt (what train_proposal.py --quick writes)"""


QUICK = {"budgets": "4,8", "seeds": 1, "n_scenarios": 2, "state_every": 2, "max_minutes": 9.0}


def held_out(checkpoint: Path) -> tuple[list[str], dict[str, Any]]:
    """Held-out scenario names and the sidecar of ``checkpoint``."""
    sidecar = checkpoint.with_suffix(".json")
    try:
        info = json.loads(sidecar.read_text())
        return list(info["data"]["test_scenarios"]), info
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{sidecar}: cannot read the held-out scenarios of {checkpoint} ({exc})") from None


def closed_loop_row(result) -> dict[str, Any]:
    m = result.metrics
    costs = [i.best_cost for i in result.plan_infos if math.isfinite(i.best_cost)]
    arrivals = [t for t in m.arrival_time_min.values() if t is not None]
    extra = [e for e in m.extra_path_fraction.values() if e is not None]
    return {"mean_step_cost": float(np.mean(costs)) if costs else math.inf, "steps": result.mpc_steps,
            "fallback_steps": len(result.fallback_steps), "all_arrived": bool(m.all_arrived),
            "last_arrival_min": max(arrivals) if m.all_arrived else None,
            "mean_arrival_min": float(np.mean(arrivals)) if arrivals else None,
            "mean_extra_path": float(np.mean(extra)) if extra else None,
            "min_separation_nm": m.min_separation_nm, "los_count": m.los_count,
            "aircraft": len(m.arrival_time_min), "arrived": len(arrivals),
            "plan_time_s": result.plan_time_s, "plan_ms_per_step": 1e3 * result.plan_time_s / max(1, result.mpc_steps)}


def one_step(config: MPCConfig, scenario, state, active, proposal, seed: int) -> tuple[float, float]:
    """``(chain cost, best-of-K cost)`` of one MPC step from ``state`` (internal units) with planner
    seed ``seed`` and ``config.search.samples`` candidates (``config.search.warm_start`` should be off).

    The chain cost is :meth:`MPCPlanner.plan`'s; best-of-K re-draws the same candidates (the plan
    samples them first from its freshly seeded generator) and takes the lowest cost among them.
    """
    planner = MPCPlanner(config.with_options(proposal=proposal, seed=seed))
    _, info = planner.plan(scenario, state, active, internal=True)
    chain_cost = math.inf if info.fallback else info.best_cost
    loop = build_closed_loop(scenario, config.model, planner.dtype)
    ctx = PlanContext(state.to(planner.dtype), active, loop.destinations, loop.radii, config.horizon,
                      scenario.workspace_radius_nm)
    with torch.inference_mode():
        z, _ = planner.proposal.sample(ctx, config.search.samples, torch.Generator().manual_seed(seed))
        _, ev = planner.evaluate(scenario, state, z, active)
    best = float(ev.value.double().min()) if bool(ev.feasible.any()) else math.inf
    if best > chain_cost:  # the plan's choice is one of these candidates
        raise RuntimeError(f"best-of-K {best} above the plan's cost {chain_cost}: the candidates differ "
                           "from MPCPlanner.plan's (did plan() change how it samples?)")
    return chain_cost, best


METHODS = ("uniform chain", "learned chain", "learned best-of-K")


def regrets(records: list[dict]) -> dict[tuple[str, int], dict[tuple[int, int], float]]:
    """``{(method, K): {(state, seed): regret}}``; regret = cost minus the best cost any method
    found from that state (inf when the step found no feasible plan)."""
    ref: dict[int, float] = {}
    for r in records:
        ref[r["state"]] = min(ref.get(r["state"], math.inf), r["cost"])
    out: dict[tuple[str, int], dict[tuple[int, int], float]] = {}
    for r in records:
        out.setdefault((r["method"], r["k"]), {})[(r["state"], r["seed"])] = r["cost"] - ref[r["state"]]
    return out


def paired(reg, cells: list[tuple[str, int]]) -> dict[str, Any]:
    """Mean and median regret of each cell over the (state, seed) pairs where every cell found a
    feasible plan (a common set, so the cells compare), and each cell's feasible share."""
    keys = sorted(reg[cells[0]])
    common = [key for key in keys if all(math.isfinite(reg[c][key]) for c in cells)]
    res: dict[str, Any] = {"pairs": len(keys), "common": len(common)}
    for c in cells:
        vals = np.array([reg[c][key] for key in common])
        res[f"{c[0]}@{c[1]}"] = {"mean_regret": float(vals.mean()) if vals.size else math.nan,
                                 "median_regret": float(np.median(vals)) if vals.size else math.nan,
                                 "feasible": float(np.mean([math.isfinite(reg[c][key]) for key in keys]))}
    return res


def win_rate(reg, cell: tuple[str, int], ref: tuple[str, int]) -> float:
    """Share of (state, seed) where ``cell`` is at least as good as ``ref`` (a feasible plan beats
    none; two infeasible steps tie)."""
    keys = sorted(reg[cell])
    return float(np.mean([reg[cell][k] <= reg[ref][k] for k in keys])) if keys else math.nan


def plot(fixed: dict, per_k: dict, loops: dict, budgets: list[int], path: Path) -> None:
    """Per-step regret (over the fixed set of pairs every method and K solved) and feasible share
    against K, and the closed-loop fallback steps."""
    from matplotlib.ticker import NullLocator

    fig = Figure(figsize=(15, 4))
    ax1, ax3, ax2 = fig.subplots(1, 3)
    styles = {"uniform chain": ("tab:blue", "-o"), "learned chain": ("tab:orange", "-o"),
              "learned best-of-K": ("tab:orange", "--s")}
    for method, (color, style) in styles.items():
        ax1.plot(budgets, [fixed[f"{method}@{k}"]["mean_regret"] for k in budgets], style, color=color,
                 label=method)
        ax3.plot(budgets, [100 * per_k[k][f"{method}@{k}"]["feasible"] for k in budgets], style, color=color,
                 label=method)
    for ax in (ax1, ax2, ax3):
        ax.set_xscale("log")
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticks(budgets, [str(k) for k in budgets])
        ax.set_xlabel("proposals per MPC step K")
        ax.grid(alpha=0.3)
    ax1.set_ylabel("mean regret per step (nm)")
    ax1.set_title(f"one MPC step, identical held-out states (n={fixed['common']})")
    ax1.legend()
    ax3.set_ylabel("steps with a feasible plan (%)")
    ax3.set_title("feasibility, same steps")
    ax3.legend()
    for method, color in (("uniform", "tab:blue"), ("learned", "tab:orange")):
        if method in loops:
            ax2.plot(budgets, [loops[method][k]["fallback_steps"] for k in budgets], "-o", color=color, label=method)
    ax2.set_ylabel("fallback steps (no feasible candidate), all runs")
    ax2.set_title("closed loop on held-out scenarios")
    if loops:
        ax2.legend()
    savefig_atomic(fig, path)


def mean_of(rows: list[dict], key: str) -> float | None:
    vals = [r[key] for r in rows if r[key] is not None and math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else None


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(Args, argv)
    if args.quick:
        given = explicit_options(Args, argv)
        args = dataclasses.replace(args, **{k: v for k, v in QUICK.items() if k not in given})
        if "checkpoint" not in given:  # what train_proposal.py --quick writes
            args.checkpoint = str(Path(default_out("train_proposal", "", quick=True)) / "proposal.pt")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        budgets = sorted({int(b) for b in args.budgets.split(",") if b.strip()})
    except ValueError:
        raise ConfigError(f"budgets must be comma-separated integers, got {args.budgets!r}") from None
    if not budgets or budgets[0] < 1:
        raise ConfigError(f"budgets must be positive, got {args.budgets!r}")
    ckpt, out = Path(args.checkpoint), Path(args.out)
    names, info = held_out(ckpt)
    if args.n_scenarios > 0:
        names = names[: args.n_scenarios]
    horizon = int(info["net_config"]["horizon"])
    cost = info["data"]["config"]["cost"]
    weight = None if args.uniform_weight < 0 else args.uniform_weight
    learned = load_proposal(ckpt, uniform_weight=weight, horizon=horizon)
    proposals = {"uniform": "uniform", "learned": learned}
    base = MPCConfig.paper(horizon=horizon, cost=cost, max_minutes=args.max_minutes)  # the checkpoint's planner
    scenarios = [resolve_scenario(n) for n in names]
    started = time.perf_counter()

    # closed loops (the uniform one at the largest budget also gives the per-step start states)
    loops: dict[str, dict[int, list[dict]]] = {m: {k: [] for k in budgets} for m in proposals}
    ref_states = []
    jobs = [(m, k, sc) for sc in scenarios for m in proposals for k in budgets[::-1]
            if args.closed_loop or (m == "uniform" and k == budgets[-1])]
    for m, k, sc in tqdm(jobs, desc="closed loops", unit="run"):
        res = MPCPlanner(base.with_options(samples=k, proposal=proposals[m], seed=0)).run(sc, progress=False)
        loops[m][k].append({"scenario": sc.name, **closed_loop_row(res)})
        if m == "uniform" and k == budgets[-1]:
            for s in range(0, res.mpc_steps, args.state_every):
                ref_states.append((sc, res.step_states()[s], res.step_active()[s]))

    # per-step comparison from identical states
    records = []
    uniform = UniformProposal()
    step_cfg = base.with_options(warm_start=False)  # K fresh proposals, nothing else
    bar = tqdm(total=len(ref_states) * len(budgets) * args.seeds, desc="per-step", unit="step")
    for i, (sc, state, active) in enumerate(ref_states):
        for k in budgets:
            for seed in range(args.seeds):
                cfg = step_cfg.with_options(samples=k)
                c_u = one_step(cfg, sc, state, active, uniform, seed)[0]  # best-of-K = chain for uniform g
                c_l, b_l = one_step(cfg, sc, state, active, learned, seed)
                records += [{"state": i, "seed": seed, "k": k, "method": "uniform chain", "cost": c_u},
                            {"state": i, "seed": seed, "k": k, "method": "learned chain", "cost": c_l},
                            {"state": i, "seed": seed, "k": k, "method": "learned best-of-K", "cost": b_l}]
                bar.update(1)
    bar.close()
    reg = regrets(records)
    ref = ("uniform chain", budgets[-1])
    per_k = {k: paired(reg, [(m, k) for m in METHODS]) for k in budgets}
    fixed = paired(reg, [(m, k) for k in budgets for m in METHODS])  # one set for every K
    versus = {k: paired(reg, [("learned chain", k), ("learned best-of-K", k), ref]) for k in budgets}
    wins = {k: {m: win_rate(reg, (m, k), ref) for m in METHODS[1:]} for k in budgets}
    loop_summary = {m: {k: {key: mean_of(rows, key) for key in ("mean_step_cost", "mean_arrival_min",
                                                                  "last_arrival_min", "mean_extra_path",
                                                                  "plan_time_s", "plan_ms_per_step")}
                        | {"all_arrived": sum(r["all_arrived"] for r in rows), "runs": len(rows),
                           "arrived": sum(r["arrived"] for r in rows), "aircraft": sum(r["aircraft"] for r in rows),
                           "mpc_steps": sum(r["steps"] for r in rows),
                           "los_count": sum(r["los_count"] for r in rows),
                           "fallback_steps": sum(r["fallback_steps"] for r in rows),
                           "min_separation_nm": min((r["min_separation_nm"] for r in rows), default=None)}
                        for k, rows in per_k.items()} for m, per_k in loops.items()} if args.closed_loop else {}

    # ----------------------------------------------------------------------------- outputs
    rows = []
    for k in budgets:
        c = per_k[k]
        cells = [c[f"{m}@{k}"] for m in METHODS]
        rows.append([k, f"{c['common']}/{c['pairs']}"] + [fmt(x["mean_regret"]) for x in cells]
                    + [" / ".join(f"{x['feasible']:.0%}" for x in cells)])
    t1 = markdown_table(["K", "pairs all feasible", "uniform chain regret", "learned chain regret",
                         "learned best-of-K regret", "feasible (uniform / learned chain / learned best)"], rows)
    t_fixed = markdown_table(["K"] + [f"{m} regret" for m in METHODS],
                             [[k] + [fmt(fixed[f"{m}@{k}"]["mean_regret"]) for m in METHODS] for k in budgets])
    u_key = f"uniform chain@{budgets[-1]}"
    rows_v = []
    for k in budgets:
        v = versus[k]
        rows_v.append([k, f"{v['common']}/{v['pairs']}", fmt(v[f"learned chain@{k}"]["mean_regret"]),
                       fmt(v[f"learned best-of-K@{k}"]["mean_regret"]), fmt(v[u_key]["mean_regret"]),
                       f"{v[f'learned chain@{k}']['feasible']:.0%} / {v[f'learned best-of-K@{k}']['feasible']:.0%}"
                       f" / {v[u_key]['feasible']:.0%}",
                       f"{wins[k]['learned chain']:.0%} / {wins[k]['learned best-of-K']:.0%}"])
    t_v = markdown_table(["K (learned)", "pairs all feasible", "learned chain regret", "learned best-of-K regret",
                          f"uniform@{budgets[-1]} regret", f"feasible (l chain / l best / u@{budgets[-1]})",
                          f"at least as good as uniform@{budgets[-1]} (chain / best)"], rows_v)
    t2 = ""
    if loop_summary:
        rows2 = []
        for k in budgets:
            for m in proposals:
                s = loop_summary[m][k]
                rows2.append([k, m, f"{s['arrived']}/{s['aircraft']}", f"{s['all_arrived']}/{s['runs']}",
                              fmt(s["mean_arrival_min"]), fmt(s["mean_extra_path"], ".3f"),
                              fmt(s["min_separation_nm"], ".2f"), s["los_count"], s["fallback_steps"], s["mpc_steps"],
                              fmt(s["plan_ms_per_step"], ".0f"), fmt(s["mean_step_cost"])])
        t2 = markdown_table(["K", "proposal", "aircraft arrived", "runs all arrived", "mean arrival (min)",
                             "mean extra path", "min sep (nm)", "LoS pairs", "fallback steps", "MPC steps",
                             "plan ms/step", "mean step cost (nm)"], rows2)
    n_states = len(ref_states)
    text = "\n".join([
        "# Learned proposal: samples to quality on held-out scenarios",
        "",
        f"Checkpoint `{ckpt}` (uniform weight {learned.uniform_weight:g} in the defensive mixture), "
        f"horizon N={horizon}, cost `{cost}`. Held-out scenarios ({len(names)}, never used for training "
        f"or validation): {', '.join(names)}.",
        "",
        f"## One MPC step from identical states ({n_states} states x {args.seeds} planner seeds)",
        "",
        f"Start states: every {args.state_every}th MPC step of the uniform closed loop at K={budgets[-1]}. "
        "Regret = the step's cost (summed distance-to-go at the end of the horizon, nm) minus the best cost "
        "found from that state by any method; mean over the (state, seed) pairs with a feasible plan. "
        "\"chain\": the annealing chain's best state (what MPCPlanner.plan returns, here without warm start); "
        "\"best-of-K\": the best of the learned proposal's K candidates (for the uniform proposal it equals "
        "the chain's). Regrets are means over the (state, seed) pairs where every method of the row found a "
        "feasible plan; \"feasible\" is the share of all pairs with a feasible plan.",
        "",
        t1,
        "",
        f"The same regrets over one fixed set, the {fixed['common']} of {fixed['pairs']} pairs where every "
        "method found a feasible plan at every K (so the rows compare too; the plot's left panel):",
        "",
        t_fixed,
        "",
        f"### Learned at K against uniform at K={budgets[-1]}",
        "",
        f"The goal of issue 5: the learned proposal at K=30 as good as uniform at K=300 (here K={budgets[-1]}). "
        "Regrets over the pairs "
        f"where all three cells are feasible; last column: share of all pairs where the learned step is at "
        f"least as good as the uniform one at K={budgets[-1]} (a feasible plan beats none).",
        "",
        t_v,
        "",
    ] + ([
        f"## Closed loop ({len(names)} held-out scenarios, planner seed 0, warm start on)",
        "",
        "Sums over the runs, except: mean arrival and mean extra path (over the aircraft that arrived, "
        "averaged over the runs), min sep (the smallest over the runs), plan ms/step (mean over the runs) and "
        "mean step cost (over each run's feasible steps, averaged over the runs; runs diverge and a run "
        "whose last aircraft circles near its destination until the time cap adds many cheap steps, so "
        "this column does not compare across proposals). A fallback step is one where no candidate was "
        "feasible (the planner then applies the least-violating one).",
        "",
        t2,
        "",
    ] if t2 else []) + [f"Total evaluation time {time.perf_counter() - started:.0f} s.", ""])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "table.md", text)
    plot(fixed, per_k, {m: {k: loop_summary[m][k] for k in budgets} for m in loop_summary}, budgets,
         out / "samples_to_quality.png")
    results = {"checkpoint": str(ckpt), "scenarios": names, "budgets": budgets, "args": dataclasses.asdict(args),
               "per_step": {str(k): v for k, v in per_k.items()}, "per_step_fixed_set": fixed,
               "learned_vs_uniform_max": {str(k): v for k, v in versus.items()},
               "win_rate_vs_uniform_max": {str(k): v for k, v in wins.items()},
               "per_step_records": records,
               "closed_loop": {m: {str(k): v for k, v in d.items()} for m, d in loop_summary.items()},
               "closed_loop_runs": {m: {str(k): v for k, v in d.items()} for m, d in loops.items()},
               "n_states": n_states, "time_s": time.perf_counter() - started}
    atomic_write_text(out / "results.json", dumps_strict(results))
    print(text)
    return results


if __name__ == "__main__":
    main()
