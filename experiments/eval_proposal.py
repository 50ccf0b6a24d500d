"""The learned proposal against the planner it was trained for, on encounters it never saw.

    python experiments/eval_proposal.py                         # checkpoints/proposal.pt
    python experiments/eval_proposal.py --quick                 # after train_proposal.py --quick

**A default-planner checkpoint** (``meta["kernel"] == "local"``, train_proposal.py ``--preset
default``): closed loops of the default resolver on the fresh ``--encounters`` (never flown for the
data; the checkpoint's sidecar lists the training encounters and the script refuses an overlap),
for every budget ``K`` of ``--budgets`` with the local proposal (``local-K``) and with the learned
redraw kernel (``learned-K``), planner seeds ``0 .. --seeds - 1``. Per encounter and seed the
variants fly in turn, so each ratio of plan time compares runs of the same minutes of the shared
machine. Reported per variant: mean extra path (percentage points, mean over the encounters of the
per-aircraft mean), fallback steps, losses of separation, aircraft arrived, plan time per step,
and the paired ratios of each variant's plan time per step and extra path to ``local-<largest K>``.
The issue-34 target row: learned-30 within 0.1 point of local-300's extra path, no more fallback
steps, 0 LoS, at no more than 0.4x its plan time per step.

**A paper-planner checkpoint** (``kernel == "full"``, issue 5). The held-out scenarios are the test scenarios of the checkpoint's sidecar (``proposal.json``:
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

Writes ``<out>/table.md``, ``<out>/results.json`` and ``<out>/samples_to_quality.png`` (for a
default-planner checkpoint the plot is extra path and plan time per step against ``K``).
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
from train_proposal import parse_encounters  # noqa: E402

from nftorch import MPCConfig, MPCPlanner, resolve_scenario  # noqa: E402
from nftorch.errors import CheckpointError, ConfigError  # noqa: E402
from nftorch.io import atomic_write_text, dumps_strict, savefig_atomic  # noqa: E402
from nftorch.learned_proposal import LearnedLocalProposal, load_proposal  # noqa: E402
from nftorch.proposals import PlanContext, UniformProposal  # noqa: E402
from nftorch.simulation import build_closed_loop  # noqa: E402


@dataclass
class Args:
    """Compare the learned and the uniform proposal on held-out scenarios (issue 5)."""

    checkpoint: str = "checkpoints/proposal.pt"
    """the learned proposal (its .json sidecar names the training or held-out scenarios)"""
    out: str = ""
    """output directory (empty: experiments/results/proposal_default for a default-planner checkpoint,
    experiments/results/proposal for a paper-planner one)"""
    encounters: str = "traffic-12..30/6:101-102"
    """default-planner checkpoint: the fresh encounters flown (train_proposal.py's syntax)"""
    budgets: str = ""
    """proposals per MPC step to compare (comma separated; empty: 30,60,300 for a default-planner
    checkpoint, 10,30,100,300 for a paper-planner one)"""
    seeds: int = 0
    """planner seeds: per encounter (default-planner checkpoint; 0: 1) or per start state in the
    per-step comparison (paper-planner; 0: 3)"""
    local_weight: float = -1.0
    """default-planner checkpoint: share of the local kernel in a redraw (negative: the checkpoint's)"""
    small_rounds: int = 0
    """default-planner checkpoint: search rounds of the variants below the largest budget (0: the
    default's, 2; rounds are budget, not planner: the checkpoint accepts any)"""
    variants: str = ""
    """default-planner checkpoint: only these variants (comma separated, e.g. local-30,learned-30,local-300;
    empty: local and learned at every budget; local at the largest budget is always flown, the reference)"""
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
    """smoke test: budgets 4,8, 1 seed, 2 scenarios (default-planner checkpoint: traffic-3-s901 and
    random-3-s901), every 2nd step, max_minutes 9; default checkpoint runs/train_proposal/proposal.pt
    (what train_proposal.py --quick writes)"""


QUICK = {"budgets": "4,8", "seeds": 1, "n_scenarios": 2, "state_every": 2, "max_minutes": 9.0,
         "encounters": "traffic-3-s901+random-3-s901"}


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
    given = explicit_options(Args, argv)
    if args.quick:
        args = dataclasses.replace(args, **{k: v for k, v in QUICK.items() if k not in given})
        if "checkpoint" not in given:  # what train_proposal.py --quick writes
            args.checkpoint = str(Path(default_out("train_proposal", "", quick=True)) / "proposal.pt")
    if args.threads:
        torch.set_num_threads(args.threads)
    probe = load_proposal(args.checkpoint)
    default = isinstance(probe, LearnedLocalProposal)
    if not args.out:
        args.out = default_out("eval_proposal", "experiments/results/proposal_default" if default
                               else "experiments/results/proposal", args.quick)
    if not args.budgets:
        args.budgets = "30,60,300" if default else "10,30,100,300"
    if not args.seeds:
        args.seeds = 1 if default else 3
    return main_default(args, probe) if default else main_paper(args)


def parse_budgets(text: str) -> list[int]:
    """``--budgets``: comma-separated positive sample counts, sorted, without repeats."""
    try:
        budgets = sorted({int(b) for b in text.split(",") if b.strip()})
    except ValueError:
        raise ConfigError(f"budgets must be comma-separated integers, got {text!r}") from None
    if not budgets or budgets[0] < 1:
        raise ConfigError(f"budgets must be positive, got {text!r}")
    return budgets


def main_paper(args: Args) -> dict[str, Any]:
    """Issue 5's comparison of a paper-planner checkpoint (the module docstring)."""
    budgets = parse_budgets(args.budgets)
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
    learned.check_config(base)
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


# ------------------------------------------------------------------------- default-planner checkpoint
def training_encounters(checkpoint: Path) -> list[str]:
    """The encounters a default-planner checkpoint's data flew (its sidecar), [] if it has none."""
    try:
        info = json.loads(checkpoint.with_suffix(".json").read_text())
        seeds = info["data"]["seeds"]
        return [str(n) for split in seeds.values() for n in split]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return []


def run_row(result) -> dict[str, Any]:
    """One closed loop's figures: extra path (mean over the arrived aircraft, %), fallback steps,
    LoS pairs, arrivals, steps, plan time in all and per step."""
    m = result.metrics
    extra = [e for e in m.extra_path_fraction.values() if e is not None]
    arrived = sum(t is not None for t in m.arrival_time_min.values())
    return {"extra_path_pct": 100.0 * float(np.mean(extra)) if extra else None,
            "fallback_steps": len(result.fallback_steps), "los_count": int(m.los_count),
            "min_separation_nm": m.min_separation_nm, "arrived": arrived, "aircraft": len(m.arrival_time_min),
            "all_arrived": bool(m.all_arrived), "steps": result.mpc_steps, "plan_time_s": result.plan_time_s,
            "plan_s_per_step": result.plan_time_s / max(1, result.mpc_steps)}


def summarise(rows: list[dict], ref_rows: list[dict]) -> dict[str, Any]:
    """A variant over its runs, paired with the reference variant's runs of the same (encounter, seed)."""
    extra = [r["extra_path_pct"] for r in rows if r["extra_path_pct"] is not None]
    ratios = [r["plan_s_per_step"] / q["plan_s_per_step"] for r, q in zip(rows, ref_rows) if q["plan_s_per_step"] > 0]
    d_extra = [r["extra_path_pct"] - q["extra_path_pct"] for r, q in zip(rows, ref_rows)
               if r["extra_path_pct"] is not None and q["extra_path_pct"] is not None]
    return {"runs": len(rows), "mean_extra_path_pct": float(np.mean(extra)) if extra else None,
            "median_extra_path_pct": float(np.median(extra)) if extra else None,
            "fallback_steps": sum(r["fallback_steps"] for r in rows), "los_count": sum(r["los_count"] for r in rows),
            "arrived": sum(r["arrived"] for r in rows), "aircraft": sum(r["aircraft"] for r in rows),
            "steps": sum(r["steps"] for r in rows), "plan_time_s": sum(r["plan_time_s"] for r in rows),
            "plan_s_per_step": sum(r["plan_time_s"] for r in rows) / max(1, sum(r["steps"] for r in rows)),
            "plan_time_ratio_geomean": float(np.exp(np.mean(np.log(ratios)))) if ratios else None,
            "plan_time_ratio_total": (sum(r["plan_time_s"] for r in rows) / max(1, sum(r["steps"] for r in rows)))
            / max(1e-12, sum(q["plan_time_s"] for q in ref_rows) / max(1, sum(q["steps"] for q in ref_rows))),
            "extra_path_diff_pct_points": float(np.mean(d_extra)) if d_extra else None,
            "min_separation_nm": min((r["min_separation_nm"] for r in rows), default=None)}


def main_default(args: Args, probe: LearnedLocalProposal) -> dict[str, Any]:
    """Closed loops of the default resolver, local-K against learned-K (the module docstring)."""
    ckpt, out = Path(args.checkpoint), Path(args.out)
    budgets = parse_budgets(args.budgets)
    names = parse_encounters(args.encounters)
    if args.n_scenarios > 0:
        names = names[: args.n_scenarios]
    seen = sorted(set(names) & set(training_encounters(ckpt)))
    if seen:
        raise ConfigError(f"{ckpt}: encounters {', '.join(seen[:4])} were flown for its training data; "
                          "evaluate on fresh ones")
    horizon = probe.learned.config.horizon
    base = MPCConfig(horizon=horizon, max_minutes=args.max_minutes)
    weight = None if args.local_weight < 0 else args.local_weight
    learned = load_proposal(ckpt, horizon=horizon, local_weight=weight)
    learned.check_config(base)  # the planner and goal domain it was trained for, or one clear line
    variants = {f"{kind}-{k}": (kind, k) for k in budgets for kind in ("local", "learned")}
    ref = f"local-{budgets[-1]}"
    if args.variants:
        wanted = {v.strip() for v in args.variants.split(",") if v.strip()} | {ref}
        unknown = sorted(wanted - set(variants))
        if unknown:
            raise ConfigError(f"variants: unknown {', '.join(unknown)} (known: {', '.join(variants)})")
        variants = {v: kv for v, kv in variants.items() if v in wanted}
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    load_before = _load()
    started = time.perf_counter()
    jobs = [(name, seed) for name in names for seed in range(args.seeds)]
    for name, seed in tqdm(jobs, desc="encounters", unit="enc"):
        sc = resolve_scenario(name)
        for v, (kind, k) in variants.items():  # in turn: each ratio compares the same minutes of the machine
            proposal = "local" if kind == "local" else learned
            cfg = base.with_options(samples=k, seed=seed, proposal=proposal)
            if args.small_rounds and k < budgets[-1]:
                cfg = cfg.with_options(search_rounds=args.small_rounds)
            res = MPCPlanner(cfg).run(sc, progress=False)
            runs[v].append({"encounter": name, "seed": seed, "variant": v, **run_row(res)})
    elapsed = time.perf_counter() - started
    load_after = _load()
    summary = {v: summarise(runs[v], runs[ref]) for v in variants}

    rows = []
    for v, (kind, k) in variants.items():
        s = summary[v]
        rows.append([k, kind, fmt(s["mean_extra_path_pct"], ".2f"), fmt(s["extra_path_diff_pct_points"], "+.2f"),
                     s["fallback_steps"], s["los_count"], f"{s['arrived']}/{s['aircraft']}", s["steps"],
                     fmt(s["plan_s_per_step"], ".2f"), fmt(s["plan_time_ratio_geomean"], ".2f"),
                     fmt(s["plan_time_ratio_total"], ".2f")])
    table = markdown_table(["K", "proposal", "mean extra path (%)", f"vs {ref} (points)", "fallback steps",
                            "LoS pairs", "arrived", "MPC steps", "plan s/step", f"plan time / {ref} (geomean)",
                            f"plan time / {ref} (pooled)"], rows)
    per_run = markdown_table(["encounter", "seed"] + list(variants),
                             [[runs[ref][i]["encounter"], runs[ref][i]["seed"]]
                              + [f"{fmt(runs[v][i]['extra_path_pct'], '.2f')} % / {runs[v][i]['fallback_steps']} fb / "
                                 f"{runs[v][i]['los_count']} LoS / {runs[v][i]['plan_s_per_step']:.2f} s"
                                 for v in variants] for i in range(len(jobs))])
    small = f"learned-{budgets[0]}"
    target = None
    if small in summary and ref != f"local-{budgets[0]}":
        s, r = summary[small], summary[ref]
        ok_path = s["extra_path_diff_pct_points"] is not None and s["extra_path_diff_pct_points"] <= 0.1
        target = {"extra_path_within_0.1": ok_path, "no_more_fallback": s["fallback_steps"] <= r["fallback_steps"],
                  "no_los": s["los_count"] == 0,
                  "plan_time_at_most_0.4": s["plan_time_ratio_total"] is not None and s["plan_time_ratio_total"] <= 0.4}
        target["met"] = all(target.values())
    meta = probe.meta
    text = "\n".join([
        "# Learned redraw kernel on the default resolver: fresh encounters",
        "",
        f"Checkpoint `{ckpt}` (planner {meta.get('planner', {}).get('preset')} "
        f"{meta.get('planner', {}).get('digest')}, local kernel weight {learned.local_weight:g}, commit "
        f"{meta.get('commit')}, data {meta.get('data', {}).get('encounters')}). Fresh encounters ({len(names)}, "
        f"none flown for the data): {', '.join(names)}; planner seeds 0..{args.seeds - 1}; horizon N={horizon}; "
        f"search rounds {args.small_rounds or base.search.rounds} below K={budgets[-1]}, {base.search.rounds} at it; "
        f"max {args.max_minutes:g} min. The variants of an (encounter, seed) fly in turn; load average "
        f"{load_before} before, {load_after} after; {elapsed:.0f} s in all.",
        "",
        "Extra path: mean over the runs of the per-run mean over the arrived aircraft (%); "
        f"\"vs {ref}\": the mean paired difference in percentage points. Plan time per step: each run's plan "
        f"time over its MPC steps; ratios to {ref} paired by run (geometric mean) and pooled (total time per "
        "step over total time per step). Fallback steps and LoS pairs are sums over the runs.",
        "",
        table,
        "",
    ] + ([f"Issue 34's target (learned-{budgets[0]} against {ref}): "
          + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in target.items()), ""] if target else []) + [
        "## Per run (extra path / fallback steps / LoS pairs / plan s per step)",
        "",
        per_run,
        "",
    ])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "table.md", text)
    _plot_default(summary, variants, budgets, out / "samples_to_quality.png")
    results = {"checkpoint": str(ckpt), "meta": meta, "encounters": names, "budgets": budgets,
               "args": dataclasses.asdict(args), "summary": summary, "target": target, "runs": runs,
               "load_average": {"before": load_before, "after": load_after}, "time_s": elapsed}
    atomic_write_text(out / "results.json", dumps_strict(results))
    print(text)
    return results


