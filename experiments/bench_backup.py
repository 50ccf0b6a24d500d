"""What the on-board MVP backup ("dnf-mvp", nftorch/physics/backup.py) costs inside the batched rollout.

    python experiments/bench_backup.py [--quick] [--plan] [--out DIR]
    python experiments/bench_backup.py --plan-step [--plan-sizes 60] [--trees WT_A,WT_B] [--out DIR]

Every timing is a ratio measured in this one run: the variants are called in turn, round after
round, and each keeps its best round (the machine may be shared). Sections, printed as markdown
tables and written to ``DIR/bench_backup.md`` and ``DIR/bench_backup.json`` (with the plan section, also
``DIR/plan_time_vs_n.png``):

* ``rollout``: time per substep of :func:`nftorch.rollout.rollout` (``B`` candidates of the MPC's
  goal parameterisation, float32 as the planner rolls out, no autograd) on the default vehicle with the
  saturated law alone (``dnf-saturated``), with ``dnf-mvp`` and with the frozen dense implementation of ``dnf-mvp``
  (``ReferenceMVPLaw`` of ``tests/test_mvp_backup.py``, loaded by path; skipped without that file),
  for ``A`` aircraft of ``traffic-A-s5001`` from two states: ``start`` (the scenario's initial state)
  and ``crossing`` (after ``crossing_min`` minutes of the backup alone, the traffic in the crossing
  area). ``filter`` is the filter's own share (timed around each call), and ``max |dq|`` the largest
  position difference between the optimised and the reference trajectories (nm), with the share of
  candidates whose trajectories are not bit for bit the same; beside it the same for the reference
  against itself on the problem with the aircraft relabelled (its sums over partners in another
  order: how far a last-bit difference carries in this closed loop).
* ``profile``: where the filter's time goes, on the filter inputs of every 10th substep of one
  ``crossing`` rollout at ``profile_aircraft``: the pair stage (``mvp_components``) against the
  escape, and the top operations (``torch.profiler``, self CPU time) of both implementations.
* ``float64``: the backup alone (``simulate``, float64, ``B = 1``) on ``traffic-A-s5001`` for
  ``simulate_min`` minutes, optimised against reference: largest position difference, separation.
* ``plan`` (with ``--plan``; ``--quick`` runs it at its tiny budget): one MPC plan step
  (``MPCPlanner(model=ModelConfig(law=...)).plan``) on ``traffic-{plan_aircraft}-s5001``'s initial state
  with each law, and:

  * ``plan_vs_n``: seconds per plan step ``MPCPlanner(MPCConfig(model=M)).plan`` against ``N`` (``plan_sizes``,
    ``traffic-N-s5001``) for the vehicles of :data:`VEHICLES` (the default, the flyable vehicle without the
    backup, the legacy one), from two states: ``start`` (the initial state) and ``flown`` (the state,
    active aircraft and last plan, as warm start, after ``plan_flown_min`` minutes of the default
    ``MPCPlanner(max_minutes=...).run``: converging traffic, more conflicts; every vehicle plans from that
    same state). The vehicles are called in turn, ``plan_rounds`` times, a fresh planner each call (the
    same draws), its closed loop built before the clock starts; best kept, every time in the JSON. Beside
    it the ratio to the legacy vehicle, :class:`~nftorch.planner.step.PlanInfo`'s breakdown of the best
    call (``rollout_time_s``: the search and repair rounds with their costs; ``chain_time_s``: the chain,
    the choice, a fallback's re-scoring), the candidates drawn and the feasible ones, and the aircraft
    pairs within 40 nm of each other in the state. Plotted as ``plan_time_vs_n.png``.
  * ``rollout_vs_b``: the candidates' rollout (``MPCPlanner.predict``) per substep against ``B``
    (``plan_batches``) at ``plan_aircraft`` from the initial state, per vehicle: what a substep costs
    whatever ``B`` (the per-operation overhead) against what grows with it.
  * ``plan_profile``: the default vehicle's plan step at ``plan_aircraft`` from both states under
    cProfile, its time put in exclusive parts (:data:`PROFILE_PARTS`: the filter, the field, the rest of
    the substep, the costs, ``torch.cat`` of the rounds' trajectories, ...) and the torch functions of
    largest own time; from the initial state its torch operations counted (``TorchDispatchMode``), the
    most dispatched of them, and their number priced at the time of one operation on a tiny tensor
    measured in the same run (a floor for the per-operation overhead).
  * ``search_variants``: the default vehicle's plan step at ``plan_aircraft`` with fewer search rounds or
    samples (:data:`SEARCH_VARIANTS`): what fewer, larger rollouts would save (the plans differ).

* ``plan_step`` (``--plan-step``, instead of every other section): the default vehicle's plan step
  alone at ``plan_sizes`` from both states, ``plan_rounds`` times, best kept, with PlanInfo's split and
  a digest of the plan (its ``z``, predicted trajectory and cost history). With ``--trees A,B,...``
  (git worktrees at the commits to compare) the section runs in a subprocess per tree
  (``PYTHONPATH=tree``, this script), the trees in turn, ``tree_rounds`` times; each tree keeps its
  best, beside its ratio to the first tree and whether its digests are the first tree's (the same
  plans and, from the 15-min state, the same flown state). The process CPU seconds of each step are
  kept beside the wall seconds (less sensitive to other processes on a shared machine), and the torch
  operations one more (untimed) call dispatches: deterministic, so it compares trees on a loaded machine.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import torch
from matplotlib.figure import Figure
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import explicit_options, fmt, git_commit, markdown_table, parse_args  # noqa: E402
from nftorch import MPCConfig, MPCPlanner, ModelConfig, resolve_scenario, simulate  # noqa: E402
from nftorch.goals import ParamGoals  # noqa: E402
from nftorch.io import atomic_write_text, savefig_atomic, write_result_json  # noqa: E402
from nftorch.physics.backup import MVPBackupLaw  # noqa: E402
from nftorch.physics.control import CONTROL_LAWS, SaturatedDipolarNFLaw  # noqa: E402
from nftorch.physics.mvp import mvp_components  # noqa: E402
from nftorch.rollout import rollout  # noqa: E402
from nftorch.simulation import initial_state  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "test_mvp_backup.py"  # the dense implementation


@dataclass
class Args:
    """The MVP backup's cost in the batched rollout (docs/performance.md)."""

    quick: bool = False
    """tiny budget (smoke test): A = 20, 40, one round, profile at A = 40, 30 min at A = 20, and the plan
    section (without --plan too) at A = 20, N = 20, 40, one repetition, 3 min flown, B = 4, 50"""
    aircraft: str = "20,40,60,80"
    """comma-separated aircraft counts A (traffic-A-s5001)"""
    batch: int = 300
    """candidates B per rollout"""
    segments: int = 2
    """horizon segments rolled out per measurement (30 substeps each)"""
    rounds: int = 3
    """timing rounds (the variants in turn, best round kept)"""
    crossing_min: float = 25.0
    """the 'crossing' state: minutes flown by the backup alone from the initial state"""
    profile_aircraft: int = 60
    """A of the profile section"""
    simulate_aircraft: int = 40
    """A of the float64 section"""
    simulate_min: float = 120.0
    """minutes of the float64 section"""
    plan: bool = False
    """also the plan section: one MPC plan step per law, the plan time against N for each vehicle, the rollout
    against B, the plan step's profile and search settings (slow: about 15 min; --quick runs it at its budget)"""
    plan_aircraft: int = 60
    """A of the plan section (its one step per law, its rollout against B and its profile)"""
    plan_sizes: str = "20,30,40,50,60,70,80"
    """comma-separated N of the plan time against N (traffic-N-s5001)"""
    plan_rounds: int = 3
    """repetitions of each plan step against N (the vehicles in turn, best kept)"""
    plan_flown_min: float = 15.0
    """the 'flown' state of the plan time against N: minutes of a default MPC run from the initial state"""
    plan_batches: str = "4,50,100,300"
    """comma-separated candidate counts B of the rollout against B at plan_aircraft"""
    seed: int = 0
    """seed of the candidates' goal parameters"""
    plan_step: bool = False
    """only the default vehicle's plan step at plan_sizes from both states, plan_rounds times (no other
    section), with a digest of each plan; see --trees"""
    trees: str = ""
    """with --plan-step: comma-separated git worktrees, the section run in each in turn (PYTHONPATH=tree),
    tree_rounds times, best per tree kept and compared with the first tree's"""
    tree_rounds: int = 2
    """with --trees: the trees in turn this many times"""
    states_cache: str = ""
    """a folder for the plan states (the 15-min run): read from there if an earlier run wrote them, else
    computed and written; with --trees, every tree then plans from the states of the first run (the first
    tree's, computed once)"""
    out: str = "experiments/results/bench_backup"
    """output directory"""


