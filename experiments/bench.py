"""The performance benchmark (see docs/performance.md).

    python experiments/bench.py [--quick] [--out DIR] [--threads N] [--compile]
    nftorch bench [--quick] ...          # the same, from a source checkout (runs this file)

A full run writes into ``experiments/results/bench`` (the committed results), a ``--quick`` one into
``runs/bench`` (gitignored), unless ``--out`` says otherwise.

The comparisons against the frozen pre-optimisation rollout and the NumPy loop use
``tests/reference.py``, loaded by path; without that file those rows and the ``reference``
section are skipped, with a note in the report.

Sections (``--only`` selects some), each printed as a markdown table and gathered in
``DIR/bench.json`` (and ``DIR/bench.md``):

* ``throughput``: aircraft-substeps per second of :func:`nftorch.rollout.rollout` for
  ``B`` in {1, 32, 300, 1024} candidates and ``A`` in {3, 6, 12, 24} aircraft (paper3, paper6,
  ring-12, ring-24 with MPC goals), forward alone (inference), forward with autograd and forward
  plus backward; the same for the frozen pre-optimisation rollout (``reference.rollout_v0``) at
  ``B = 300``. Plot ``performance_scaling.png`` (time per substep against B and A).
* ``refine``: what one refinement step costs on the planner's own rollout, per vehicle (the default
  ``ModelConfig()``, ``legacy``, ``paper``): forward without autograd, forward + backward of the
  softened detour cost by autograd and, where it covers the vehicle (the paper's only), by the
  hand-written backward (``physics/adjoint.py``), on traffic-20 and traffic-60 at B = 1 and 4 over
  the planner's horizon (180 substeps).
* ``reference``: the per-candidate NumPy loop (``reference.numpy_rollout``) against the batched
  rollout at ``B = 300``, ``A = 6``, 180 substeps: the loop is timed on a few candidates and
  extrapolated linearly to 300; the trajectories of those candidates are compared (float64).
* ``e2e``: closed-loop MPC runs (300 samples per step): wall time, real-time factor, plan time.
* ``memory``: peak resident memory (``VmHWM`` of a fresh subprocess per measurement: ``ru_maxrss``
  is inherited from the forking parent on Linux, so it would report the bench's own peak) of a
  ``B = 1024``, ``A = 24``, ``N = 6`` rollout (180 substeps), forward and with backward, with and
  without checkpointing, and of the cost evaluation before/after. The subprocess is spawned, so it
  imports this file as its main module: run the bench as a script (``python experiments/bench.py``
  or ``nftorch bench``), not as an imported module, or these rows report the import error.
* ``accuracy``: what float32 costs against float64 on the MPC's own candidate sets.
* ``compile`` (only with ``--compile``): ``rollout(..., compile=True)`` against eager.

Timings are wall-clock (``time.perf_counter``), best of a few repetitions (the machine may be
shared: the load average is recorded with the results); the throughput section calls its four
variants in turn, round after round, so that their ratios see the same load.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import default_out  # noqa: E402
from nftorch.io import atomic_write_text, write_result_json  # noqa: E402
from nftorch.tables import markdown_table  # noqa: E402

OUT = "experiments/results/bench"  # a full run's output directory (committed)
REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "reference.py"  # frozen implementations
SCENARIOS = {3: "paper3", 6: "paper6", 12: "ring-12", 24: "ring-24"}
SECTIONS = ("throughput", "refine", "reference", "e2e", "memory", "accuracy", "compile", "io")


# ------------------------------------------------------------------------------------ helpers
def machine_info() -> dict[str, Any]:
    """CPU model, cores, torch version and threads, load average."""
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_average": load,
    }


def timeit(fn: Callable[[], Any], reps: int = 3, budget_s: float = 2.0, warmup: bool = True) -> dict[str, float]:
    """Best and median wall time of ``fn`` over up to ``reps`` calls (fewer past ``budget_s``)."""
    if warmup:
        fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < reps and (not times or time.perf_counter() - start < budget_s):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return {"best_s": min(times), "median_s": statistics.median(times), "reps": len(times)}


def timeit_interleaved(fns: dict[str, Callable[[], Any]], rounds: int = 5, budget_s: float = 3.0) -> dict[str, float]:
    """Best wall time of each of ``fns``, called in turn for up to ``rounds`` rounds (at least 2; fewer
    past ``budget_s``): ratios between them then see the same machine load."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    start = time.perf_counter()
    n = 0
    while n < rounds and (n < 2 or time.perf_counter() - start < budget_s):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
        n += 1
    return {k: min(v) for k, v in times.items()}


