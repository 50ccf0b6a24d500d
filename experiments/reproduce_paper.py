"""Reproduce section V of Chaloulos et al. (AIAA GNC 2008): Figures 1-12 and their numbers.

    python experiments/reproduce_paper.py                      # paper budget, a few minutes on 2 cores
    python experiments/reproduce_paper.py --quick --out /tmp/x # tiny budget (smoke test)

Runs (tqdm bar over them):

    nf_paper3                      navigation functions only, paper3, 300 min   Fig. 3, 4
                                   (pure-NF preset ModelConfig.paper_nf: law dnf, K_u = 0.015,
                                   K_b = 1, product coupling; every MPC run uses ModelConfig.paper)
    mpc_paper3_feasibility         MPC, cost (12)                                Fig. 5, 6
    mpc_paper3_distance            MPC, cost (13)                                Fig. 7, 8
    mpc_paper3_straightness        MPC, cost (14), literal                       Fig. 9, 10
    nf_paper6                      navigation functions only, paper6             Fig. 11 (paper_nf)
    mpc_paper6_straightness        MPC, cost (14), paper6                        Fig. 12
    supp_nf_paper3_saturated       supplementary: NF with the MPC's on-board loop (ModelConfig.paper,
                                   the saturated law), to compare with Fig. 3-4

plus Fig. 1 (the field of one aircraft) and Fig. 2 (the paper3 configuration), and a sensitivity
study of the pure-NF runs under the pure-NF preset (AC1's initial heading turned by 1e-12 to 1e-3
degrees: the encounters are exactly symmetric, and a perturbation can decide which way the symmetry
breaks), and a seed study (``--seeds K``, default 10): every MPC run repeated with planner seeds
0..K-1 under the paper preset and under the default resolver, each claim counted over the seeds
with a verdict (reproduced / partly / not reproduced) and the numbers as median (range) beside the
paper's. Writes into
``--out``: ``figNN_*.png``, ``sep_<run>.png`` (separation against time), ``supp_*.png``,
``runs/<run>/`` (trajectory.csv + result.json of each run), ``results.json`` and ``table.md``
(this implementation's numbers beside the paper's, with a rule-based "differs from the paper?"
column), and prints the table. Everything but the timings is deterministic given ``--seed``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import explicit_options, fmt, markdown_table, parse_args, run_jobs  # noqa: E402

import nftorch  # noqa: E402
from nftorch import MPCConfig, MPCPlanner, ModelConfig, resolve_scenario, simulate  # noqa: E402
from nftorch import plots  # noqa: E402
from nftorch.io import atomic_write_text, savefig_atomic, write_result_json, write_run  # noqa: E402


@dataclass
class Args:
    """Reproduce the simulation results (section V, Fig. 1-12) of Chaloulos et al. 2008."""

    samples: int = 300
    """proposals per MPC step (the paper's maxsteps = 300)"""
    seed: int = 0
    """seed of every MPC planner (the run is deterministic given it, timings aside)"""
    out: str = "experiments/results/reproduction"
    """output directory (created if missing)"""
    quick: bool = False
    """tiny budget for the smoke test: samples 16, horizon 2, max_minutes 12, nf_minutes 30
    (options given explicitly on the command line win)"""
    dtype: str = "float32"
    """precision of the MPC candidate rollouts (float32 or float64; execution is always float64)"""
    max_minutes: float = 240.0
    """time cap of each MPC run (simulated minutes)"""
    horizon: int = 6
    """MPC horizon N in segments of T = 3 min (the paper's N = 6)"""
    nf_minutes: float = 300.0
    """simulated minutes of the pure navigation-function runs (the paper's Fig. 3-4 span 300 min)"""
    seeds: int = 10
    """seed study: every MPC run repeated with planner seeds 0..K-1 under the paper preset and under
    the default planner (with the run's cost), every claim counted over them; 0 skips it"""
    workers: int = 2
    """worker processes of the seed study (one torch thread each)"""


QUICK = {"samples": 16, "horizon": 2, "max_minutes": 12.0, "nf_minutes": 30.0, "seeds": 2}

PAPER_HW = "2008 dual-core Pentium 3.2 GHz"


# ------------------------------------------------------------------------------ run table
@dataclass(frozen=True)
class Claim:
    """One statement of the paper about a run, and the rule that checks it on our numbers.

    ``rule(row) -> True`` (holds here), ``False`` (differs) or ``None`` (not checkable here).
    """

    text: str
    rule: Callable[[dict], bool | None]


@dataclass(frozen=True)
class RunSpec:
    key: str
    scenario: str
    cost: str | None  # None: navigation functions only
    figures: tuple[tuple[str, str, str], ...]  # (kind, file name, title); kind trajectories|speeds
    paper: dict  # the paper's numbers as text: last_arrival, min_sep, speed, run_time; run_time_s
    claims: tuple[Claim, ...]
    model: str = "paper"  # on-board loop: "paper" (ModelConfig.paper) or "paper-nf" (ModelConfig.paper_nf)
    paper_figs: str = ""


def _in_envelope(r: dict) -> bool:
    return r["speed_violation_fraction"] == 0.0


def _conflict_free(r: dict) -> bool:
    return r["los_count"] == 0


def _last(r: dict) -> float | None:
    return r["last_arrival_min"]


def _arrival(r: dict, pred: Callable[[float], bool], if_not_arrived: bool, needs_min: float) -> bool | None:
    """``pred(last arrival)``; if not all aircraft arrived, ``if_not_arrived`` when the run lasted at
    least ``needs_min`` simulated minutes, else None (a short run cannot tell)."""
    if _last(r) is not None:
        return pred(_last(r))
    return if_not_arrived if r["simulated_min"] >= needs_min - 1e-9 else None


def _all_arrive(r: dict) -> bool | None:
    return _arrival(r, lambda t: True, False, 120.0)


def _ac2_last(r: dict) -> bool | None:
    arr = r["arrival_time_min"]
    if "AC2" not in arr:
        return None
    if any(v is None for v in arr.values()) and r["simulated_min"] < 60.0:
        return None
    return (arr["AC2"] is not None and arr["AC2"] > 50.0
            and all(v is not None and v <= 50.0 for k, v in arr.items() if k != "AC2"))


NF3_CLAIMS = (
    Claim("more than 300 min needed to arrive", lambda r: _arrival(r, lambda t: t > 300.0, True, 300.0)),
    Claim("speed constantly decreasing (never above the initial 454 kt)", lambda r: r["max_speed_kt"] <= 454.0 + 1e-6),
    Claim("speed decays towards zero (below 100 kt)", lambda r: r["min_speed_kt"] < 100.0),
    Claim("no conflicts (no loss of separation)", _conflict_free),
)

RUNS: tuple[RunSpec, ...] = (
    RunSpec(
        "nf_paper3", "paper3", None,
        (("trajectories", "fig03_paper3_nf_trajectories.png",
          "Fig. 3: paper3, navigation functions only - trajectories"),
         ("speeds", "fig04_paper3_nf_speeds.png", "Fig. 4: paper3, navigation functions only - speeds")),
        {"last_arrival": "> 300 min", "min_sep": "not given (no conflict)",
         "speed": "decays to 0 (below envelope)", "run_time": "n/a", "run_time_s": None},
        NF3_CLAIMS, model="paper-nf", paper_figs="3, 4"),
    RunSpec(
        "mpc_paper3_feasibility", "paper3", "feasibility",
        (("trajectories", "fig05_paper3_mpc_feasibility_trajectories.png",
          "Fig. 5: paper3, MPC + NF, cost (12) feasibility - trajectories"),
         ("speeds", "fig06_paper3_mpc_feasibility_speeds.png",
          "Fig. 6: paper3, MPC + NF, cost (12) feasibility - speeds")),
        {"last_arrival": "< 60 min", "min_sep": "> 40 nm", "speed": "inside 366-540 kt", "run_time": "~3 s",
         "run_time_s": 3.0},
        (Claim("all aircraft arrive in less than 60 min", lambda r: _arrival(r, lambda t: t < 60.0, False, 60.0)),
         Claim("aircraft always more than 40 nm apart", lambda r: r["min_separation_nm"] > 40.0),
         Claim("speed inside the envelope", _in_envelope)),
        paper_figs="5, 6"),
    RunSpec(
        "mpc_paper3_distance", "paper3", "distance",
        (("trajectories", "fig07_paper3_mpc_distance_trajectories.png",
          "Fig. 7: paper3, MPC + NF, cost (13) distance - trajectories"),
         ("speeds", "fig08_paper3_mpc_distance_speeds.png",
          "Fig. 8: paper3, MPC + NF, cost (13) distance - speeds")),
        {"last_arrival": "just over 50 min (AC2 last)", "min_sep": "~15 nm", "speed": "inside 366-540 kt",
         "run_time": "~5 min", "run_time_s": 300.0},
        (Claim("only aircraft 2 takes more than 50 min, the others arrive earlier", _ac2_last),
         Claim("last arrival just over 50 min (50-60 min)",
               lambda r: _arrival(r, lambda t: 50.0 < t <= 60.0, False, 60.0)),
         Claim("closest approach ~15 nm (10-20 nm)", lambda r: 10.0 <= r["min_separation_nm"] <= 20.0),
         Claim("speed inside the envelope", _in_envelope)),
        paper_figs="7, 8"),
    RunSpec(
        "mpc_paper3_straightness", "paper3", "straightness",
        (("trajectories", "fig09_paper3_mpc_straightness_trajectories.png",
          "Fig. 9: paper3, MPC + NF, cost (14) straightness - trajectories"),
         ("speeds", "fig10_paper3_mpc_straightness_speeds.png",
          "Fig. 10: paper3, MPC + NF, cost (14) straightness - speeds")),
        {"last_arrival": "not given", "min_sep": "not given (no conflict)", "speed": "inside 366-540 kt",
         "run_time": "~8 min", "run_time_s": 480.0},
        (Claim("all conflicts avoided", _conflict_free),
         Claim("speed inside the envelope", _in_envelope),
         Claim("all aircraft arrive", _all_arrive)),
        paper_figs="9, 10"),
    RunSpec(
        "nf_paper6", "paper6", None,
        (("trajectories", "fig11_paper6_nf.png", "Fig. 11: paper6, navigation functions only - trajectories"),
         ("speeds", "supp_paper6_nf_speeds.png",
          "paper6, navigation functions only - speeds (omitted in the paper)")),
        {"last_arrival": "all arrive (time not given)", "min_sep": "not given (no conflict)",
         "speed": "envelope violated", "run_time": "n/a", "run_time_s": None},
        (Claim("all conflicts resolved", _conflict_free),
         Claim("all aircraft arrive", _all_arrive),
         Claim("aircraft travel on a circle of radius ~190 nm (closest approach to the centre 160-220 nm)",
               lambda r: all(160.0 <= v <= 220.0 for v in r["min_centre_distance_nm"].values())),
         Claim("speed constraints violated", lambda r: r["speed_violation_fraction"] > 0.0)),
        model="paper-nf", paper_figs="11"),
    RunSpec(
        "mpc_paper6_straightness", "paper6", "straightness",
        (("trajectories", "fig12_paper6_mpc_straightness.png",
          "Fig. 12: paper6, MPC + NF, cost (14) straightness - trajectories"),
         ("speeds", "supp_paper6_mpc_straightness_speeds.png",
          "paper6, MPC + NF, cost (14) - speeds (omitted in the paper)")),
        {"last_arrival": "all arrive (time not given)", "min_sep": "not given (no conflict)",
         "speed": "inside 366-540 kt", "run_time": "~30 min", "run_time_s": 1800.0},
        (Claim("all conflicts avoided", _conflict_free),
         Claim("speed constraints handled (inside the envelope)", _in_envelope),
         Claim("all aircraft arrive", _all_arrive)),
        paper_figs="12"),
    RunSpec(
        "supp_nf_paper3_saturated", "paper3", None,
        (("trajectories", "supp_paper3_nf_saturated_trajectories.png",
          "Supplementary (cf. Fig. 3): paper3, NF only, the MPC's loop (saturated law) - trajectories"),
         ("speeds", "supp_paper3_nf_saturated_speeds.png",
          "Supplementary (cf. Fig. 4): paper3, NF only, the MPC's loop (saturated law) - speeds")),
        {"last_arrival": "> 300 min", "min_sep": "not given (no conflict)",
         "speed": "decays to 0 (below envelope)", "run_time": "n/a", "run_time_s": None},
        NF3_CLAIMS, paper_figs="supplementary, cf. 3, 4"),
)


# --------------------------------------------------------------------------------- figures
def plot_configuration(scenario, path: Path, title: str) -> Path:
    """Paper Fig. 2: workspace, starts, initial headings (arrows), destinations, direct routes."""
    fig = Figure(figsize=(7.5, 6.0), layout="constrained")
    ax = fig.subplots()
    R = scenario.workspace_radius_nm
    colors = plots._colors(scenario.n_aircraft)
    ax.add_patch(Circle((0, 0), R, fill=False, color="0.4", lw=1.0))
    arrow = 0.15 * R
    for i, ac in enumerate(scenario.aircraft):
        c = colors[i]
        ax.plot([ac.x_nm, ac.dest_x_nm], [ac.y_nm, ac.dest_y_nm], ":", color=c, lw=1.0, zorder=2)
        ax.plot(ac.x_nm, ac.y_nm, "o", color=c, ms=7, mec="k", mew=0.6, zorder=4)
        ax.plot(ac.dest_x_nm, ac.dest_y_nm, "x", color=c, ms=9, mew=2.0, zorder=4)
        h = math.radians(ac.heading_deg)
        ax.annotate("", xy=(ac.x_nm + arrow * math.cos(h), ac.y_nm + arrow * math.sin(h)),
                    xytext=(ac.x_nm, ac.y_nm), arrowprops=dict(arrowstyle="-|>", color=c, lw=2.0), zorder=5)
        # label outside the start, away from the centre
        r = math.hypot(ac.x_nm, ac.y_nm) or 1.0
        ax.annotate(f"{ac.id}\n{ac.speed_kt:g} kt", xy=(ac.x_nm, ac.y_nm),
                    xytext=(ac.x_nm + 0.1 * R * ac.x_nm / r, ac.y_nm + 0.1 * R * ac.y_nm / r),
                    ha="center", va="center", fontsize=8, color=c)
    ax.plot(0, 0, "+", color="k", ms=10, zorder=3)
    ax.set_xlim(-1.05 * R, 1.05 * R)
    ax.set_ylim(-1.05 * R, 1.05 * R)
    ax.set_aspect("equal")
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    ax.grid(True, lw=0.3, alpha=0.5)
    radii = sorted({ac.radius_nm for ac in scenario.aircraft})
    handles = [Line2D([], [], color=colors[i], lw=2.0, label=plots.literal(ac.id)) for i, ac in enumerate(scenario.aircraft)]
    handles += [Line2D([], [], ls="", marker="o", color="0.6", mec="k", label="start"),
                Line2D([], [], ls="", marker=r"$\rightarrow$", color="0.3", ms=12, label="initial heading"),
                Line2D([], [], ls="", marker="x", color="0.3", mew=2.0, label="destination"),
                Line2D([], [], ls=":", color="0.3", label="direct route"),
                Line2D([], [], color="0.4", lw=1.0, label=f"workspace (R = {R:g} nm)")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    lo, hi = scenario.speed_limits_kt
    ax.set_title(f"{title}\nprotected radius {', '.join(f'{r:g}' for r in radii)} nm, "
                 f"speed envelope {lo:g}-{hi:g} kt", fontsize=10)
    return savefig_atomic(fig, path)


# ------------------------------------------------------------------------------- running
def summarise(spec: RunSpec, scenario, result, traj, wall_s: float) -> dict:
    """Our numbers of one run (interface units), as stored in results.json and shown in table.md."""
    m = result.metrics
    arrivals = {k: (None if v is None else round(v, 4)) for k, v in m.arrival_time_min.items()}
    last = max(arrivals.values()) if all(v is not None for v in arrivals.values()) else None
    last_id = max(arrivals, key=lambda k: arrivals[k]) if last is not None else None
    data = plots.run_data(traj)
    centre = np.hypot(data.pos[..., 0], data.pos[..., 1])
    centre = np.where(data.flying, centre, np.inf).min(1)
    extra = [v for v in m.extra_path_fraction.values() if v is not None]
    is_mpc = spec.cost is not None
    return {
        "arrival_time_min": arrivals,
        "last_arrival_min": last,
        "last_arrival_id": last_id,
        "all_arrived": m.all_arrived,
        "min_separation_nm": m.min_separation_nm,
        "los_count": m.los_count,
        "min_speed_kt": m.min_speed_kt,
        "max_speed_kt": m.max_speed_kt,
        "speed_violation_fraction": m.speed_violation_fraction,
        "min_centre_distance_nm": {ac.id: float(centre[i]) for i, ac in enumerate(scenario.aircraft)},
        "mean_extra_path_fraction": float(np.mean(extra)) if extra else None,
        "simulated_min": float(data.times[-1]),
        "run_time_s": wall_s,
        "mpc_steps": result.mpc_steps if is_mpc else None,
        "fallback_steps": list(result.fallback_steps) if is_mpc else None,
        "complete": result.complete if is_mpc else True,
    }


#: RunSpec.model -> the on-board loop
MODELS = {"paper": ModelConfig.paper, "paper-nf": ModelConfig.paper_nf}


def run_model(spec: RunSpec, planner: str = "paper") -> ModelConfig:
    """The on-board loop of ``spec`` under ``planner`` (``"paper"``: the run's preset; ``"default"``)."""
    return MODELS[spec.model]() if planner == "paper" else ModelConfig()


def run_config(spec: RunSpec, args: Args, planner: str = "paper", seed: int | None = None) -> MPCConfig:
    """The MPC planner of ``spec`` (an MPC run) under ``planner``, with the run's cost and ``args``'s
    budget; ``seed`` defaults to ``args.seed``."""
    common = dict(cost=spec.cost, samples=args.samples, horizon=args.horizon,
                  seed=args.seed if seed is None else seed, dtype=args.dtype, max_minutes=args.max_minutes)
    if planner == "paper":
        return MPCConfig.paper(model=run_model(spec), **common)
    return MPCConfig().with_options(**common)


def run_one(spec: RunSpec, args: Args):
    """Run ``spec``: (scenario, result, applied goals (A, steps, 2) or None, config dict, wall time s)."""
    scenario = resolve_scenario(spec.scenario)
    model = run_model(spec)
    started = time.perf_counter()
    if spec.cost is None:
        result = simulate(scenario, minutes=args.nf_minutes, model=model)
        goals, config = None, {"model": model.to_dict(), "minutes": args.nf_minutes}
    else:
        cfg = run_config(spec, args)
        result = MPCPlanner(cfg).run(scenario, progress=False)
        goals, config = result.applied_goals_nm[..., :2], {"planner": cfg.to_dict()}
    wall = time.perf_counter() - started
    return scenario, result, goals, config, wall


def subtitle(spec: RunSpec, scenario, row: dict) -> str:
    """Two short title lines: the paper's numbers and ours."""
    p = spec.paper
    last = (f"{row['last_arrival_min']:.1f} min ({row['last_arrival_id']})" if row["last_arrival_min"] is not None
            else f"> {row['simulated_min']:.0f} min (not all arrived)")
    return (f"paper: last arrival {p['last_arrival']} | min sep {p['min_sep']} | speed {p['speed']}\n"
            f"here: last arrival {last} | min sep {row['min_separation_nm']:.1f} nm | speed "
            f"{row['min_speed_kt']:.0f}-{row['max_speed_kt']:.0f} kt, "
            f"{100 * row['speed_violation_fraction']:.1f}% outside envelope")


def check(spec: RunSpec, row: dict) -> tuple[list[dict], str, str, str]:
    """Claim verdicts, the "differs from the paper?" cell, a generated note and a timing note."""
    verdicts = [{"claim": c.text, "holds": c.rule(row)} for c in spec.claims]
    failed = [v["claim"] for v in verdicts if v["holds"] is False]
    differs = "no" if not failed else "yes: " + "; ".join(failed)
    notes = []
    if row["last_arrival_min"] is None:
        flying = [k for k, v in row["arrival_time_min"].items() if v is None]
        notes.append(f"{', '.join(flying)} not arrived after {row['simulated_min']:.0f} min")
    else:
        notes.append(f"last to arrive {row['last_arrival_id']} at {row['last_arrival_min']:.1f} min")
    if row["mean_extra_path_fraction"] is not None:
        notes.append(f"mean extra path {100 * row['mean_extra_path_fraction']:.1f}% over the direct route")
    if spec.scenario == "paper6" or "circle" in " ".join(c.text for c in spec.claims):
        cd = row["min_centre_distance_nm"].values()
        notes.append(f"closest approach to the centre {min(cd):.0f}-{max(cd):.0f} nm")
    if row["fallback_steps"]:
        notes.append(f"fallback (no feasible candidate) at MPC steps {row['fallback_steps']}")
    if not row["complete"]:
        notes.append("run interrupted")
    timing = []
    paper_s = spec.paper["run_time_s"]
    if paper_s:
        ratio = paper_s / row["run_time_s"] if row["run_time_s"] > 0 else math.inf
        timing.append(f"paper ~{paper_s:g} s = {ratio:.2g}x our run time (different hardware and code)")
    if row["simulated_min"] and row["run_time_s"] > 0:
        timing.append(f"{row['simulated_min'] / 60 / (row['run_time_s'] / 3600):.0f}x faster than real time")
    return verdicts, differs, "; ".join(notes), "; ".join(timing)


# ------------------------------------------------------------------------------ seed study
#: the planners of the seed study: the paper preset (``MPCConfig.paper`` with the run's on-board loop)
#: and the default resolver (``MPCConfig()`` and ``ModelConfig()``), each with the run's cost
STUDY_PLANNERS = ("paper", "default")


def study_run(key: str, planner: str, seed: int, args: Args) -> dict:
    """One run of the seed study: ``RUNS[key]`` under ``planner`` with planner seed ``seed`` (the pure-NF
    runs have no seed: they are flown once, under the run's preset or the default on-board loop)."""
    spec = next(s for s in RUNS if s.key == key)
    scenario = resolve_scenario(spec.scenario)
    started = time.perf_counter()
    if spec.cost is None:
        result = simulate(scenario, minutes=args.nf_minutes, model=run_model(spec, planner))
    else:
        result = MPCPlanner(run_config(spec, args, planner, seed)).run(scenario, progress=False)
    row = summarise(spec, scenario, result, result.trajectory, time.perf_counter() - started)
    return {"run": key, "planner": planner, "seed": seed if spec.cost is not None else None, "ours": row,
            "claims": [c.rule(row) for c in spec.claims]}


def seed_study(args: Args) -> list[dict]:
    """:func:`study_run` for every run, planner and seed ``0..args.seeds - 1`` (pure NF: once)."""
    jobs = [(spec.key, planner, seed, args) for spec in RUNS for planner in STUDY_PLANNERS
            for seed in (range(args.seeds) if spec.cost is not None else (0,))]
    return run_jobs(study_run, jobs, args.workers, "seed study", "run")


def _count(rows: list[dict], i: int) -> tuple[int, int, list]:
    """Claim ``i`` over ``rows``: (holds, checkable, seeds where it does not hold)."""
    vals = [(r["seed"], r["claims"][i]) for r in rows]
    held = sum(1 for _, v in vals if v is True)
    checkable = sum(1 for _, v in vals if v is not None)
    return held, checkable, [s for s, v in vals if v is False]


def _verdict(held: int, checkable: int) -> str:
    if checkable == 0:
        return "not checkable"
    return "reproduced" if held == checkable else ("partly" if held else "not reproduced")


def _median_range(values: list, spec: str = ".1f") -> str:
    known = [v for v in values if v is not None]
    if not known:
        return "-"
    return f"{np.median(known):{spec}} ({min(known):{spec}}-{max(known):{spec}})"


def study_tables(study: list[dict]) -> str:
    """The seed study as two markdown tables: every claim counted over the seeds for both planners with
    a verdict for the paper preset, and the runs' numbers as median (range) beside the paper's."""
    claims, numbers = [], []
    for spec in RUNS:
        by = {p: [r for r in study if r["run"] == spec.key and r["planner"] == p] for p in STUDY_PLANNERS}
        if not by["paper"]:
            continue
        for i, claim in enumerate(spec.claims):
            cells = []
            for p in STUDY_PLANNERS:
                held, checkable, failing = _count(by[p], i)
                cell = f"{held}/{checkable}" if checkable else "n/a"
                if failing and spec.cost is not None:
                    cell += " (not: seed" + ("s " if len(failing) > 1 else " ") + ", ".join(map(str, failing)) + ")"
                cells.append(cell)
            held, checkable, _ = _count(by["paper"], i)
            claims.append([spec.key, claim.text, *cells, _verdict(held, checkable)])
        for p in STUDY_PLANNERS:
            rows = [r["ours"] for r in by[p]]
            arrived = sum(1 for r in rows if r["last_arrival_min"] is not None)
            numbers.append([
                spec.key, p, str(len(rows)), f"{arrived}/{len(rows)}",
                _median_range([r["last_arrival_min"] for r in rows]), spec.paper["last_arrival"],
                _median_range([r["min_separation_nm"] for r in rows]), spec.paper["min_sep"],
                f"{100 * max(r['speed_violation_fraction'] for r in rows):.1f}%",
                _median_range([r["mean_extra_path_fraction"] and 100 * r["mean_extra_path_fraction"] for r in rows],
                              ".2f"),
                "-" if spec.cost is None else _median_range([len(r["fallback_steps"]) for r in rows], ".0f"),
            ])
    return "\n".join([
        markdown_table(("run", "paper claim", "paper preset (seeds holding)", "default (seeds holding)",
                        "verdict (paper preset)"), claims),
        "",
        markdown_table(("run", "planner", "runs", "all arrived", "last arrival, min: median (range)", "paper",
                        "min separation, nm: median (range)", "paper", "envelope violation (worst run)",
                        "mean extra path %: median (range)", "fallback steps: median (range)"), numbers),
    ])


# ----------------------------------------------------------------------------- sensitivity
#: perturbations (degrees) of AC1's initial heading for the pure-NF sensitivity runs
SENSITIVITY_EPS_DEG = (0.0, 1e-12, -1e-12, 1e-9, -1e-9, 1e-6, 1e-3)


def perturbed(scenario, eps_deg: float):
    """``scenario`` with the first aircraft's initial heading turned by ``eps_deg`` degrees."""
    if eps_deg == 0.0:
        return scenario
    acs = list(scenario.aircraft)
    acs[0] = dataclasses.replace(acs[0], heading_deg=acs[0].heading_deg + eps_deg)
    return dataclasses.replace(scenario, aircraft=tuple(acs))


def sensitivity(args: Args, out: Path, eps_list: tuple[float, ...] = SENSITIVITY_EPS_DEG) -> list[dict]:
    """Pure-NF paper3 and paper6 with round-off-sized perturbations of AC1's initial heading: the
    exactly symmetric encounters sit on a symmetric (unstable) solution, so which way the symmetry
    breaks is decided by rounding. One small-multiples figure per scenario."""
    rows = []
    for name in ("paper3", "paper6"):
        base = resolve_scenario(name)
        panels = []
        for eps in eps_list:
            sc = perturbed(base, eps)
            res = simulate(sc, minutes=args.nf_minutes, model=ModelConfig.paper_nf())
            spec = RunSpec(f"nf_{name}", name, None, (), {}, (), model="paper-nf")
            row = summarise(spec, sc, res, res.trajectory, 0.0)
            row.pop("run_time_s")
            rows.append({"scenario": name, "ac1_heading_perturbation_deg": eps, **row})
            last = fmt(row["last_arrival_min"], ".1f", f"> {row['simulated_min']:.0f}")
            label = "unperturbed" if eps == 0.0 else f"AC1 heading {eps:+.0e} deg"
            panels.append((f"{label}: last arrival {last} min", res.trajectory))
        plots.plot_comparison_trajectories(
            panels, base, out / f"supp_{name}_nf_sensitivity.png", ncols=min(4, len(panels)),
            title=f"{name}, navigation functions only: AC1's initial heading perturbed by tiny angles "
                  f"(cf. Fig. {'3' if name == 'paper3' else '11'})")
    return rows


def sensitivity_table(rows: list[dict]) -> str:
    body = []
    for r in rows:
        cd = r["min_centre_distance_nm"].values()
        eps = r["ac1_heading_perturbation_deg"]
        body.append([r["scenario"], "0 (unperturbed)" if eps == 0.0 else f"{eps:+.0e}",
                     ", ".join(f"{k} {fmt(v, '.1f', '-')}" for k, v in r["arrival_time_min"].items()),
                     f"{r['min_separation_nm']:.1f}", f"{r['min_speed_kt']:.0f}-{r['max_speed_kt']:.0f}",
                     f"{100 * r['speed_violation_fraction']:.1f}%", f"{min(cd):.0f}-{max(cd):.0f}",
                     "n/a" if r["mean_extra_path_fraction"] is None else f"{100 * r['mean_extra_path_fraction']:.0f}%"])
    return markdown_table(("scenario", "AC1 heading perturbation (deg)", "arrival per aircraft (min)",
                           "min separation (nm)", "speed range (kt)", "outside envelope",
                           "closest approach to the centre (nm)", "mean extra path"), body)


# --------------------------------------------------------------------------------- output
HEADERS = ("run", "paper fig.", "arrival per aircraft (min)", "last arrival (min)", "paper: last arrival",
           "min separation (nm)", "paper: min separation", "speed range (kt)", "outside envelope",
           "paper: speed", "run time (s)", "paper: run time", "MPC steps", "fallback steps",
           "differs from the paper?", "note")


def table_rows(records: list[dict]) -> list[list[str]]:
    rows = []
    for rec in records:
        o, p = rec["ours"], rec["paper"]
        arrivals = ", ".join(f"{k} {fmt(v, '.1f', '-')}" for k, v in o["arrival_time_min"].items())
        last = fmt(o["last_arrival_min"], ".1f") if o["last_arrival_min"] is not None else f"> {o['simulated_min']:.0f}"
        rows.append([
            rec["run"], rec["paper_figs"], arrivals, last, p["last_arrival"],
            f"{o['min_separation_nm']:.1f}" + (f" ({o['los_count']} LoS)" if o["los_count"] else ""),
            p["min_sep"], f"{o['min_speed_kt']:.0f}-{o['max_speed_kt']:.0f}",
            f"{100 * o['speed_violation_fraction']:.1f}%", p["speed"], f"{o['run_time_s']:.2f}", p["run_time"],
            "-" if o["mpc_steps"] is None else str(o["mpc_steps"]),
            "-" if o["fallback_steps"] is None else str(len(o["fallback_steps"])),
            rec["differs"], "; ".join(x for x in (rec["note"], rec["timing_note"]) if x),
        ])
    return rows


def reading(records: list[dict], args: Args, total_s: float, load: list[float], sens: list[dict]) -> str:
    """Facts only: which claims hold, which do not, with our numbers."""
    n_claims = sum(1 for r in records for v in r["claims"] if v["holds"] is not None)
    n_hold = sum(1 for r in records for v in r["claims"] if v["holds"] is True)
    lines = [f"Automatic summary (generated from results.json). {n_hold} of {n_claims} checked paper claims "
             f"hold for this implementation (seed {args.seed}, {args.samples} samples per MPC step, "
             f"horizon N = {args.horizon}, T = 3 min, candidate rollouts in {args.dtype})."]
    for r in records:
        o = r["ours"]
        failed = [v["claim"] for v in r["claims"] if v["holds"] is False]
        held = [v["claim"] for v in r["claims"] if v["holds"] is True]
        last = (f"last arrival {o['last_arrival_min']:.1f} min ({o['last_arrival_id']})" if o["last_arrival_min"]
                is not None else f"not all arrived within {o['simulated_min']:.0f} min")
        facts = (f"{last}, minimum separation {o['min_separation_nm']:.1f} nm, speeds "
                 f"{o['min_speed_kt']:.0f}-{o['max_speed_kt']:.0f} kt "
                 f"({100 * o['speed_violation_fraction']:.1f}% of samples outside the envelope), "
                 f"run time {o['run_time_s']:.2f} s")
        if o["mpc_steps"] is not None:
            facts += f", {o['mpc_steps']} MPC steps, {len(o['fallback_steps'])} fallback steps"
        figs = f"Fig. {r['paper_figs']}" if r["paper_figs"][:1].isdigit() else r["paper_figs"]
        lines.append(f"- `{r['run']}` ({figs}): {facts}. "
                     + (f"Holds: {'; '.join(held)}. " if held else "")
                     + (f"Differs: {'; '.join(failed)}." if failed else "No checked claim differs."))
    for name in sorted({r["scenario"] for r in sens}):
        rs = [r for r in sens if r["scenario"] == name]
        lasts = [r["last_arrival_min"] for r in rs]
        known = [v for v in lasts if v is not None]
        seps = [r["min_separation_nm"] for r in rs]
        distinct = len({tuple(r["arrival_time_min"].values()) for r in rs})
        eps = ", ".join(f"{r['ac1_heading_perturbation_deg']:+.0e}" for r in rs if r["ac1_heading_perturbation_deg"])
        lines.append(f"- Pure NF on {name}, unperturbed and with AC1's initial heading perturbed by {eps} deg: "
                     f"{distinct} distinct sets of arrival times over {len(rs)} runs; "
                     + (f"last arrival {min(known):.1f}-{max(known):.1f} min" if known else "no run with all arrived")
                     + (f" ({len(lasts) - len(known)} runs not all arrived)" if len(known) < len(lasts) else "")
                     + f", minimum separation {min(seps):.1f}-{max(seps):.1f} nm.")
    mpc = [r["ours"]["run_time_s"] for r in records if r["ours"]["mpc_steps"] is not None]
    if mpc:
        lines.append(f"- MPC run times here: {min(mpc):.1f}-{max(mpc):.1f} s; the paper reports ~3 s to ~30 min "
                     f"on a {PAPER_HW}. Whole script: {total_s:.0f} s; 1-minute load average {load[0]:.1f} at the "
                     f"start and {load[1]:.1f} at the end, on {os.cpu_count()} CPUs ({torch.get_num_threads()} "
                     f"torch threads).")
    return "\n".join(lines)


def write_table(out: Path, records: list[dict], args: Args, total_s: float, load: list[float],
                sens: list[dict], version: dict, study: list[dict] = ()) -> str:
    table = markdown_table(HEADERS, table_rows(records))
    claims = []
    for r in records:
        for v in r["claims"]:
            mark = {True: "holds", False: "**differs**", None: "not checkable"}[v["holds"]]
            claims.append([r["run"], v["claim"], mark])
    text = "\n".join([
        "# Reproduction of Chaloulos et al. 2008, section V",
        "",
        f"Generated by `experiments/reproduce_paper.py` (nftorch {nftorch.__version__} at commit "
        f"{(version['commit'] or 'unknown')[:10]}" + (" with uncommitted changes in nftorch/" if version["nftorch_dirty"] else "")
        + f", torch {torch.__version__}, {torch.get_num_threads()} threads). Settings: samples {args.samples}, seed {args.seed}, horizon "
        f"{args.horizon}, dtype {args.dtype}, MPC cap {args.max_minutes:g} min, NF runs {args.nf_minutes:g} min"
        + (", **quick mode**" if args.quick else "") + ".",
        "",
        "Times in simulated minutes from the start; separation is centre-to-centre distance between two "
        "flying aircraft (loss of separation below 5 nm); speed range and envelope fraction over the samples at "
        f"which an aircraft flies; run time is the wall time of the run here (paper: {PAPER_HW}). "
        "`supp_*` rows are supplementary runs not in the paper.",
        "",
        table,
        "",
        "## Paper claims checked",
        "",
        markdown_table(("run", "paper claim", "here"), claims),
        "",
        "## Over seeds: the paper preset and the default resolver",
        "",
        (f"Every MPC run repeated with planner seeds 0-{args.seeds - 1}, under the paper preset "
         "(`MPCConfig.paper`, the run's on-board loop) and under the default resolver (`MPCConfig()`, "
         "`ModelConfig()`), both with the run's cost; the pure-NF runs have no seed and are flown once, under "
         "the run's preset and under the default on-board loop. Verdict, for the paper preset: *reproduced* "
         "if the claim holds for every seed, *partly* for some, *not reproduced* for none."
         if study else "Skipped (`--seeds 0`)."),
        "",
        study_tables(list(study)) if study else "",
        "",
        "## Sensitivity of the pure navigation-function runs",
        "",
        "paper3 and paper6 are exactly symmetric; the pure-NF runs are repeated with AC1's initial heading "
        "turned by round-off-sized angles (figures `supp_paper3_nf_sensitivity.png`, "
        "`supp_paper6_nf_sensitivity.png`).",
        "",
        sensitivity_table(sens),
        "",
        "## Reading",
        "",
        reading(records, args, total_s, load, sens),
        "",
    ])
    atomic_write_text(out / "table.md", text)
    return table


def code_version() -> dict:
    """The git commit of the repository and whether ``nftorch/`` had uncommitted changes (provenance)."""
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "nftorch"], cwd=repo, capture_output=True,
                               text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "nftorch_dirty": None}
    return {"commit": commit, "nftorch_dirty": bool(dirty)}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(Args, argv)
    if args.quick:
        given = explicit_options(Args, argv)
        args = dataclasses.replace(args, **{k: v for k, v in QUICK.items() if k not in given})
    try:  # validate the planner options before any long computation
        MPCConfig.paper(samples=args.samples, horizon=args.horizon, seed=args.seed, dtype=args.dtype,
                        max_minutes=args.max_minutes)
        if not (math.isfinite(args.nf_minutes) and args.nf_minutes > 0):
            raise nftorch.ConfigError(f"nf_minutes must be a positive number, got {args.nf_minutes!r}")
        if args.seeds < 0 or args.workers < 1:
            raise nftorch.ConfigError(f"seeds must be >= 0 and workers >= 1, got {args.seeds} and {args.workers}")
    except nftorch.ConfigError as e:
        print(f"reproduce_paper.py: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    load_start = os.getloadavg()
    version = code_version()

    plots.plot_field(out / "fig01_field.png",
                     title="Fig. 1: dipolar navigation function of one aircraft, no obstacles\n"
                           "(goal at the origin, desired heading +90 deg; streamlines of -grad Phi)")
    plot_configuration(resolve_scenario("paper3"), out / "fig02_configuration.png",
                       "Fig. 2: configuration of the 3-aircraft encounter (paper3)")

    records = []
    bar = tqdm(RUNS, desc="reproduce", unit="run")
    for spec in bar:
        bar.set_postfix_str(spec.key)
        scenario, result, goals, config, wall = run_one(spec, args)
        traj = result.trajectory
        row = summarise(spec, scenario, result, traj, wall)
        sub = subtitle(spec, scenario, row)
        for kind, name, title in spec.figures:
            if kind == "trajectories":
                plots.plot_trajectories(traj, scenario, out / name, goals_nm=goals, title=f"{title}\n{sub}")
            else:
                plots.plot_speeds(traj, scenario, out / name, title=f"{title}\n{sub}")
        sep_title = spec.figures[0][2].replace("trajectories", "separation")
        if " - " not in sep_title:
            sep_title += " - separation"
        plots.plot_separation(traj, scenario, out / f"sep_{spec.key}.png", title=f"{sep_title}\n{sub}")
        write_run(out / "runs" / spec.key, result.to_dict(), traj, scenario, goals_nm=goals, plots=False)
        verdicts, differs, note, timing_note = check(spec, row)
        records.append({
            "run": spec.key, "paper_figs": spec.paper_figs, "scenario": spec.scenario,
            "mode": "navigation-function" if spec.cost is None else "mpc", "cost": spec.cost,
            "law": MODELS[spec.model]().law, "model": spec.model,
            "figures": [name for _, name, _ in spec.figures] + [f"sep_{spec.key}.png"],
            "config": config, "ours": row, "paper": spec.paper, "claims": verdicts, "differs": differs, "note": note,
            "timing_note": timing_note,
        })
        tqdm.write(f"{spec.key}: last arrival {fmt(row['last_arrival_min'], '.1f', 'none (not all arrived)')} min, min sep "
                   f"{row['min_separation_nm']:.1f} nm, speed {row['min_speed_kt']:.0f}-{row['max_speed_kt']:.0f} kt, "
                   f"{wall:.2f} s; differs: {differs}")
    sens = sensitivity(args, out, SENSITIVITY_EPS_DEG[::3] if args.quick else SENSITIVITY_EPS_DEG)
    study = seed_study(args) if args.seeds > 0 else []
    total = time.perf_counter() - started
    load = [load_start[0], os.getloadavg()[0]]

    write_result_json(out / "results.json", {
        "script": "experiments/reproduce_paper.py",
        "args": dataclasses.asdict(args),
        "code": version,
        "environment": {"nftorch": nftorch.__version__, "torch": torch.__version__, "python": platform.python_version(),
                        "threads": torch.get_num_threads(),
                        "cpus": os.cpu_count(), "load_average_1min_start_end": load},
        "timing_fields": ["runs[].ours.run_time_s", "runs[].timing_note", "total_time_s", "environment.load_average_1min_start_end"],
        "paper_hardware": PAPER_HW,
        "runs": records,
        "nf_sensitivity": sens,
        "seed_study": study,
        "total_time_s": total,
    })
    table = write_table(out, records, args, total, load, sens, version, study)
    print(table)
    print(f"\nwrote {out}/table.md, results.json and figures ({total:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