def load_reference():
    """``tests/test_mvp_backup.py`` as a module (its ``ReferenceMVPLaw``), or None without that file."""
    if not REFERENCE.is_file():
        return None
    spec = importlib.util.spec_from_file_location("_mvp_reference", REFERENCE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class Timed:
    """An on-board filter that adds its own wall time to ``seconds`` and, if ``record`` is a list,
    keeps a copy of its inputs every ``every``-th call."""

    def __init__(self, inner: Callable, record: list | None = None, every: int = 10):
        self.inner, self.seconds, self.calls, self.record, self.every = inner, 0.0, 0, record, every

    def __call__(self, *args):
        if self.record is not None and self.calls % self.every == 0:
            self.record.append(tuple(a.clone() if torch.is_tensor(a) else a for a in args))
        self.calls += 1
        started = time.perf_counter()
        out = self.inner(*args)
        self.seconds += time.perf_counter() - started
        return out


def timed_law(law: MVPBackupLaw, timer: dict, record: list | None = None) -> MVPBackupLaw:
    """``law`` whose on-board filter is :class:`Timed` (the last one built is ``timer['filter']``)."""

    class TimedLaw(type(law)):
        def onboard_filter(self, *args, **kwargs):
            timer["filter"] = Timed(super().onboard_filter(*args, **kwargs), record)
            return timer["filter"]

    return TimedLaw(law.gains, law.backup)


def problem(n_aircraft: int, crossing_min: float, batch: int, seed: int, order: torch.Tensor | None = None):
    """The planner, its float32 loop, the two start states ``{name: (x0 (B, A, 4), active (B, A))}`` and
    the candidates' goal parameters ``z`` ``(B, A, 6, 2)`` for ``traffic-{A}-s5001``; with ``order``
    (a permutation of the aircraft), the same problem with the aircraft in that order."""
    scenario = resolve_scenario(f"traffic-{n_aircraft}-s5001")
    model = ModelConfig(law="dnf-mvp")
    alone = simulate(scenario, minutes=crossing_min, model=model).trajectory
    order = torch.arange(n_aircraft) if order is None else order
    scenario = replace(scenario, aircraft=tuple(scenario.aircraft[k] for k in order.tolist()))
    planner = MPCPlanner(model=model)
    loop = planner.closed_loop(scenario, planner.dtype)
    states = {}
    for name, ctx in (("start", planner.context(scenario)),
                      ("crossing", planner.context(scenario, alone.states[0, order, -1].double(),
                                                   alone.active[0, order, -1]))):
        states[name] = (ctx.state.to(planner.dtype).unsqueeze(0).expand(batch, -1, -1).contiguous(),
                        ctx.active.unsqueeze(0).expand(batch, -1).contiguous())
    z = torch.rand(batch, n_aircraft, planner.config.horizon, 2, generator=torch.Generator().manual_seed(seed))
    return planner, loop, states, z[:, order]


def divergence(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    """Largest position difference (nm) of two ``(B, A, K + 1, 2)`` trajectories and the share of
    candidates that differ at all."""
    d = (a.double() - b.double()).abs()
    return float(d.max()), float((d.flatten(1).amax(1) > 0).double().mean())


def relabelled_reference(args: Args, reference, n_aircraft: int) -> dict[str, torch.Tensor]:
    """The reference's positions ``{state: (B, A, K + 1, 2)}`` on the same problem with the aircraft in
    another order (sums over partners then run in another order: a rounding-level change), put back
    in the original order."""
    order = torch.randperm(n_aircraft, generator=torch.Generator().manual_seed(1))
    planner, loop, states, z = problem(n_aircraft, args.crossing_min, args.batch, args.seed, order)
    lp = replace(loop, law=reference.ReferenceMVPLaw(loop.law.gains, loop.law.backup))
    out = {}
    for state, (x0, active) in states.items():
        with torch.no_grad():
            traj = rollout(lp, x0, ParamGoals(z, lp, planner.config.domain), args.segments,
                           planner.config.steps_per_segment, active)
        out[state] = traj.positions_nm[:, torch.argsort(order)]
    return out


def bench_rollouts(args: Args, reference) -> list[dict[str, Any]]:
    rows = []
    for n_aircraft in [int(a) for a in args.aircraft.split(",")]:
        planner, loop, states, z = problem(n_aircraft, args.crossing_min, args.batch, args.seed)
        steps = planner.config.steps_per_segment
        laws = {"saturated": SaturatedDipolarNFLaw(loop.law.gains), "mvp": loop.law}
        if reference is not None:
            laws["reference"] = reference.ReferenceMVPLaw(loop.law.gains, loop.law.backup)
            relabelled = relabelled_reference(args, reference, n_aircraft)
        for state, (x0, active) in states.items():
            best = {k: float("inf") for k in laws}
            filt = {k: float("inf") for k in laws}
            traj = {}
            for _ in range(args.rounds):
                for name, law in laws.items():
                    timer: dict = {}
                    lp = replace(loop, law=law if name == "saturated" else timed_law(law, timer))
                    with torch.no_grad():
                        started = time.perf_counter()
                        traj[name] = rollout(lp, x0, ParamGoals(z, lp, planner.config.domain), args.segments, steps,
                                             active)
                        best[name] = min(best[name], time.perf_counter() - started)
                    if "filter" in timer:
                        filt[name] = min(filt[name], timer["filter"].seconds)
            per = args.segments * steps
            row = {"A": n_aircraft, "state": state, "B": args.batch, "substeps": per,
                   "saturated_ms": 1e3 * best["saturated"] / per, "mvp_ms": 1e3 * best["mvp"] / per,
                   "mvp_filter_ms": 1e3 * filt["mvp"] / per, "mvp_over_saturated": best["mvp"] / best["saturated"]}
            if "reference" in laws:
                dq, differing = divergence(traj["mvp"].positions_nm, traj["reference"].positions_nm)
                dq_relabelled, differing_relabelled = divergence(relabelled[state], traj["reference"].positions_nm)
                row |= {"reference_ms": 1e3 * best["reference"] / per,
                        "reference_filter_ms": 1e3 * filt["reference"] / per,
                        "reference_over_saturated": best["reference"] / best["saturated"],
                        "reference_over_mvp": best["reference"] / best["mvp"],
                        "max_dq_nm": dq, "candidates_differing": differing,
                        "relabelled_max_dq_nm": dq_relabelled, "relabelled_candidates_differing": differing_relabelled}
            rows.append(row)
            print(f"A={n_aircraft} {state}: mvp / saturated {row['mvp_over_saturated']:.2f}"
                  + (f", reference / mvp {row['reference_over_mvp']:.1f}" if "reference" in laws else ""), flush=True)
    return rows


def bench_profile(args: Args, reference) -> dict[str, Any]:
    """The filter on the inputs of every 10th substep of one crossing rollout at ``profile_aircraft``."""
    planner, loop, states, z = problem(args.profile_aircraft, args.crossing_min, args.batch, args.seed)
    x0, active = states["crossing"]
    record: list = []
    timer: dict = {}
    lp = replace(loop, law=timed_law(loop.law, timer, record))
    with torch.no_grad():
        rollout(lp, x0, ParamGoals(z, lp, planner.config.domain), args.segments, planner.config.steps_per_segment,
                active)
    optimised = timer["filter"].inner
    filters = {"mvp": optimised}
    if reference is not None:
        filters["reference"] = reference.ReferenceMVPFilter(
            optimised.gains, optimised.radii, optimised.look_ahead, optimised.margin, optimised.sensing_range,
            optimised.speed_range, optimised.speed_reach, optimised.cancel_ratio,
            resume_when_clear=optimised.resume_when_clear)

    def pair_stage():
        for x, y, theta, u, cos_t, sin_t, act, control in record:
            mvp_components(x, y, u * cos_t, u * sin_t, act, optimised.radii, look_ahead=optimised.look_ahead,
                           margin=optimised.margin, sensing_range=optimised.sensing_range)

    def whole(f):
        def run():
            for inputs in record:
                f(*inputs)
        return run

    best = {k: float("inf") for k in ("pairs", *filters)}
    for _ in range(max(args.rounds, 5)):
        for name, fn in (("pairs", pair_stage), *((k, whole(f)) for k, f in filters.items())):
            started = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - started)
    calls = len(record)
    out: dict[str, Any] = {"A": args.profile_aircraft, "B": args.batch, "calls": calls,
                           "filter_ms": 1e3 * best["mvp"] / calls, "pairs_ms": 1e3 * best["pairs"] / calls,
                           "escape_ms": 1e3 * (best["mvp"] - best["pairs"]) / calls, "ops": {}}
    if "reference" in filters:
        out["reference_filter_ms"] = 1e3 * best["reference"] / calls
    for name, f in filters.items():
        passes = max(args.rounds, 3)
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(passes):
                whole(f)()
        events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
        total = sum(e.self_cpu_time_total for e in events)
        n = calls * passes
        out["ops"][name] = [{"op": e.key, "calls": e.count // n, "self_ms": e.self_cpu_time_total / 1e3 / n,
                             "share": e.self_cpu_time_total / total} for e in events[:10]]
        out["ops_per_call"] = out.get("ops_per_call", {}) | {name: sum(e.count for e in events) / n}
    return out


def bench_float64(args: Args, reference) -> dict[str, Any] | None:
    if reference is None:
        return None
    scenario = resolve_scenario(f"traffic-{args.simulate_aircraft}-s5001")
    law = reference.ReferenceMVPLaw
    CONTROL_LAWS.setdefault(law.name, law)
    runs = {name: simulate(scenario, minutes=args.simulate_min, model=ModelConfig(law=name))
            for name in ("dnf-mvp", law.name)}
    a, b = (runs[k].trajectory for k in ("dnf-mvp", law.name))
    same_shape = a.states.shape == b.states.shape
    diff = (a.positions_nm - b.positions_nm).abs().max() if same_shape else torch.tensor(float("nan"))
    return {"A": args.simulate_aircraft, "minutes": args.simulate_min,
            "bit_identical": same_shape and torch.equal(a.states, b.states),
            "max_dq_nm": float(diff), "min_separation_nm": [runs[k].metrics.min_separation_nm for k in runs],
            "los_count": [runs[k].metrics.los_count for k in runs]}


def bench_plan(args: Args, reference) -> dict[str, Any]:
    """One plan step per law, and a cProfile of the ``dnf-mvp`` one: the nftorch functions with the
    largest cumulative time."""
    import cProfile
    import pstats

    scenario = resolve_scenario(f"traffic-{args.plan_aircraft}-s5001")
    names = ["dnf-saturated", "dnf-mvp"]
    if reference is not None:
        CONTROL_LAWS.setdefault(reference.ReferenceMVPLaw.name, reference.ReferenceMVPLaw)
        names.append(reference.ReferenceMVPLaw.name)
    seconds, plans = {}, {}
    for name in names:
        planner = MPCPlanner(model=ModelConfig(law=name))
        started = time.perf_counter()
        plans[name], _ = planner.plan(scenario)
        seconds[name] = time.perf_counter() - started
        print(f"plan {name}: {seconds[name]:.1f} s", flush=True)
    rows = [{"law": k, "A": args.plan_aircraft, "seconds": s, "over_saturated": s / seconds["dnf-saturated"]}
            for k, s in seconds.items()]
    out: dict[str, Any] = {"steps": rows}
    if reference is not None:
        out["same_plan_as_reference"] = bool(torch.equal(plans["dnf-mvp"].z, plans[names[-1]].z))
    profiler = cProfile.Profile()
    planner = MPCPlanner(model=ModelConfig(law="dnf-mvp"))
    profiler.enable()
    planner.plan(scenario)
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # {(file, line, name): (calls, primitive, tottime, cumtime, callers)}
    total = max(v[3] for v in stats.values())
    mine = [(f"{Path(k[0]).parent.name}/{Path(k[0]).name}:{k[2]}", v[0], v[3]) for k, v in stats.items()
            if "nftorch" in k[0] and "bench_backup" not in k[0]]
    mine.sort(key=lambda r: r[2], reverse=True)
    out["profile"] = [{"function": f, "calls": c, "cumulative_s": t, "share": t / total} for f, c, t in mine[:16]]
    return out


#: the vehicles of the plan time against N: the default (``ModelConfig()``: the flyable vehicle with the on-board
#: MVP backup and its resume rule, "dnf-mvp-resume"), the same without the resume rule ("dnf-mvp", the default
#: until 2026-12-25; the committed tables before then call the default "default" and the rule "resume"), the
#: flyable vehicle without the backup, and the default before issue 33
VEHICLES = {"default": ModelConfig(), "no-resume": ModelConfig(law="dnf-mvp"),
            "dnf-saturated": ModelConfig(law="dnf-saturated"), "legacy": ModelConfig.legacy()}

#: the parts of a substep (nothing nested between them): ``part: [(file, function, caller file or None)]``
SUBSTEP_PARTS = {
    "on-board filter (MVPFilter)": [("physics/backup.py", "__call__", None)],
    "field (field_components)": [("physics/field.py", "field_components", None)],
    "law and filed-speed hold": [("physics/control.py", "components", None),
                                 ("physics/control.py", "hold_filed_speed", None)],
    "terminal pursuit": [("physics/terminal.py", "terminal_heading_goal", None)],
    "vehicle step": [("physics/dynamics.py", "step_components", None)],
}
SUBSTEP_REST = "substep, the rest (freeze, arrival test)"
ROLLOUT_REST = "rollout outside the substeps (near pairs, goals, stacking the trajectory)"

#: the exclusive parts a plan step's cProfile time is put in: ``(part, [(file, function, caller file or None)],
#: minus)``: the cumulative time of those functions (of the calls from that caller's file only, where one is
#: named), less the parts named in ``minus`` (nested inside them); "the rest of the step" is what is left
PROFILE_PARTS = (
    *((part, functions, ()) for part, functions in SUBSTEP_PARTS.items()),
    (SUBSTEP_REST, [("physics/substep.py", "substep", None)], tuple(SUBSTEP_PARTS)),
    (ROLLOUT_REST, [("nftorch/rollout.py", "rollout", None)], (*SUBSTEP_PARTS, SUBSTEP_REST)),
    ("hard costs (separation, envelope, cost)", [("planner/prediction.py", "hard_cost", None)], ()),
    ("torch.cat of the rounds' candidates (trajectories, costs, z)",
     [("planner/step.py", "_cat_trajectories", None), ("planner/step.py", "_cat_evals", None),
      ("planner/step.py", "_cat", None)], ()),
    ("involved: pair distances of the anchors' rollout", [("planner/step.py", "involved", None)], ()),
    ("proposals (sample, log_prob)", [("nftorch/proposals.py", "sample", "planner/step.py"),
                                      ("nftorch/proposals.py", "log_prob", "planner/step.py")], ()),
    ("chain and ranking", [("nftorch/sampler.py", "annealing_sampler", None),
                           ("nftorch/costs.py", "ranking", None)], ()),
)


def _cumulative(stats: dict, file: str, name: str, caller: str | None = None) -> float:
    """Cumulative seconds of the profiled function ``name`` in a file ending in ``file`` (only the calls from a
    file ending in ``caller`` if given)."""
    total = 0.0
    for (path, _, fn), (_, _, _, cum, callers) in stats.items():
        if fn != name or not path.replace("\\", "/").endswith(file):
            continue
        if caller is None:
            total += cum
        else:
            total += sum(v[3] for (cpath, _, _), v in callers.items() if cpath.replace("\\", "/").endswith(caller))
    return total


def profile_parts(stats: dict, total: float) -> list[dict[str, Any]]:
    """A plan step's cProfile ``stats`` put in the exclusive :data:`PROFILE_PARTS`, with their shares of ``total``."""
    seconds: dict[str, float] = {}
    for part, functions, minus in PROFILE_PARTS:
        seconds[part] = sum(_cumulative(stats, *f) for f in functions) - sum(seconds[m] for m in minus)
    # involved() rolls its anchors out: that rollout is in the rollout parts already
    rolled = _cumulative(stats, "planner/prediction.py", "predict", "planner/step.py")
    seconds["involved: pair distances of the anchors' rollout"] -= rolled
    seconds["the rest of the step"] = total - sum(seconds.values())
    return [{"part": k, "seconds": v, "share": v / total} for k, v in seconds.items()]


class OpCounter(TorchDispatchMode):
    """Counts the torch operations dispatched (every kernel call, views included)."""

    def __init__(self):
        super().__init__()
        self.count = 0
        self.by_op: dict[str, int] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        self.by_op[func.overloadpacket.__name__] = self.by_op.get(func.overloadpacket.__name__, 0) + 1
        return func(*args, **(kwargs or {}))

    def top(self, k: int) -> list[dict[str, Any]]:
        """The ``k`` most dispatched operations: ``[{"op", "calls"}]``."""
        return [{"op": op, "calls": c} for op, c in sorted(self.by_op.items(), key=lambda kv: kv[1], reverse=True)[:k]]


def tiny_op_seconds(repeats: int = 20000) -> float:
    """Median seconds of one eager operation on 8-element tensors (``add``, ``mul``, ``where``, ``index_select``,
    ``sum``): the fixed cost each operation pays whatever its size."""
    a, b = torch.rand(8), torch.rand(8)
    mask, index = a > 0.5, torch.tensor([1, 3])
    ops = (lambda: a + b, lambda: a * b, lambda: torch.where(mask, a, b), lambda: a.index_select(0, index),
           lambda: a.sum())
    times = []
    with torch.inference_mode():
        for op in ops:
            started = time.perf_counter()
            for _ in range(repeats):
                op()
            times.append((time.perf_counter() - started) / repeats)
    return sorted(times)[len(times) // 2]


def pairs_within(scenario, state: torch.Tensor | None, active: torch.Tensor | None, range_nm: float = 40.0) -> int:
    """Pairs of flying aircraft within ``range_nm`` of each other in internal ``state`` ``(A, 4)`` (None: the
    scenario's initial state)."""
    if state is None:
        state, active = initial_state(scenario)[0], torch.ones(scenario.n_aircraft, dtype=torch.bool)
    pos = state[:, :2].double() * scenario.workspace_radius_nm
    d = torch.cdist(pos[active], pos[active])
    return int((d < range_nm).triu(1).sum())


def plan_states(scenario, minutes: float) -> dict[str, tuple]:
    """``{state: (state (A, 4) internal or None, active (A,) or None, previous plan (A, N, 2) or None)}``:
    ``start`` (the initial state) and ``flown`` (after ``minutes`` of the default MPC run)."""
    flown = MPCPlanner(max_minutes=minutes).run(scenario)
    traj = flown.trajectory
    return {"start": (None, None, None),
            "flown": (traj.states[0, :, -1], traj.active[0, :, -1], flown.applied_z[-1])}


def plan_setup(args: Args, setups: dict[int, tuple], n: int) -> tuple:
    """``(scenario, plan_states)`` of ``traffic-{n}-s5001``, from ``setups`` (built and added there if missing;
    with ``states_cache``, read from that folder where an earlier run wrote them)."""
    if n not in setups:
        scenario = resolve_scenario(f"traffic-{n}-s5001")
        cache = Path(args.states_cache) / f"states_{n}_{args.plan_flown_min:g}.pt" if args.states_cache else None
        if cache is not None and cache.exists():
            states = torch.load(cache, weights_only=False)
        else:
            states = plan_states(scenario, args.plan_flown_min)
            if cache is not None:
                cache.parent.mkdir(parents=True, exist_ok=True)
                torch.save(states, cache)
        setups[n] = (scenario, states)
    return setups[n]


def timed_plan(model: ModelConfig, scenario, state, active, previous, cpu: list | None = None):
    """One plan step of a fresh ``MPCPlanner(MPCConfig(model=model))`` (its closed loop built before the clock
    starts): ``(wall seconds, Plan, PlanInfo)``; its process CPU seconds appended to ``cpu`` if given."""
    planner = MPCPlanner(MPCConfig(model=model))
    planner.context(scenario)  # builds the closed loop (cached): the first step's cost, not the step's
    started, cpu_started = time.perf_counter(), time.process_time()
    plan, info = planner.plan(scenario, state, active, previous, internal=True)
    if cpu is not None:
        cpu.append(time.process_time() - cpu_started)
    return time.perf_counter() - started, plan, info


def bench_plan_vs_n(args: Args) -> tuple[list[dict[str, Any]], dict[int, tuple]]:
    """Seconds per plan step against N for each vehicle from both states (the module docstring), and the
    scenarios and states per N (for the profile)."""
    rows, setups = [], {}
    for n in [int(v) for v in args.plan_sizes.split(",")]:
        scenario, states = plan_setup(args, setups, n)
        times: dict[tuple[str, str], list[float]] = {(st, v): [] for st in states for v in VEHICLES}
        best_info: dict[tuple[str, str], Any] = {}
        for _ in range(args.plan_rounds):
            for st, (state, active, previous) in states.items():
                for vehicle, model in VEHICLES.items():
                    wall, _, info = timed_plan(model, scenario, state, active, previous)
                    if wall < min(times[st, vehicle], default=math.inf):
                        best_info[st, vehicle] = info
                    times[st, vehicle].append(wall)
        for st, (state, active, _) in states.items():
            pairs = pairs_within(scenario, state, active)
            legacy = min(times[st, "legacy"])
            for vehicle in VEHICLES:
                t, info = times[st, vehicle], best_info[st, vehicle]
                rows.append({"N": n, "state": st, "vehicle": vehicle, "seconds": min(t), "all_seconds": t,
                             "median_seconds": statistics.median(t), "over_legacy": min(t) / legacy,
                             "rollout_time_s": info.rollout_time_s, "chain_time_s": info.chain_time_s,
                             "refine_time_s": info.refine_time_s, "plan_time_s": info.plan_time_s,
                             "outside_s": min(t) - info.plan_time_s, "candidates": len(info.cost_history),
                             "feasible": info.feasible_count, "fallback": info.fallback, "pairs_40nm": pairs,
                             "flying": int(scenario.n_aircraft if active is None else active.sum())})
            for r in rows[-len(VEHICLES):]:
                r["load_1min"] = os.getloadavg()[0]
            print(f"plan N={n} {st}: " + ", ".join(f"{v} {min(times[st, v]):.2f} s" for v in VEHICLES), flush=True)
    return rows, setups


def bench_rollout_vs_b(args: Args) -> list[dict[str, Any]]:
    """The candidates' rollout per substep against B at ``plan_aircraft`` from the initial state, per vehicle
    (uniform random ``z``; the vehicles in turn, best of ``plan_rounds``)."""
    scenario = resolve_scenario(f"traffic-{args.plan_aircraft}-s5001")
    planners = {v: MPCPlanner(MPCConfig(model=m)) for v, m in VEHICLES.items()}
    cfg = planners["default"].config
    state = planners["default"].context(scenario).state
    gen = torch.Generator().manual_seed(args.seed)
    rows = []
    for batch in [int(b) for b in args.plan_batches.split(",")]:
        z = torch.rand(batch, scenario.n_aircraft, cfg.horizon, 2, generator=gen, dtype=planners["default"].dtype)
        best = {v: math.inf for v in planners}
        for _ in range(args.plan_rounds):
            for v, planner in planners.items():
                with torch.inference_mode():
                    started = time.perf_counter()
                    planner.predict(scenario, state, z)
                    best[v] = min(best[v], time.perf_counter() - started)
        per = cfg.horizon * cfg.steps_per_segment
        rows.append({"A": args.plan_aircraft, "B": batch, "substeps": per,
                     **{f"{v}_ms": 1e3 * t / per for v, t in best.items()}})
        print(f"rollout A={args.plan_aircraft} B={batch}: "
              + ", ".join(f"{v} {1e3 * t / per:.2f} ms/substep" for v, t in best.items()), flush=True)
    return rows


def bench_plan_profile(args: Args, setups: dict[int, tuple], rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The default vehicle's plan step at ``plan_aircraft`` from both states under cProfile (its exclusive
    parts, and the torch functions of largest own time), with its torch operations counted from the initial
    state (the module docstring). The unprofiled time is the plan time against N's where it has this N."""
    import cProfile
    import pstats

    n = args.plan_aircraft
    scenario, states = plan_setup(args, setups, n)
    tiny = tiny_op_seconds()
    out = []
    for st, (state, active, previous) in states.items():
        measured = [r["seconds"] for r in rows if (r["N"], r["state"], r["vehicle"]) == (n, st, "default")]
        plain = measured[0] if measured else min(timed_plan(ModelConfig(), scenario, state, active, previous)[0]
                                                 for _ in range(args.plan_rounds))
        planner = MPCPlanner(MPCConfig(model=ModelConfig()))
        planner.context(scenario)
        profiler = cProfile.Profile()
        profiler.enable()
        planner.plan(scenario, state, active, previous, internal=True)
        profiler.disable()
        stats = pstats.Stats(profiler).stats  # {(file, line, name): (calls, primitive, tottime, cumtime, callers)}
        total = _cumulative(stats, "planner/mpc.py", "plan")
        rollouts, substeps = (sum(v[0] for (path, _, fn), v in stats.items() if fn == name and path.endswith(file))
                              for file, name in (("nftorch/rollout.py", "rollout"), ("physics/substep.py", "substep")))
        builtins = sorted(((fn, v[0], v[2]) for (path, _, fn), v in stats.items() if path == "~" and "torch" in fn),
                          key=lambda r: r[2], reverse=True)
        row = {"A": n, "state": st, "plain_s": plain, "profiled_s": total, "rollouts": rollouts, "substeps": substeps,
               "parts": profile_parts(stats, total), "tiny_op_us": 1e6 * tiny,
               "torch_functions": [{"function": f, "calls": c, "own_s": t, "share": t / total}
                                   for f, c, t in builtins[:12]]}
        if st == "start":  # the count is deterministic, and about the same from either state
            counter = OpCounter()
            with counter:
                MPCPlanner(MPCConfig(model=ModelConfig())).plan(scenario, state, active, previous, internal=True)
            row |= {"ops": counter.count, "ops_floor_s": counter.count * tiny, "top_ops": counter.top(12)}
        out.append(row)
        print(f"profile N={n} {st}: {plain:.2f} s", flush=True)
    return out


#: the search settings timed against the default's at ``plan_aircraft`` (flat ``MPCConfig`` options): fewer
#: and larger rollouts, or fewer candidates; the plans they find differ (not evaluated here)
SEARCH_VARIANTS = {"default (6 rounds of 50)": {}, "3 rounds of 100": {"search_rounds": 3},
                   "1 round of 300": {"search_rounds": 1}, "150 samples (6 rounds of 25)": {"samples": 150}}


def bench_search_variants(args: Args, setups: dict[int, tuple]) -> list[dict[str, Any]]:
    """The default vehicle's plan step at ``plan_aircraft`` under :data:`SEARCH_VARIANTS` (in turn, best of
    ``plan_rounds``), from both states (with ``--quick`` the initial state only)."""
    n = args.plan_aircraft
    scenario, states = plan_setup(args, setups, n)
    rows = []
    for st, (state, active, previous) in states.items():
        if args.quick and st != "start":
            continue
        best: dict[str, tuple[float, Any]] = {}
        for _ in range(args.plan_rounds):
            for name, options in SEARCH_VARIANTS.items():
                planner = MPCPlanner(MPCConfig(model=ModelConfig()).with_options(**options))
                planner.context(scenario)
                started = time.perf_counter()
                _, info = planner.plan(scenario, state, active, previous, internal=True)
                wall = time.perf_counter() - started
                if wall < best.get(name, (math.inf,))[0]:
                    best[name] = (wall, info)
        base = best[next(iter(SEARCH_VARIANTS))][0]
        for name, (wall, info) in best.items():
            rows.append({"A": n, "state": st, "variant": name, "seconds": wall, "over_default": wall / base,
                         "candidates": len(info.cost_history), "feasible": info.feasible_count,
                         "fallback": info.fallback, "best_cost": info.best_cost})
        print(f"search variants N={n} {st}: " + ", ".join(f"{k} {v[0]:.2f} s" for k, v in best.items()), flush=True)
    return rows


def plot_plan_vs_n(rows: list[dict[str, Any]], path: Path, minutes: float) -> None:
    """Seconds per plan step against N, log y: one colour per vehicle, solid from the initial state, dashed from
    the flown one, a hollow marker where the step found no feasible plan (a fallback step); the 1 s target dotted."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    fig = Figure(figsize=(7.0, 4.6), layout="constrained")
    ax = fig.add_subplot()
    colours = dict(zip(VEHICLES, ("C0", "C3", "C1", "C2")))
    for vehicle in VEHICLES:
        for st, style in (("start", "-"), ("flown", "--")):
            pts = sorted((r["N"], r["seconds"], r["fallback"]) for r in rows
                         if r["vehicle"] == vehicle and r["state"] == st)
            if not pts:
                continue
            label = f"{vehicle}, {'initial state' if st == 'start' else f'after {minutes:g} min'}"
            ax.plot([n for n, _, _ in pts], [t for _, t, _ in pts], style, color=colours[vehicle], label=label)
            for fell_back in (False, True):
                sel = [(n, t) for n, t, f in pts if f == fell_back]
                if sel:
                    ax.plot(*zip(*sel), "o", color=colours[vehicle], markerfacecolor="white" if fell_back else None)
    ax.plot([], [], "o", color="0.3", markerfacecolor="white", label="no feasible plan (fallback)")
    ax.axhline(1.0, color="0.4", linestyle=":", linewidth=1.0, label="1 s")
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("aircraft N (traffic-N-s5001)")
    ax.set_ylabel("seconds per plan step (best of the repetitions)")
    ax.set_title("One MPC plan step, 300 candidates, one thread")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    savefig_atomic(fig, path)

def report_md(report: dict[str, Any]) -> str:
    rows = report["rollout"]
    ref = any("reference_ms" in r for r in rows)
    head = ["A", "state", "saturated ms/substep", "dnf-mvp ms/substep", "its filter", "dnf-mvp / saturated"]
    if ref:
        head += ["reference ms/substep", "its filter", "reference / saturated", "reference / dnf-mvp",
                 "max |dq| nm", "candidates differing", "reference relabelled: max |dq| nm", "differing"]
    body = []
    for r in rows:
        line = [r["A"], r["state"], fmt(r["saturated_ms"], ".3f"), fmt(r["mvp_ms"], ".3f"),
                fmt(r["mvp_filter_ms"], ".3f"), fmt(r["mvp_over_saturated"], ".2f")]
        if ref:
            line += [fmt(r["reference_ms"], ".3f"), fmt(r["reference_filter_ms"], ".3f"),
                     fmt(r["reference_over_saturated"], ".2f"), fmt(r["reference_over_mvp"], ".1f"),
                     f"{r['max_dq_nm']:.2g}", f"{100 * r['candidates_differing']:.1f} %",
                     f"{r['relabelled_max_dq_nm']:.2g}", f"{100 * r['relabelled_candidates_differing']:.1f} %"]
        body.append(line)
    md = [f"## Rollout (B = {rows[0]['B']}, {rows[0]['substeps']} substeps, float32, best of {report['rounds']})",
          "", markdown_table(head, body)]
    p = report["profile"]
    md += ["", f"## Profile (A = {p['A']}, B = {p['B']}, crossing, {p['calls']} filter calls)", "",
           f"dnf-mvp filter {p['filter_ms']:.3f} ms a call: pair stage {p['pairs_ms']:.3f} ms, "
           f"escape {p['escape_ms']:.3f} ms"
           + (f"; reference filter {p['reference_filter_ms']:.3f} ms" if "reference_filter_ms" in p else "")
           + "; torch operations a call: " + ", ".join(f"{k} {v:.0f}" for k, v in p["ops_per_call"].items())]
    for name, ops in p["ops"].items():
        md += ["", f"{name}: top operations (self CPU, per call)", "",
               markdown_table(["op", "calls", "ms", "share"],
                              [[o["op"], o["calls"], fmt(o["self_ms"], ".3f"), f"{100 * o['share']:.1f} %"]
                               for o in ops])]
    f64 = report.get("float64")
    if f64:
        md += ["", f"## float64: the backup alone, traffic-{f64['A']}-s5001, {f64['minutes']:g} min", "",
               f"bit for bit: {f64['bit_identical']}; max |dq| {f64['max_dq_nm']:.3g} nm; "
               f"closest approach {f64['min_separation_nm'][0]:.4f} / {f64['min_separation_nm'][1]:.4f} nm; "
               f"LoS {f64['los_count'][0]} / {f64['los_count'][1]} (dnf-mvp / reference)"]
    plan = report.get("plan")
    if plan:
        md += ["", "## One plan step (initial state)", "",
               markdown_table(["law", "A", "s", "/ saturated"],
                              [[r["law"], r["A"], fmt(r["seconds"], ".1f"), fmt(r["over_saturated"], ".2f")]
                               for r in plan["steps"]])]
        if "same_plan_as_reference" in plan:
            md.append(f"\ndnf-mvp's plan equals the reference's: {plan['same_plan_as_reference']}")
        md += ["", "dnf-mvp plan step, cProfile: nftorch functions by cumulative time", "",
               markdown_table(["function", "calls", "s", "share"],
                              [[r["function"], r["calls"], fmt(r["cumulative_s"], ".2f"), f"{100 * r['share']:.0f} %"]
                               for r in plan["profile"]])]
    if report.get("plan_vs_n"):
        md += plan_vs_n_md(report)
    return "\n".join(md) + "\n"


def plan_vs_n_md(report: dict[str, Any]) -> list[str]:
    """The plan time against N, the rollout against B and the plan step's profile, as markdown."""
    args, rows = report["args"], report["plan_vs_n"]
    by = {(r["N"], r["state"], r["vehicle"]): r for r in rows}
    keys = sorted({(r["N"], r["state"]) for r in rows}, key=lambda k: (k[1] != "start", k[0]))
    flown = f"flown {args['plan_flown_min']:g} min"
    md = ["", f"## Plan step against N (traffic-N-s5001, best of {args['plan_rounds']}, the vehicles in turn)", "",
          f"'start': the initial state; '{flown}': after {args['plan_flown_min']:g} min of the default "
          "MPCPlanner's run (its last plan as warm start), the same state for every vehicle. Seconds per "
          "MPCPlanner(MPCConfig(model=M)).plan, and the ratio to the legacy vehicle in this run; (fallback): "
          "the step found no feasible plan; load after N: the 1-min load average when that N was done.", "",
          markdown_table(["N", "state", "flying", "pairs < 40 nm", *(f"{v} s" for v in VEHICLES),
                          *(f"{v} / legacy" for v in VEHICLES if v != "legacy"), "load after N"],
                         [[n, st if st == "start" else flown, by[n, st, "legacy"]["flying"],
                           by[n, st, "legacy"]["pairs_40nm"],
                           *(fmt(by[n, st, v]["seconds"], ".2f") + (" (fallback)" if by[n, st, v]["fallback"] else "")
                             for v in VEHICLES),
                           *(fmt(by[n, st, v]["over_legacy"], ".2f") for v in VEHICLES if v != "legacy"),
                           fmt(by[n, st, "legacy"].get("load_1min", math.nan), ".1f")]
                          for n, st in keys])]
    md += ["", "PlanInfo of the best call: rollout_time_s (search and repair rounds: rollouts, costs, "
           "proposals), chain_time_s (chain, choice, a fallback's re-scoring), outside (context and assembly: "
           "wall - plan_time_s); candidates drawn, feasible ones, fallback; every repetition's seconds", "",
           markdown_table(["N", "state", "vehicle", "s", "median s", "rollout_time_s", "chain_time_s", "outside s",
                           "candidates", "feasible", "fallback", "all s"],
                          [[n, st if st == "start" else flown, v, fmt(r["seconds"], ".2f"),
                            fmt(r["median_seconds"], ".2f"), fmt(r["rollout_time_s"], ".2f"),
                            fmt(r["chain_time_s"], ".3f"), fmt(r["outside_s"], ".3f"), r["candidates"], r["feasible"],
                            "yes" if r["fallback"] else "no", " / ".join(f"{t:.2f}" for t in r["all_seconds"])]
                           for n, st in keys for v in VEHICLES for r in [by[n, st, v]]])]
    rb = report.get("rollout_vs_b") or []
    if rb:
        md += ["", f"## Candidates' rollout against B (A = {rb[0]['A']}, initial state, {rb[0]['substeps']} "
               "substeps, MPCPlanner.predict, best of 3): ms per substep", "",
               markdown_table(["B", *VEHICLES, *(f"{v} per candidate" for v in VEHICLES)],
                              [[r["B"], *(fmt(r[f"{v}_ms"], ".2f") for v in VEHICLES),
                                *(fmt(r[f"{v}_ms"] / r["B"], ".4f") for v in VEHICLES)] for r in rb])]
    sv = report.get("search_variants") or []
    if sv:
        md += ["", f"## Search settings, default vehicle, N = {sv[0]['A']} (best of {args['plan_rounds']}, in turn): "
               "plan time only, the plans differ", "",
               markdown_table(["state", "search", "s", "/ default", "candidates", "feasible", "fallback", "best cost"],
                              [[r["state"] if r["state"] == "start" else flown, r["variant"], fmt(r["seconds"], ".2f"),
                                fmt(r["over_default"], ".2f"), r["candidates"], r["feasible"],
                                "yes" if r["fallback"] else "no", fmt(r["best_cost"], ".1f")] for r in sv])]
    for p in report.get("plan_profile") or []:
        st = p["state"] if p["state"] == "start" else flown
        md += ["", f"## Default vehicle's plan step, N = {p['A']}, {st}: where the time goes", "",
               f"{p['plain_s']:.2f} s unprofiled, {p['profiled_s']:.2f} s under cProfile; {p['rollouts']} rollouts, "
               f"{p['substeps']} substeps"
               + (f"; {p['ops']} torch operations dispatched x {p['tiny_op_us']:.2f} us (one operation on 8-element "
                  f"tensors, median of 5 kinds, this run) = {p['ops_floor_s']:.2f} s, "
                  f"{100 * p['ops_floor_s'] / p['plain_s']:.0f} % of the unprofiled step" if "ops" in p else ""), "",
               markdown_table(["part (cProfile, exclusive)", "s", "share"],
                              [[r["part"], fmt(r["seconds"], ".3f"), f"{100 * r['share']:.1f} %"] for r in p["parts"]]),
               "", "torch functions called by name, by own time (cProfile; operators such as * are in their callers)",
               "", markdown_table(["function", "calls", "own s", "share"],
                                  [[f["function"], f["calls"], fmt(f["own_s"], ".3f"), f"{100 * f['share']:.1f} %"]
                                   for f in p["torch_functions"]])]
        if "top_ops" in p:
            md += ["", "most dispatched operations", "",
                   markdown_table(["op", "calls"], [[o["op"], o["calls"]] for o in p["top_ops"]])]
    return md


QUICK = dict(aircraft="20,40", rounds=1, segments=1, profile_aircraft=40, simulate_aircraft=20, simulate_min=30.0,
             plan=True, plan_aircraft=20, plan_sizes="20,40", plan_rounds=1, plan_flown_min=3.0,
             plan_batches="4,50")  # the --quick budget


def plan_digest(plan, info) -> str:
    """A digest of a plan step's result: its ``z``, predicted trajectory, cost history and choice."""
    h = hashlib.sha256()
    for t in (plan.z, plan.predicted.states, plan.predicted.inputs, plan.predicted.active):
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    h.update(repr((info.cost_history, info.best_index, info.feasible_count, info.fallback)).encode())
    return h.hexdigest()[:16]


def bench_plan_step(args: Args) -> list[dict[str, Any]]:
    """The default vehicle's plan step at ``plan_sizes`` from both states, best of ``plan_rounds``, with the
    plan's digest (the module docstring)."""
    rows, setups = [], {}
    model = VEHICLES["default"]
    for n in [int(v) for v in args.plan_sizes.split(",")]:
        scenario, states = plan_setup(args, setups, n)
        for st, (state, active, previous) in states.items():
            times, cpu, digests, best = [], [], set(), None
            for _ in range(args.plan_rounds):
                wall, plan, info = timed_plan(model, scenario, state, active, previous, cpu)
                if wall < min(times, default=math.inf):
                    best = info
                times.append(wall)
                digests.add(plan_digest(plan, info))
            counter = OpCounter()  # one more call, untimed: the operations it dispatches (deterministic)
            with counter:
                timed_plan(model, scenario, state, active, previous)
            rows.append({"N": n, "state": st, "seconds": min(times), "all_seconds": times, "torch_ops": counter.count,
                         "cpu_seconds": min(cpu), "all_cpu_seconds": cpu,
                         "rollout_time_s": best.rollout_time_s, "chain_time_s": best.chain_time_s,
                         "feasible": best.feasible_count, "fallback": best.fallback,
                         "digest": ",".join(sorted(digests)), "load_1min": os.getloadavg()[0]})
            print(f"plan step N={n} {st}: {min(times):.3f} s, {min(cpu):.3f} CPU s, {counter.count} torch operations "
                  f"(digest {rows[-1]['digest']})", flush=True)
    return rows


def bench_trees(args: Args) -> dict[str, Any]:
    """``--plan-step`` in a subprocess per tree of ``--trees``, the trees in turn (the module docstring)."""
    trees = [str(Path(t).resolve()) for t in args.trees.split(",") if t]
    passed = ["--plan-step", "--plan-sizes", args.plan_sizes, "--plan-rounds", str(args.plan_rounds),
              "--plan-flown-min", str(args.plan_flown_min), "--states-cache", args.states_cache]
    runs: dict[str, list[list[dict[str, Any]]]] = {t: [] for t in trees}
    for r in range(args.tree_rounds):
        for k, tree in enumerate(trees):
            out = Path(args.out) / f"tree{k}_round{r}"
            env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS="1")
            subprocess.run([sys.executable, str(Path(__file__).resolve()), *passed, "--out", str(out)], env=env,
                           check=True)
            run = json.loads((out / "bench_backup.json").read_text())
            if run["nftorch"] != tree:
                raise RuntimeError(f"the run for {tree} imported nftorch from {run['nftorch']}")
            runs[tree].append(run["plan_step"])
    commits = {t: subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=t, capture_output=True, text=True)
               .stdout.strip() for t in trees}
    rows = []
    for key in [(row["N"], row["state"]) for row in runs[trees[0]][0]]:
        first = None
        for tree in trees:
            mine = [row for run in runs[tree] for row in run if (row["N"], row["state"]) == key]
            best = min(mine, key=lambda row: row["seconds"])
            digests = {row["digest"] for row in mine}
            cpu = min(t for row in mine for t in row["all_cpu_seconds"])
            first = first or (best["seconds"], digests, cpu, best["torch_ops"])
            rows.append({"N": key[0], "state": key[1], "tree": tree, "commit": commits[tree],
                         "seconds": best["seconds"], "all_seconds": [t for row in mine for t in row["all_seconds"]],
                         "torch_ops": best["torch_ops"], "ops_over_first": best["torch_ops"] / first[3],
                         "cpu_seconds": cpu, "all_cpu_seconds": [t for row in mine for t in row["all_cpu_seconds"]],
                         "over_first": best["seconds"] / first[0], "cpu_over_first": cpu / first[2],
                         "same_plan": digests == first[1],
                         "digest": ",".join(sorted(digests)), "load_1min": [row["load_1min"] for row in mine]})
    return {"trees": trees, "commits": commits, "rows": rows}