def _problem(name: str, batch: int, n_segments: int, dtype=torch.float32, seed: int = 0):
    """The closed loop of scenario ``name``, ``batch`` copies of its start and random goal parameters."""
    from nftorch.scenario import resolve_scenario
    from nftorch.simulation import ModelConfig, build_closed_loop, initial_state

    sc = resolve_scenario(name)
    # the paper preset's loop: the one the hand-written backward covers and the committed figures used
    loop = build_closed_loop(sc, ModelConfig.paper(), dtype)
    x0 = initial_state(sc, dtype).expand(batch, -1, -1)
    z = torch.rand(batch, sc.n_aircraft, n_segments, 2, generator=torch.Generator().manual_seed(seed), dtype=dtype)
    return sc, loop, x0, z


def _loss(traj, loop) -> torch.Tensor:
    """A smooth scalar of a trajectory (final distance to destination, mean speed) for backward."""
    return (traj.states[:, :, -1, :2] - loop.destinations[:, :2]).square().sum() + traj.states[..., 3].mean()


def _rollout_fns(rollout_fn, loop, x0, z, n_segments: int, steps: int, **kw):
    """``(forward, forward with autograd, forward + backward)`` closures."""
    from nftorch.goals import GoalDomain, ParamGoals

    domain = GoalDomain()

    def fwd():
        with torch.inference_mode():
            return rollout_fn(loop, x0, ParamGoals(z, loop, domain), n_segments, steps, **kw)

    def fwd_grad():
        zz = z.clone().requires_grad_(True)
        return rollout_fn(loop, x0, ParamGoals(zz, loop, domain), n_segments, steps, **kw)

    def fwd_bwd():
        zz = z.clone().requires_grad_(True)
        traj = rollout_fn(loop, x0, ParamGoals(zz, loop, domain), n_segments, steps, **kw)
        _loss(traj, loop).backward()

    return fwd, fwd_grad, fwd_bwd


def md_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """Markdown table of ``rows`` with ``columns`` = (key, header, format): a column with a format is
    right-aligned and formats its numbers; None is ``-``."""
    def cell(v: Any, f: str) -> str:
        if v is None:
            return "-"
        return format(v, f) if f and isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)

    return markdown_table([h for _, h, _ in columns], [[cell(r.get(k), f) for k, _, f in columns] for r in rows],
                          align=["right" if f else "" for _, _, f in columns])


def _fmt_rate(v: float) -> str:
    return f"{v / 1e6:.2f}M" if v >= 1e6 else f"{v / 1e3:.1f}k"


# ------------------------------------------------------------------------------------ sections
def bench_throughput(quick: bool, reference=None) -> dict[str, Any]:
    """Aircraft-substeps per second over B x A, forward / forward+grad / forward+backward (and the
    frozen ``reference.rollout_v0`` at one B, when ``reference`` is given)."""
    from nftorch.rollout import rollout

    batches = (1, 32) if quick else (1, 32, 300, 1024)
    aircraft = (3, 6) if quick else (3, 6, 12, 24)
    n_segments, steps = (1, 10) if quick else (2, 30)
    k = n_segments * steps
    rows, before = [], []
    for a in aircraft:
        for b in batches:
            _, loop, x0, z = _problem(SCENARIOS[a], b, n_segments)
            fwd, fwd_grad, fwd_bwd = _rollout_fns(rollout, loop, x0, z, n_segments, steps)
            _, _, fwd_bwd_ag = _rollout_fns(rollout, loop, x0, z, n_segments, steps, backward="autograd")
            best = timeit_interleaved({"f": fwd, "g": fwd_grad, "b": fwd_bwd, "ba": fwd_bwd_ag},
                                      rounds=7, budget_s=1.5 if quick else 4.0)
            t_f, t_g, t_b, t_ba = best["f"], best["g"], best["b"], best["ba"]
            work = b * a * k
            rows.append({"scenario": SCENARIOS[a], "B": b, "A": a, "substeps": k,
                         "forward_s": t_f, "forward_grad_s": t_g, "forward_backward_s": t_b,
                         "forward_backward_autograd_s": t_ba,
                         "us_per_substep": t_f / k * 1e6,
                         "rate_forward": work / t_f, "rate_forward_backward": work / t_b,
                         "fb_over_forward": t_b / t_f, "fb_over_forward_grad": t_b / t_g,
                         "fb_autograd_over_forward": t_ba / t_f})
            if reference is not None and b == (32 if quick else 300):
                f0, g0, b0 = _rollout_fns(reference.rollout_v0, loop, x0, z, n_segments, steps)
                t_f0 = timeit(f0, reps=3, budget_s=1.0)["best_s"]
                t_b0 = timeit(b0, reps=2, budget_s=1.0)["best_s"]
                before.append({"scenario": SCENARIOS[a], "B": b, "A": a, "substeps": k,
                               "forward_before_s": t_f0, "forward_after_s": t_f, "speedup_forward": t_f0 / t_f,
                               "fb_before_s": t_b0, "fb_after_s": t_b, "speedup_fb": t_b0 / t_b})
    threads = []
    base = torch.get_num_threads()
    for a, b in (((3, 32), (6, 32)) if quick else ((6, 300), (24, 1024))):
        _, loop, x0, z = _problem(SCENARIOS[a], b, n_segments)
        fwd, _, _ = _rollout_fns(rollout, loop, x0, z, n_segments, steps)
        row = {"scenario": SCENARIOS[a], "B": b, "A": a, "substeps": k}
        for n in (1, 2):
            torch.set_num_threads(n)
            row[f"forward_{n}t_s"] = timeit(fwd, reps=3, budget_s=2.0)["best_s"]
        torch.set_num_threads(base)
        threads.append(row)
    return {"rows": rows, "before_after": before, "threads": threads, "substeps": k}


