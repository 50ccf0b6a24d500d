"""What the on-board MVP backup ("dnf-mvp", nftorch/physics/backup.py) costs inside the batched rollout.

    python experiments/bench_backup.py [--quick] [--plan] [--out DIR]

Every timing is a ratio measured in this one run: the variants are called in turn, round after
round, and each keeps its best round (the machine may be shared). Sections, printed as markdown
tables and written to ``DIR/bench_backup.md`` and ``DIR/bench_backup.json``:

* ``rollout``: time per substep of :func:`nftorch.rollout.rollout` (``B`` candidates of the MPC's
  goal parameterisation, float32 as the planner rolls out, no autograd) with the default law
  ``dnf-saturated``, with ``dnf-mvp`` and with the frozen dense implementation of ``dnf-mvp``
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
* ``plan`` (with ``--plan``): one MPC plan step (``MPCPlanner(model=ModelConfig(law=...)).plan``)
  on ``traffic-{plan_aircraft}-s5001``'s initial state with each law.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import explicit_options, fmt, markdown_table, parse_args  # noqa: E402
from nftorch import MPCPlanner, ModelConfig, resolve_scenario, simulate  # noqa: E402
from nftorch.goals import ParamGoals  # noqa: E402
from nftorch.io import atomic_write_text, write_result_json  # noqa: E402
from nftorch.physics.backup import MVPBackupLaw  # noqa: E402
from nftorch.physics.control import CONTROL_LAWS, SaturatedDipolarNFLaw  # noqa: E402
from nftorch.physics.mvp import mvp_components  # noqa: E402
from nftorch.rollout import rollout  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "test_mvp_backup.py"  # the dense implementation


@dataclass
class Args:
    """The MVP backup's cost in the batched rollout (docs/performance.md)."""

    quick: bool = False
    """tiny budget (smoke test): A = 20, 40, one round, profile at A = 40, 30 min at A = 20, plan at A = 20"""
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
    """also time one MPC plan step per law (slow: tens of seconds each)"""
    plan_aircraft: int = 60
    """A of the plan section"""
    seed: int = 0
    """seed of the candidates' goal parameters"""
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
            optimised.speed_range, optimised.speed_reach, optimised.cancel_ratio)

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
    return "\n".join(md) + "\n"


QUICK = dict(aircraft="20,40", rounds=1, segments=1, profile_aircraft=40, simulate_aircraft=20, simulate_min=30.0,
             plan_aircraft=20)  # the --quick budget


def main(argv=None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(Args, argv)
    if args.quick:  # the quick budget, for the options not given
        given = explicit_options(Args, argv)
        args = replace(args, **{k: v for k, v in QUICK.items() if k not in given})
    torch.set_num_threads(1)
    reference = load_reference()
    report: dict[str, Any] = {"args": vars(args), "rounds": args.rounds, "load": list(os.getloadavg()),
                              "torch": torch.__version__, "reference": reference is not None}
    report["rollout"] = bench_rollouts(args, reference)
    report["profile"] = bench_profile(args, reference)
    report["float64"] = bench_float64(args, reference)
    if args.plan:
        report["plan"] = bench_plan(args, reference)
    report["load_after"] = list(os.getloadavg())
    md = report_md(report)
    print(md)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "bench_backup.md", md)
    write_result_json(out / "bench_backup.json", report)
    return report


if __name__ == "__main__":
    main()