def trees_md(report: dict[str, Any]) -> list[str]:
    t = report["trees"]
    rows = [[r["N"], r["state"], r["commit"], fmt(r["seconds"], ".3f"), fmt(r["over_first"], ".2f"),
             fmt(r["cpu_seconds"], ".3f"), fmt(r["cpu_over_first"], ".2f"), r["torch_ops"],
             fmt(r["ops_over_first"], ".3f"), "yes" if r["same_plan"] else "**no**",
             " ".join(fmt(v, ".2f") for v in r["all_seconds"]),
             " ".join(fmt(v, ".1f") for v in r["load_1min"])] for r in t["rows"]]
    return ["", f"## Plan step per tree (default vehicle, best of {report['args']['plan_rounds']} x "
            f"{report['args']['tree_rounds']}, trees in turn)", "",
            markdown_table(["N", "state", "commit", "s", "/ first", "CPU s", "CPU / first", "torch ops", "ops / first",
                            "same plan", "every s",
                            "1-min load"], rows)]


def main(argv=None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(Args, argv)
    if args.quick:  # the quick budget, for the options not given
        given = explicit_options(Args, argv)
        args = replace(args, **{k: v for k, v in QUICK.items() if k not in given})
    torch.set_num_threads(1)
    if args.plan_step:
        report: dict[str, Any] = {"args": vars(args), "commit": git_commit(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                                  "load": list(os.getloadavg()), "torch": torch.__version__,
                                  "nftorch": str(Path(sys.modules["nftorch"].__file__).resolve().parents[1])}
        if args.trees:
            report["trees"] = bench_trees(args)
            md = "\n".join(["# Plan step per tree", *trees_md(report)]) + "\n"
        else:
            report["plan_step"] = bench_plan_step(args)
            md = "\n".join(["# Plan step", "", markdown_table(
                ["N", "state", "s", "rollout s", "chain s", "torch ops", "feasible", "digest", "1-min load"],
                [[r["N"], r["state"], fmt(r["seconds"], ".3f"), fmt(r["rollout_time_s"], ".3f"), fmt(r["chain_time_s"], ".3f"),
                  r["torch_ops"], r["feasible"], r["digest"], fmt(r["load_1min"], ".1f")]
                 for r in report["plan_step"]])]) + "\n"
        report["load_after"] = list(os.getloadavg())
        report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
        print(md)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "bench_backup.md", md)
        write_result_json(out / "bench_backup.json", report)
        return report
    reference = load_reference()
    report: dict[str, Any] = {"args": vars(args), "commit": git_commit(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                              "rounds": args.rounds, "load": list(os.getloadavg()),
                              "torch": torch.__version__, "reference": reference is not None}
    report["rollout"] = bench_rollouts(args, reference)
    report["profile"] = bench_profile(args, reference)
    report["float64"] = bench_float64(args, reference)
    if args.plan:
        report["plan"] = bench_plan(args, reference)
        report["load_plan"] = list(os.getloadavg())
        report["plan_vs_n"], setups = bench_plan_vs_n(args)
        report["rollout_vs_b"] = bench_rollout_vs_b(args)
        report["plan_profile"] = bench_plan_profile(args, setups, report["plan_vs_n"])
        report["search_variants"] = bench_search_variants(args, setups)
    report["load_after"] = list(os.getloadavg())
    report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    md = report_md(report)
    print(md)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.plan:
        plot_plan_vs_n(report["plan_vs_n"], out / "plan_time_vs_n.png", args.plan_flown_min)
    atomic_write_text(out / "bench_backup.md", md)
    write_result_json(out / "bench_backup.json", report)
    return report


if __name__ == "__main__":
    main()