def bench_refine(quick: bool) -> dict[str, Any]:
    """Forward / forward + backward (autograd, hand-written where supported) of the softened cost on
    the planner's candidate rollout, per vehicle: what a refinement step pays (see the module docstring)."""
    from nftorch import MPCConfig, MPCPlanner, ModelConfig
    from nftorch.costs import soft_cost
    from nftorch.physics.adjoint import supported
    from nftorch.scenario import resolve_scenario

    vehicles = {"default": ModelConfig(), "legacy": ModelConfig.legacy(), "paper": ModelConfig.paper()}
    sizes = (4,) if quick else (20, 60)
    batches = (1, 4) if not quick else (2,)
    rows = []
    for n in sizes:
        sc = resolve_scenario(f"traffic-{n}-s5001")
        for name, model in vehicles.items():
            planner = MPCPlanner(MPCConfig(model=model, horizon=2 if quick else MPCConfig().horizon))
            ctx = planner.context(sc)
            why_not = supported(planner.closed_loop(sc, planner.dtype))
            for b in batches:
                z = torch.rand(b, n, planner.config.horizon, 2, generator=torch.Generator().manual_seed(0),
                               dtype=planner.dtype)

                def fwd():
                    with torch.no_grad():
                        planner._predictor.predict(ctx, z)

                def fwd_bwd():
                    zz = z.clone().requires_grad_(True)
                    traj = planner._predictor.predict(ctx, zz)
                    soft_cost(planner.config.cost, traj, ctx.costs).sum().backward()

                fns = {"f": fwd, "ba": fwd_bwd}
                best = timeit_interleaved(fns, rounds=3, budget_s=1.0 if quick else 6.0)
                rows.append({"scenario": sc.name, "vehicle": name, "B": b, "forward_s": best["f"],
                             "forward_backward_s": best["ba"], "fb_over_forward": best["ba"] / best["f"],
                             "backward": "autograd" if why_not else "hand-written",
                             "hand_written_covers": why_not is None, "why_not": why_not})
    return {"rows": rows}


def bench_reference(quick: bool, n_loop: int, reference) -> dict[str, Any]:
    """Batched rollout against the per-candidate NumPy loop, B = 300, A = 6, 180 substeps."""
    from nftorch.goals import GoalDomain, ParamGoals
    from nftorch.rollout import rollout

    numpy_rollout = reference.numpy_rollout

    batch, n_segments, steps = (8, 1, 30) if quick else (300, 6, 30)
    n_loop = min(n_loop, batch)
    domain = GoalDomain()
    out: dict[str, Any] = {"scenario": "paper6", "B": batch, "A": 6, "substeps": n_segments * steps,
                           "loop_candidates_timed": n_loop}
    for label, dtype in (("float32", torch.float32), ("float64", torch.float64)):
        _, loop, x0, z = _problem("paper6", batch, n_segments, dtype)

        def batched():
            with torch.inference_mode():
                return rollout(loop, x0, ParamGoals(z, loop, domain), n_segments, steps)

        out[f"batched_{label}_s"] = timeit(batched, reps=5, budget_s=2.0)["best_s"]
    _, loop, x0, z = _problem("paper6", batch, n_segments, torch.float64)
    idx = list(range(n_loop))
    t = time.perf_counter()
    ref = numpy_rollout(loop, x0, n_segments, steps, z=z, domain=domain, candidates=idx)
    t_loop = time.perf_counter() - t
    with torch.inference_mode():
        traj = rollout(loop, x0, ParamGoals(z, loop, domain), n_segments, steps)
    diff = float(np.abs(traj.states[idx].numpy() - ref.states).max())
    loop_total = t_loop / n_loop * batch
    out.update({
        "loop_timed_s": t_loop,
        "loop_extrapolated_s": loop_total,
        "ratio_float32": loop_total / out["batched_float32_s"],
        "ratio_float64": loop_total / out["batched_float64_s"],
        "max_state_difference": diff,
        "tolerance": 1e-8,
        "same_trajectory": diff < 1e-8 and bool(np.array_equal(traj.active[idx].numpy(), ref.active)),
    })
    return out