def _load() -> str:
    try:
        import os
        return "/".join(f"{x:.2f}" for x in os.getloadavg())
    except (OSError, AttributeError):
        return "unknown"


def _plot_default(summary: dict, variants: dict, budgets: list[int], path: Path) -> None:
    from matplotlib.ticker import NullLocator

    fig = Figure(figsize=(10, 4))
    ax1, ax2 = fig.subplots(1, 2)
    for kind, color in (("local", "tab:blue"), ("learned", "tab:orange")):
        ks = [k for k in budgets if f"{kind}-{k}" in summary]
        ax1.plot(ks, [summary[f"{kind}-{k}"]["mean_extra_path_pct"] or math.nan for k in ks], "-o", color=color,
                 label=kind)
        ax2.plot(ks, [summary[f"{kind}-{k}"]["plan_s_per_step"] for k in ks], "-o", color=color, label=kind)
    for ax in (ax1, ax2):
        ax.set_xscale("log")
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticks(budgets, [str(k) for k in budgets])
        ax.set_xlabel("samples per MPC step K")
        ax.grid(alpha=0.3)
        ax.legend()
    ax1.set_ylabel("mean extra path (%)")
    ax2.set_ylabel("plan time per step (s)")
    ax1.set_title("default resolver, fresh encounters")
    savefig_atomic(fig, path)


if __name__ == "__main__":
    main()