def bench_e2e(quick: bool) -> list[dict[str, Any]]:
    """Closed-loop MPC runs: wall time, real-time factor, plan time per step."""
    from nftorch.planner import MPCConfig, MPCPlanner
    from nftorch.scenario import resolve_scenario

    cases = [("paper3", "distance")] if quick else [
        ("paper3", "distance"), ("paper6", "straightness"), ("ring-12", "distance"), ("ring-24", "distance")]
    rows = []
    for name, cost in cases:
        cfg = (MPCConfig.paper(cost=cost, samples=30, max_minutes=9.0) if quick
               else MPCConfig.paper(cost=cost, samples=300))
        sc = resolve_scenario(name)
        t = time.perf_counter()
        res = MPCPlanner(cfg).run(sc, progress=False)
        wall = time.perf_counter() - t
        sim_min = res.trajectory.n_steps * res.trajectory.dt
        rows.append({"scenario": name, "cost": cost, "samples": cfg.search.samples, "wall_s": wall,
                     "simulated_min": sim_min, "real_time_factor": sim_min / (wall / 60.0),
                     "mpc_steps": res.mpc_steps, "plan_ms_per_step": res.plan_time_s / max(1, res.mpc_steps) * 1e3,
                     "all_arrived": res.metrics.all_arrived, "min_separation_nm": res.metrics.min_separation_nm})
    return rows


def bench_io(quick: bool) -> dict[str, Any]:
    """Writing ``trajectory.csv`` of a long run against flying that run (the unresolved baseline)."""
    import tempfile

    from nftorch.baseline import fly_straight
    from nftorch.io import write_trajectory_csv
    from nftorch.scenario import resolve_scenario

    sc = resolve_scenario("paper6")
    minutes = 30.0 if quick else 300.0
    fly = timeit(lambda: fly_straight(sc, max_minutes=minutes), reps=1 if quick else 3)
    traj = fly_straight(sc, max_minutes=minutes)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trajectory.csv"
        write = timeit(lambda: write_trajectory_csv(path, traj, sc.ids), reps=1 if quick else 3)
        rows = len(path.read_text().splitlines()) - 1
    return {"scenario": sc.name, "A": sc.n_aircraft, "substeps": traj.n_steps, "rows": rows,
            "fly_s": fly["best_s"], "csv_s": write["best_s"], "csv_over_fly": write["best_s"] / fly["best_s"]}


def _peak_rss_mb() -> float:
    """Peak resident memory of this process (VmHWM; ``ru_maxrss`` would include a forking parent's)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def memory_probe(mode: str, ck, batch: int, name: str, threads: int, backward: str = "auto",
                 reference_path: str | None = None) -> dict[str, Any]:
    """One memory measurement; meant for a fresh process (:func:`_memory_run`).

    mode: ``"forward"``, ``"cost"``, ``"cost_before"`` (the frozen v0 cost of the module at
    ``reference_path``) or ``"forward+backward"`` (with ``checkpoint=ck`` and ``backward``).
    """
    from nftorch.costs import CostContext, make_cost
    from nftorch.goals import GoalDomain, ParamGoals
    from nftorch.rollout import rollout

    torch.set_num_threads(threads)
    v0_cost = load_reference(reference_path).constraint_violation_v0 if mode == "cost_before" else None
    sc, loop, x0, z = _problem(name, batch, 6)
    ctx = CostContext(sc.destinations()[:, :2].float(), sc.radii().float(), sc.speed_limits_kt)
    base = _peak_rss_mb()
    t = time.perf_counter()
    if mode in ("forward", "cost", "cost_before"):
        with torch.inference_mode():
            traj = rollout(loop, x0, ParamGoals(z, loop, GoalDomain()), 6, 30)
            if mode == "cost":
                make_cost("distance")(traj, ctx)
            elif mode == "cost_before":
                v0_cost(traj, ctx)
    else:
        zz = z.requires_grad_(True)
        traj = rollout(loop, x0, ParamGoals(zz, loop, GoalDomain()), 6, 30, checkpoint=ck, backward=backward)
        _loss(traj, loop).backward()
    return {"peak_mb": _peak_rss_mb(), "baseline_mb": base, "seconds": time.perf_counter() - t}


def load_reference(path: str | None):
    """The reference module at ``path`` (a file outside the package, loaded by path)."""
    import importlib.util

    if path is None:
        raise ValueError("this measurement needs the reference module (tests/reference.py)")
    spec = importlib.util.spec_from_file_location("reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _memory_run(mode: str, ck, batch: int, name: str, threads: int, backward: str = "auto",
                reference_path: str | None = None) -> dict[str, Any]:
    """:func:`memory_probe` in a fresh (spawned) process, so that its peak is its own."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    try:
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
            return pool.submit(memory_probe, mode, ck, batch, name, threads, backward, reference_path).result()
    except Exception as exc:  # noqa: BLE001 - e.g. out of memory: report the row, keep the bench going
        return {"error": f"{type(exc).__name__}: {exc}"[:300]}


def bench_memory(quick: bool, threads: int, full: bool, reference_path: str | None = None) -> list[dict[str, Any]]:
    """Peak RSS per measurement, each in a fresh process (the frozen v0 cost only with ``reference_path``)."""
    batch, name = (64, "paper6") if quick else (1024, "ring-24")
    cases = [("forward", False, "auto"), ("cost", False, "auto"), ("forward+backward", False, "manual"),
             ("forward+backward", True, "manual"), ("forward+backward", True, "autograd")]
    if quick:
        cases = [("forward", False, "auto"), ("forward+backward", False, "manual"), ("forward+backward", True, "manual")]
    elif full:
        cases += ([("cost_before", False, "auto")] if reference_path else []) + [
            ("forward+backward", False, "autograd"), ("forward+backward", 30, "autograd")]
    rows = []
    for mode, ck, backward in cases:
        r = _memory_run(mode, ck, batch, name, threads, backward, reference_path)
        label = {"cost": "rollout + cost (after)", "cost_before": "rollout + cost (before: frozen v0 cost)",
                 "forward+backward": f"forward+backward ({backward})"}.get(mode, mode)
        ck_label = {True: "True (10 substeps)", False: "off", 30: "30 (per segment)"}.get(ck, str(ck))
        rows.append({"measurement": label, "checkpoint": ck_label if mode == "forward+backward" else "-",
                     "B": batch, "A": int(name.split("-")[-1]) if name.startswith("ring") else 6, "substeps": 180, **r})
    return rows


def bench_accuracy(quick: bool) -> dict[str, Any]:
    """float32 against float64 on the MPC's own candidate sets (same z, same state)."""
    from nftorch.planner import MPCConfig, MPCPlanner
    from nftorch.sampler import annealing_sampler
    from nftorch.scenario import resolve_scenario

    name, cost = "paper6", "straightness"
    samples = 30 if quick else 300
    sc = resolve_scenario(name)
    cfg64 = MPCConfig.paper(cost=cost, samples=samples, dtype="float64", max_minutes=9.0 if quick else 240.0)
    run = MPCPlanner(cfg64).run(sc, progress=False)
    p64, p32 = MPCPlanner(cfg64), MPCPlanner(replace_dtype(cfg64, "float32"))
    states, actives = run.step_states(), run.step_active()
    gen = torch.Generator().manual_seed(123)
    changed, pos_max, pos_p99, feas_diff = 0, [], [], 0
    n_steps = states.shape[0] if not quick else min(2, states.shape[0])
    for k in range(n_steps):
        z = torch.rand(samples, sc.n_aircraft, cfg64.horizon, 2, generator=gen, dtype=torch.float64)
        with torch.inference_mode():
            t64, e64 = p64.evaluate(sc, states[k], z, actives[k])
            t32, e32 = p32.evaluate(sc, states[k], z, actives[k])
        seed = 1000 + k
        zero = torch.zeros(samples, dtype=torch.float64)
        b64 = annealing_sampler(e64.value, zero, torch.Generator().manual_seed(seed)).best
        b32 = annealing_sampler(e32.value.double(), zero, torch.Generator().manual_seed(seed)).best
        if e64.feasible.sum() == 0:
            b64 = int(torch.argmin(e64.violation))
        if e32.feasible.sum() == 0:
            b32 = int(torch.argmin(e32.violation))
        changed += int(b64 != b32)
        feas_diff += int((e64.feasible != e32.feasible).sum())
        d = (t32.states[..., -1, :2].double() - t64.states[..., -1, :2]).norm(dim=-1) * sc.workspace_radius_nm
        pos_max.append(float(d.max()))
        pos_p99.append(float(torch.quantile(d.flatten(), 0.99)))
    return {"scenario": name, "cost": cost, "samples": samples, "mpc_steps": n_steps,
            "horizon_min": cfg64.horizon * cfg64.sampling_time_min,
            "decisions_changed": changed, "decision_change_fraction": changed / max(1, n_steps),
            "feasibility_flips_per_step": feas_diff / max(1, n_steps),
            "max_position_difference_nm": max(pos_max), "median_step_max_position_difference_nm": statistics.median(pos_max),
            "p99_position_difference_nm": max(pos_p99)}


def replace_dtype(cfg, dtype: str):
    from dataclasses import replace

    return replace(cfg, dtype=dtype)


def bench_compile(quick: bool) -> dict[str, Any]:
    """``rollout(..., compile=True)``: time of the first call (compilation) and steady state."""
    from nftorch.rollout import rollout

    batch = 32 if quick else 300
    _, loop, x0, z = _problem("paper6", batch, 6)
    eager, _, _ = _rollout_fns(rollout, loop, x0, z, 6, 30)
    compiled, _, _ = _rollout_fns(rollout, loop, x0, z, 6, 30, compile=True)
    t = time.perf_counter()
    try:
        ref, out = eager(), compiled()
    except Exception as exc:  # noqa: BLE001 - report, do not fail the bench
        return {"error": f"{type(exc).__name__}: {exc}"[:300]}
    first = time.perf_counter() - t
    return {"scenario": "paper6", "B": batch, "substeps": 180, "first_call_s": first,
            "eager_s": timeit(eager, reps=5, warmup=False)["best_s"],
            "compiled_s": timeit(compiled, reps=5, warmup=False)["best_s"],
            "max_state_difference": float((out.states - ref.states).abs().max())}


# ------------------------------------------------------------------------------------ report
def plot_scaling(rows: list[dict], path: Path) -> None:
    """Time per substep against B (per A) and against A (per B), log-log, with slope guides."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    a_values = sorted({r["A"] for r in rows})
    b_values = sorted({r["B"] for r in rows})
    for a in a_values:
        rs = sorted((r for r in rows if r["A"] == a), key=lambda r: r["B"])
        ax1.plot([r["B"] for r in rs], [r["forward_s"] / r["substeps"] * 1e3 for r in rs], "o-", label=f"A={a} fwd")
        ax1.plot([r["B"] for r in rs], [r["forward_backward_s"] / r["substeps"] * 1e3 for r in rs], "x--",
                 color=ax1.lines[-1].get_color(), alpha=0.6, label=f"A={a} fwd+bwd")
    if len(b_values) > 1:
        b0, b1 = b_values[0], b_values[-1]
        top = max(r["forward_backward_s"] / r["substeps"] * 1e3 for r in rows)
        ax1.plot([b0, b1], [top * b0 / b1, top], "k:", label="linear in B")
    ax1.set(xscale="log", yscale="log", xlabel="candidates B", ylabel="ms per substep", title="cost vs B")
    ax1.legend(fontsize=7, ncol=2)
    for b in b_values:
        rs = sorted((r for r in rows if r["B"] == b), key=lambda r: r["A"])
        ax2.plot([r["A"] for r in rs], [r["forward_s"] / r["substeps"] * 1e3 for r in rs], "o-", label=f"B={b} fwd")
    if len(a_values) > 1:
        a0, a1 = a_values[0], a_values[-1]
        top = max(r["forward_s"] / r["substeps"] * 1e3 for r in rows)
        ax2.plot([a0, a1], [top * (a0 / a1) ** 2, top], "k:", label="quadratic in A")
    ax2.set(xscale="log", yscale="log", xlabel="aircraft A", ylabel="ms per substep (forward)", title="cost vs A")
    ax2.set_xticks(a_values, [str(a) for a in a_values])
    ax2.minorticks_off()
    ax2.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render(report: dict[str, Any]) -> str:
    """The markdown report."""
    m = report["machine"]
    out = [f"# nftorch bench\n\n`{report['command']}`\n",
           f"Machine: {m['cpu']}, {m['cores']} cores; torch {m['torch']}, {m['threads']} intra-op thread(s); "
           f"Python {m['python']}; load average {m['load_average']} (start) -> {report.get('load_average_end')} (end)\n"]
    if report.get("note"):
        out.append(f"Note: {report['note']}.\n")
    if "refine" in report:
        out += ["## One refinement step on the planner's rollout (softened detour cost, float32, the planner's horizon)\n",
                md_table(report["refine"]["rows"], [("scenario", "scenario", ""), ("vehicle", "vehicle", ""),
                                                    ("B", "B", "d"), ("forward_s", "forward s", ".3f"),
                                                    ("forward_backward_s", "forward + backward s", ".3f"),
                                                    ("fb_over_forward", "ratio", ".2f"), ("backward", "backward", ""),
                                                    ("why_not", "hand-written backward does not cover", "")]), ""]
    if "throughput" in report:
        th = report["throughput"]
        rows = [dict(r, rf=_fmt_rate(r["rate_forward"]), rb=_fmt_rate(r["rate_forward_backward"])) for r in th["rows"]]
        out += [f"## Rollout throughput (aircraft-substeps / s, {th['substeps']} substeps, float32, MPC goals)\n",
                md_table(rows, [("scenario", "scenario", ""), ("B", "B", "d"), ("A", "A", "d"),
                                ("us_per_substep", "us/substep fwd", ".0f"), ("rf", "rate fwd", ""),
                                ("rb", "rate fwd+bwd", ""), ("fb_over_forward", "fwd+bwd / fwd", ".2f"),
                                ("fb_over_forward_grad", "fwd+bwd / fwd(grad)", ".2f"),
                                ("fb_autograd_over_forward", "autograd fwd+bwd / fwd", ".2f")]), ""]
        if th["before_after"]:
            out += ["### Before / after (frozen pre-optimisation rollout, same process)\n",
                    md_table(th["before_after"], [
                        ("scenario", "scenario", ""), ("B", "B", "d"), ("A", "A", "d"),
                        ("forward_before_s", "fwd before s", ".4f"), ("forward_after_s", "fwd after s", ".4f"),
                        ("speedup_forward", "speedup", ".2f"), ("fb_before_s", "fwd+bwd before s", ".4f"),
                        ("fb_after_s", "fwd+bwd after s", ".4f"), ("speedup_fb", "speedup", ".2f")]), ""]
        if th.get("threads"):
            out += ["### Intra-op threads (forward)\n",
                    md_table(th["threads"], [("scenario", "scenario", ""), ("B", "B", "d"), ("A", "A", "d"),
                                             ("forward_1t_s", "1 thread s", ".4f"), ("forward_2t_s", "2 threads s", ".4f")]), ""]
    if "reference" in report:
        r = report["reference"]
        out += [f"## Batched vs per-candidate NumPy loop ({r['scenario']}, B={r['B']}, A={r['A']}, {r['substeps']} substeps)\n",
                f"The loop was timed on {r['loop_candidates_timed']} candidate(s) ({r['loop_timed_s']:.2f} s) and "
                f"extrapolated linearly to B={r['B']}: {r['loop_extrapolated_s']:.1f} s.\n",
                md_table([r], [("batched_float32_s", "batched f32 s", ".4f"), ("batched_float64_s", "batched f64 s", ".4f"),
                               ("loop_extrapolated_s", "loop s (extrap.)", ".1f"), ("ratio_float32", "ratio f32", ".0f"),
                               ("ratio_float64", "ratio f64", ".0f"), ("max_state_difference", "max |state diff| (f64)", ".1e"),
                               ("same_trajectory", f"same (tol {r['tolerance']:g})", "")]), ""]
    if "e2e" in report:
        out += ["## End to end (MPCPlanner(MPCConfig(cost, samples)).run(scenario, progress=False))\n",
                md_table(report["e2e"], [("scenario", "scenario", ""), ("cost", "cost", ""), ("samples", "samples", "d"),
                                         ("wall_s", "wall s", ".2f"), ("simulated_min", "sim min", ".1f"),
                                         ("real_time_factor", "real-time factor", ".0f"), ("mpc_steps", "MPC steps", "d"),
                                         ("plan_ms_per_step", "plan ms/step", ".0f"), ("all_arrived", "all arrived", ""),
                                         ("min_separation_nm", "min sep nm", ".1f")]), ""]
    if "memory" in report:
        out += ["## Peak memory (peak RSS, VmHWM, of a fresh subprocess per row; baseline = after imports)\n",
                md_table(report["memory"], [("measurement", "measurement", ""), ("checkpoint", "checkpoint", ""),
                                            ("B", "B", "d"), ("A", "A", "d"), ("substeps", "substeps", "d"),
                                            ("peak_mb", "peak MB", ".0f"), ("baseline_mb", "baseline MB", ".0f"),
                                            ("seconds", "s", ".1f"), ("error", "error", "")]), ""]
    if "accuracy" in report:
        a = report["accuracy"]
        out += ["## float32 vs float64 (same state, same candidates, each MPC step of a float64 run)\n",
                md_table([a], [("scenario", "scenario", ""), ("samples", "samples", "d"), ("mpc_steps", "steps", "d"),
                               ("horizon_min", "horizon min", ".0f"), ("max_position_difference_nm", "max pos diff nm", ".2e"),
                               ("median_step_max_position_difference_nm", "median step-max nm", ".2e"),
                               ("p99_position_difference_nm", "p99 nm", ".2e"),
                               ("feasibility_flips_per_step", "feasibility flips/step", ".2f"),
                               ("decision_change_fraction", "decisions changed", ".2f")]), ""]
    if "io" in report:
        w = report["io"]
        out += [f"## trajectory.csv ({w['scenario']}, {w['A']} aircraft, {w['substeps']} substeps, {w['rows']} rows)\n",
                md_table([w], [("fly_s", "fly s", ".4f"), ("csv_s", "write csv s", ".4f"),
                               ("csv_over_fly", "csv / fly", ".2f")]), ""]
    if report.get("compile"):
        c = report["compile"]
        if "error" in c:
            out += [f"## torch.compile\n\nunavailable: {c['error']}\n"]
        else:
            out += ["## torch.compile (rollout(..., compile=True))\n",
                    md_table([c], [("B", "B", "d"), ("substeps", "substeps", "d"), ("first_call_s", "first call s", ".1f"),
                                   ("eager_s", "eager s", ".4f"), ("compiled_s", "compiled s", ".4f"),
                                   ("max_state_difference", "max |diff|", ".1e")]), ""]
    return "\n".join(out)


def options(argv: Sequence[str] | None = None, prog: str = "python experiments/bench.py") -> argparse.Namespace:
    """The benchmark's options from ``argv`` (default ``sys.argv[1:]``); ``prog`` names the command in its
    usage. ``out`` is resolved: the committed ``experiments/results/bench``, or under ``runs/`` for --quick."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke run of every section (seconds)")
    parser.add_argument("--out", default=None,
                        help=f"output directory (default {OUT}; with --quick: {default_out('bench', OUT, quick=True)})")
    parser.add_argument("--plot", default=None, help="scaling plot path (default OUT/performance_scaling.png)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default 1: see docs/performance.md; 0 keeps torch's default)")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, help="run these sections only")
    parser.add_argument("--compile", action="store_true", help="also measure rollout(..., compile=True)")
    parser.add_argument("--full-memory", action="store_true",
                        help="also measure the frozen v0 cost and backward without checkpointing (~4 GB)")
    parser.add_argument("--loop-candidates", type=int, default=3, help="candidates the NumPy loop is timed on")
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.threads < 0 or args.loop_candidates < 1:
        parser.error("--threads must be >= 0 and --loop-candidates >= 1")
    if args.out is None:
        args.out = default_out("bench", OUT, args.quick)
    return args


def main(argv: Sequence[str] | None = None, prog: str = "python experiments/bench.py") -> int:
    """Run the benchmark on ``argv`` (default ``sys.argv[1:]``); print the markdown report and write
    ``bench.json`` / ``bench.md``. ``prog``: the command's name in its usage and in the report."""
    args = options(argv, prog)
    if args.threads:
        torch.set_num_threads(args.threads)
    sections = set(args.only or [s for s in SECTIONS if s != "compile" or args.compile])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {
        "command": " ".join([prog, *(argv if argv is not None else sys.argv[1:])]),
        "machine": machine_info(), "quick": args.quick}
    reference_path = str(REFERENCE) if REFERENCE.is_file() else None
    reference = load_reference(reference_path) if reference_path else None
    if reference is None:
        report["note"] = (f"run without {REFERENCE} (not found): "
                          "no comparison against the frozen rollout or the NumPy loop")
        sections.discard("reference")
    started = time.perf_counter()
    steps = [("throughput", lambda: bench_throughput(args.quick, reference)),
             ("refine", lambda: bench_refine(args.quick)),
             ("reference", lambda: bench_reference(args.quick, args.loop_candidates, reference)),
             ("e2e", lambda: bench_e2e(args.quick)),
             ("memory", lambda: bench_memory(args.quick, torch.get_num_threads(), args.full_memory, reference_path)),
             ("accuracy", lambda: bench_accuracy(args.quick)),
             ("compile", lambda: bench_compile(args.quick)),
             ("io", lambda: bench_io(args.quick))]
    for name, fn in steps:
        if name in sections:
            t = time.perf_counter()
            print(f"[bench] {name} ...", file=sys.stderr, flush=True)
            report[name] = fn()
            print(f"[bench] {name}: {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
    report["total_s"] = time.perf_counter() - started
    try:
        report["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        report["load_average_end"] = None
    if "throughput" in report:
        plot = Path(args.plot) if args.plot else out / "performance_scaling.png"
        plot_scaling(report["throughput"]["rows"], plot)
        report["plot"] = str(plot)
    text = render(report)
    print(text)
    atomic_write_text(out / "bench.md", text + "\n")
    write_result_json(out / "bench.json", report)  # non-finite floats as null
    return 0


if __name__ == "__main__":
    # ``nftorch bench`` runs this file with runpy, passing its own name as PROG in the globals
    sys.exit(main(prog=globals().get("PROG", "python experiments/bench.py")))
