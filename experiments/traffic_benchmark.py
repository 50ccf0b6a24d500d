"""The traffic benchmark (issues 13 and 33): seeded crossing traffic and rings, resolvers side by side.

    python experiments/traffic_benchmark.py                        # the default run (see docs: hours on 2 cores)
    python experiments/traffic_benchmark.py --quick --out /tmp/t   # tiny budget (smoke test)
    python experiments/traffic_benchmark.py --sizes 2,8 --seeds-per-size 5 --planners straight,nftorch
    python experiments/traffic_benchmark.py --family dense --out /tmp/d   # the density family alone
    python experiments/traffic_benchmark.py --family dense --quick --planners nftorch,mvp-openap --out /tmp/d
    python experiments/traffic_benchmark.py --family flows --planners straight,nftorch,mvp-openap \
        --out experiments/results/flows                              # the flows block alone (issue 36)
    python experiments/traffic_benchmark.py --family super --planners straight,nftorch,mvp,mvp-openap \
        --out experiments/results/super                              # BlueSky's super conflict (issue 37)

Four families, each with its own tables (``--family`` chooses which are flown: ``all``, the default,
``benchmark``, ``dense``, ``flows`` or ``super``; the report covers every encounter of the options that has
rows):

* **The benchmark** (issue 13): ``traffic-N-sSEED`` (:func:`nftorch.scenario.traffic_encounter`) for every
  ``N`` of ``--sizes`` and ``--seeds-per-size`` seeds from ``--first-seed`` on (seeds never used to tune the
  planner: tuning used seeds 1-8), plus ``ring-N`` for ``--rings``, plus the recorded snapshots of
  ``--recorded`` (issue 16: every whole hour of ``traffic``'s Swiss sample by default, imported once into
  ``OUT/recorded/`` and reused from there, so a report needs no extra) in two forms: one flight level at a
  time (``--recorded-levels``, encounters ``flL/NAME`` under ``OUT/recorded/flL/``: the traffic as it flew)
  and flattened (FL340-FL380 in one plane, the importer's default layer: a density stress test, since most
  of its planar conflicts were 1000 ft apart in the air; ``experiments/recorded_levels.py``). The first
  table (the benchmark) covers the synthetic encounters and the recorded traffic by level; the flattened
  snapshots get a table of their own.
* **The density family** (issue 33, "Flyable everywhere"): ``traffic-N-sSEED`` for every ``N`` of
  ``--dense-sizes`` (40-80) and ``--dense-seeds-per-size`` seeds from ``--dense-first-seed`` on, plus
  ``ring-N`` for ``--dense-rings`` (32, 40, 48; ring-32 is also a benchmark encounter, flown once). The
  seeds 7000-7009 are fresh: the benchmark uses 1000-1016, the campaign 0-1999, tuning 1-8 and
  5001-5002 (docs/history.md's N = 40-80 probes). Its table gives per N and resolver the encounters with
  a loss of separation, LoS pairs, closest approach (min / median), intrusion severity
  ``max((5 nm - closest) / 5 nm, 0)`` (mean / max), extra path (mean / p95), extra fuel, plan time per
  step (median), fallback steps and the flyability figures (largest acceleration, bank ratio, envelope
  excess), then issue 33's targets (no more encounters with a loss than the flyable MVP, ``mvp-openap``,
  on the same encounters at every N; none up to N = 60).

* **The flows block** (issue 36, "A sector in operation"; ``experiments/flows_block.py``): ``flow-D-sSEED``
  (:mod:`nftorch.flow`: a 100 nm sector held at ``D`` aircraft per 10,000 nm^2 for 3 hours after a 30-min
  warm-up) for every ``D`` of ``--flow-densities`` (5-30), ``--flow-seeds-per-density`` seeds from
  ``--flow-first-seed`` (100 on: fresh) and every fraction of ``--flow-non-cooperative`` (0 and 20 %). Its
  table gives per density the TU Delft metrics over the measurement window (conflicts and LoS per flight
  hour, IPR, intrusion severity, DEP against the ``straight`` rows of the same flows), extra path and fuel,
  plan time and the flyability figures, then issue 36's targets against ``mvp-openap``; ``flows.png`` plots
  each against D, ``flows_plan_time.png`` plan time per step against the aircraft in the air. The
  ``paper`` preset is not flown on flows.
* **BlueSky's super conflict** (issue 37; :mod:`nftorch.bsky.super`): ``super-N`` for every ``N`` of
  ``--super-sizes`` (8-32: N aircraft on a 30 nm ring flying at its centre at 510.7 kt, BlueSky's ``SYN
  SUPER N``), each flown by nftorch with ``--super-seeds`` planner seeds (``super-N`` is seed 0,
  ``super-N-pK`` seed K: the geometry has no seed of its own) and once by the deterministic resolvers
  (straight, MVP). BlueSky flies it at its own FL200. Its table is the density family's, per N.

Resolvers (``--planners``, the same for every family):

    straight     the unresolved baseline: every aircraft straight to its destination at its initial speed
    nftorch      ``MPCPlanner(MPCConfig(...))``: the default planner
    paper        ``MPCPlanner(MPCConfig.paper(...))``: the paper's settings (issue 12's preset)
    mvp          BlueSky's MVP with no performance model (``perf="ENVELOPE"``: speed clamped to the
                 scenario's envelope, BlueSky's generic 2 m/s^2 acceleration): not flyable
    mvp-openap   BlueSky's MVP with its OpenAP performance model (``perf="OPENAP"``, BlueSky's A321 at
                 FL330: thrust-limited acceleration, OpenAP's speed limits): the flyable MVP

The two MVP rows need ``pip install -e ".[bluesky]"`` and are skipped with a note otherwise. Every
table says which row is flyable (the ``vehicle`` column and a note); nftorch's rows carry the vehicle
limits of their configuration.

Per encounter and resolver (:class:`nftorch.metrics.EncounterSummary`): LoS pairs, closest approach,
arrivals, mean and max delay and extra path, envelope violations, largest turn rate and the bank it
needs, plan time per MPC step, wall time; from :class:`nftorch.metrics.Metrics` the flyability figures
(``max_accel_kt_s``, ``max_bank_ratio``: over ``tan 30 deg``, ``max_envelope_excess_kt``; measured on the
flown states, so on BlueSky's trajectories too, whose ``max_bank_deg`` reads 0 as they record no inputs);
with OpenAP installed (``pip install -e ".[openap]"``, else None), extra fuel
(:func:`nftorch.metrics.fuel_summary`: ``mean_extra_fuel_fraction``, ``total_extra_fuel_kg``), every
aircraft of every resolver taken as the BlueSky mapping's type and level (an A321 at FL330,
:class:`nftorch.bsky.mapping.BlueSkyMapping`), so that the rows compare. Rows are appended to
``results.jsonl`` as they finish, so an interrupted run resumes where it stopped (same command); rows
written before a field existed show a blank. At the end: ``table.md`` (per resolver and per size, the
density family per N), ``summary.json`` and figures (``extra_path_delay.png``: extra path and delay
against N; ``frontier.png``: closest approach against extra path; ``tracks_<planner>.png``: a typical
and the worst encounter per N; ``dense.png``: the density family's LoS encounters and extra path against
N). Tracks (1-min samples) are kept in ``tracks/`` for the figures (not committed).

The file is not called ``traffic.py``: Python puts a script's folder first on ``sys.path``, so that
name would shadow the ``traffic`` package for every script in ``experiments/`` (real_traffic.py).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import flows_block  # noqa: E402
from common import explicit_options, fmt, level_name, level_of, markdown_table, parse_args  # noqa: E402
from common import percent_cell as _percent  # noqa: E402

PLANNERS = ("straight", "nftorch", "paper", "mvp", "mvp-openap")
#: BlueSky's performance model of each MVP resolver (:func:`nftorch.bsky.runner.run_bluesky`'s ``perf``)
MVP_PERF = {"mvp": "ENVELOPE", "mvp-openap": "OPENAP"}
#: what the aircraft of a resolver can do, as the tables say; nftorch's rows carry their own (:func:`vehicle_of`)
VEHICLE = {
    "straight": "straight at the filed speed",
    "mvp": "not flyable: no performance model",
    "mvp-openap": "flyable: OpenAP A321",
}
#: what the MVP rows' performance models limit (the note under the tables)
MVP_LIMITS = {
    "mvp": "speed clamped to the scenario's envelope, BlueSky's generic 2 m/s^2 (3.9 kt/s) acceleration",
    "mvp-openap": "BlueSky's A321 at FL330: thrust-limited acceleration (at least 0.5 m/s^2), OpenAP's speed limits "
                  "as TAS within the envelope (Mach 0.79 = 459.5 kt on top)",
}
#: what ``--family`` may choose
FAMILIES = ("all", "benchmark", "dense", "flows", "super")
#: resolvers whose runs have no seed: they fly each super-N once (its planner-seed variants are nftorch's)
DETERMINISTIC = ("straight", "mvp", "mvp-openap")
#: the separation intrusion severity is measured against (nm): ``(5 nm - closest) / 5 nm``
SEPARATION_NM = 5.0
#: issue 33: no loss of separation at all in the density family up to this N
CLEAN_UP_TO_N = 60


@dataclass
class Args:
    """Seeded crossing traffic and rings flown by the unresolved baseline, nftorch (default and paper
    settings) and BlueSky MVP (without and with its OpenAP performance model)."""

    sizes: str = "2,3,4,6,8,10,12,16,20,25,30,40"
    """aircraft counts N of the traffic-N-sSEED encounters (comma-separated)"""
    seeds_per_size: int = 17
    """encounters per N"""
    first_seed: int = 1000
    """seed of the first encounter of every N (the planner was tuned on seeds 1-3)"""
    rings: str = "8,12,16,24,32"
    """ring-N encounters (comma-separated, empty for none)"""
    recorded: str = "switzerland"
    """recorded traffic whose snapshots join the family (issue 16's importer with its defaults: FL340-FL380,
    300 nm, destinations 30 min ahead, imminent pairs left out): a traffic sample name or a state-vector
    file; empty for none. Needs pip install -e ".[traffic]" the first time; the scenarios are written
    under OUT/recorded/ and reused from there"""
    recorded_at: str = "all"
    """snapshot times of --recorded (as import-adsb --at: all = every whole hour)"""
    recorded_levels: str = "340,350,360,370,380"
    """flight levels at which --recorded is also imported one level at a time (import-adsb --layer L L, the
    importer's +-200 ft), each level's snapshot an encounter flL/NAME (comma-separated, empty for none)"""
    dense_sizes: str = "40,50,60,70,80"
    """aircraft counts N of the density family's traffic-N-sSEED encounters (issue 33; comma-separated, empty
    for none)"""
    dense_seeds_per_size: int = 10
    """density-family encounters per N"""
    dense_first_seed: int = 7000
    """seed of the first density-family encounter of every N (fresh: no run before used 7000-7009)"""
    dense_rings: str = "32,40,48"
    """ring-N encounters of the density family (comma-separated, empty for none)"""
    flow_densities: str = "5,10,15,20,30"
    """densities D (aircraft per 10,000 nm^2) of the flows block's flow-D-sSEED (issue 36; comma-separated,
    empty for none)"""
    flow_seeds_per_density: int = 5
    """flows per density"""
    flow_first_seed: int = 100
    """seed of the first flow of every density (fresh: no flow seed was tuned on; flow-5-s1 was flown while
    the flow planner was built)"""
    flow_non_cooperative: str = "0,0.2"
    """fractions of non-cooperative aircraft, each a set of the same flows (flow-D-sSEED-ncP; comma-separated)"""
    super_sizes: str = "8,12,16,24,32"
    """aircraft counts N of BlueSky's super conflict super-N (issue 37; comma-separated, empty for none)"""
    super_seeds: int = 2
    """planner seeds of nftorch (and paper) per super-N (super-N is seed 0, super-N-pK seed K); straight and
    MVP are deterministic and fly each super-N once"""
    family: str = "all"
    """which encounters to fly: all, benchmark (sizes, rings, recorded), dense (the density family), flows
    (the flows block) or super (BlueSky's super conflict); the report covers every encounter of the options
    that has rows"""
    planners: str = "straight,nftorch,paper,mvp,mvp-openap"
    """resolvers to run: straight, nftorch, paper, mvp (BlueSky MVP, no performance model), mvp-openap
    (BlueSky MVP with OpenAP: the flyable one)"""
    samples: int = 0
    """proposals per MPC step (nftorch and paper; 0: each planner's own, the default's 60 and the paper's 300)"""
    search_rounds: int = 0
    """nftorch's search rounds per MPC step (0: the default's 2; fewer: larger rollouts, a shallower search)"""
    max_minutes: float = 240.0
    """closed-loop time cap"""
    workers: int = 2
    """worker processes (one torch thread each)"""
    out: str = "experiments/results/traffic"
    """output directory"""
    quick: bool = False
    """tiny budget for the smoke test: N = 2, 3 (with --family dense: N = 40), one seed, no rings or recorded
    traffic, 16 samples, a 90-min cap (dense: 30), no MVP; an option given explicitly keeps its value"""
    report_only: bool = False
    """write the table and figures from the rows in results.jsonl without running anything"""


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def encounter_names(args: Args) -> list[str]:
    """The benchmark's synthetic encounters: traffic-N of --sizes, ring-N of --rings."""
    names = [f"traffic-{n}-s{args.first_seed + k}" for n in _ints(args.sizes) for k in range(args.seeds_per_size)]
    return names + [f"ring-{n}" for n in _ints(args.rings)]


def dense_names(args: Args) -> list[str]:
    """The density family's encounters: traffic-N of --dense-sizes, ring-N of --dense-rings."""
    names = [f"traffic-{n}-s{args.dense_first_seed + k}" for n in _ints(args.dense_sizes)
             for k in range(args.dense_seeds_per_size)]
    return names + [f"ring-{n}" for n in _ints(args.dense_rings)]


def flow_names_of(args: Args) -> list[str]:
    """The flows block's flows: flow-D-sSEED[-ncP] of --flow-densities, --flow-seeds-per-density and
    --flow-non-cooperative."""
    return flows_block.flow_names([float(v) for v in args.flow_densities.split(",") if v.strip()],
                                  args.flow_seeds_per_density, args.flow_first_seed,
                                  [float(v) for v in args.flow_non_cooperative.split(",") if v.strip()])


def super_names(args: Args) -> list[str]:
    """BlueSky's super conflict: super-N of --super-sizes, with its planner-seed variants super-N-pK."""
    return [f"super-{n}" + (f"-p{k}" if k else "") for n in _ints(args.super_sizes)
            for k in range(max(1, args.super_seeds))]


def is_seed_variant(name: str) -> bool:
    """A super-N-pK: the same encounter as super-N, for another planner seed."""
    return name.startswith("super-") and "-p" in name


def planner_seed(name: str) -> int:
    """The planner seed of encounter ``name``: a traffic-N-sSEED's or random-N-sSEED's seed, a super-N-pK's
    K, else 0."""
    if name.startswith(("traffic-", "random-")):
        return int(name.rsplit("-s", 1)[1])
    return int(name.rsplit("-p", 1)[1]) if is_seed_variant(name) else 0


#: the kinds of encounter a density-style table groups by N (:func:`dense_group`)
GROUP_KINDS = ("traffic", "ring", "super")


def dense_group(name: str) -> tuple[int, int]:
    """``(kind, N)`` of a density-family or super-conflict encounter, its group in the table: the index of
    traffic-N, ring-N or super-N in :data:`GROUP_KINDS`."""
    kind, n = name.split("-")[:2]
    return GROUP_KINDS.index(kind), int(n)


def group_label(group: tuple[int, int]) -> str:
    return f"{GROUP_KINDS[group[0]]}-{group[1]}"


def recorded_dir(out: str | Path) -> Path:
    return Path(out) / "recorded"


def scenario_source(name: str, out: str | Path) -> str:
    """What :func:`nftorch.resolve_scenario` reads for encounter ``name``: a recorded snapshot's file
    under ``OUT/recorded/``, else the built-in name (a super-N-pK's is super-N)."""
    if is_seed_variant(name):
        return name.rsplit("-p", 1)[0]
    path = recorded_dir(out) / f"{name}.json"
    return str(path) if path.exists() else name


def is_recorded(name: str) -> bool:
    return not name.startswith(("traffic-", "ring-", "random-", "super-"))


def is_flattened(name: str) -> bool:
    """A recorded snapshot with its whole layer (FL340-FL380 by default) in one plane."""
    return is_recorded(name) and level_of(name) is None


def _levels(args: Args) -> list[int]:
    return [int(v) for v in args.recorded_levels.split(",") if v.strip()]


def _manifest_names(folder: Path, key: dict) -> list[str] | None:
    """The snapshot names of ``folder/manifest.json`` if it was imported for ``key``, else None."""
    manifest = folder / "manifest.json"
    if manifest.exists():
        saved = json.loads(manifest.read_text())
        if {k: saved.get(k) for k in key} == key:
            return list(saved["names"])
    return None


def _import(args: Args, folder: Path, key: dict, layer: tuple[int, int] | None) -> list[str]:
    """Import ``--recorded`` at ``--recorded-at`` into ``folder`` (the importer's default layer, or ``layer``)
    and write its manifest: the names and the importer's warnings."""
    import warnings

    from nftorch.adsb import import_adsb
    from nftorch.adsb.snapshot import ADSBWarning, NoAircraftError
    from nftorch.io import atomic_write_text

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ADSBWarning)
        try:
            snaps = import_adsb(args.recorded, args.recorded_at, folder, write_recorded=False,  # not replayed here
                                **({} if layer is None else {"layer": layer}))
        except NoAircraftError as e:
            if layer is None:
                raise
            print(f"traffic: {e}")  # a level nobody flew at any of the times: an empty manifest, nothing to fly
            snaps = []
    left_out = [w for w in caught if issubclass(w.category, ADSBWarning)]
    names = [s.scenario.name for s in snaps]
    folder.mkdir(parents=True, exist_ok=True)  # a level with no aircraft at any time writes no scenario
    atomic_write_text(folder / "manifest.json", json.dumps(
        {**key, "names": names, "warnings": [" ".join(str(w.message).split()) for w in left_out]}, indent=1) + "\n")
    print(f"traffic: {len(names)} recorded snapshots of {args.recorded} in {folder} "
          f"({sum(s.scenario.n_aircraft for s in snaps)} aircraft; {len(left_out)} importer warnings in the manifest)")
    return names


def recorded_names(args: Args, out: Path, may_import: bool = True) -> list[str]:
    """The recorded snapshots of ``--recorded`` at ``--recorded-at``, flattened (``OUT/recorded/``) and at
    every level of ``--recorded-levels`` (``OUT/recorded/flL/``, named ``flL/NAME``): imported the first
    time (needs the ``traffic`` extra) unless not ``may_import``, reused from the manifests afterwards.
    Snapshots not imported yet are named in a notice only when the run's ``--family`` flies them."""
    if not args.recorded:
        return []
    key = {"source": args.recorded, "at": args.recorded_at}
    forms = [(recorded_dir(out), key, None, "")]
    forms += [(recorded_dir(out) / f"fl{level}", {**key, "layer": [level, level]}, (level, level),
               level_name(level, "")) for level in _levels(args)]
    names: list[str] = []
    for folder, wanted, layer, prefix in forms:
        found = _manifest_names(folder, wanted)
        if found is None:
            what = f"{args.recorded} at {args.recorded_at}" + ("" if layer is None else f", FL{layer[0]}")
            if not may_import:
                if args.family in ("all", "benchmark"):
                    print(f"traffic: no recorded snapshots of {what} in {folder}; the report covers the others "
                          f"(a run of the benchmark without --report-only imports them)")
                continue
            from nftorch.adsb import _deps

            missing = [m for m in ("pandas", "pyproj") if not _deps.has(m)]
            if missing:
                print(f"traffic: recorded snapshots of {what} skipped (missing {', '.join(missing)}); install "
                      f'them with pip install -e ".[traffic]"')
                continue
            found = _import(args, folder, wanted, layer)
        names += [prefix + name for name in found]
    return names


def planner_config(planner: str, args: Args, seed: int):
    from nftorch import MPCConfig

    if planner == "nftorch":
        budget = {k: v for k, v in (("samples", args.samples), ("search_rounds", args.search_rounds)) if v}
        return MPCConfig().with_options(max_minutes=args.max_minutes, seed=seed, **budget)
    if planner == "paper":
        budget = {"samples": args.samples} if args.samples else {}
        return MPCConfig.paper(max_minutes=args.max_minutes, seed=seed, **budget)
    raise ValueError(planner)


def budget_what(args: Args) -> str:
    """The search budget of a run, as the report's command line names it."""
    nf, pp = planner_config("nftorch", args, 0).search, planner_config("paper", args, 0).search
    return f"nftorch {nf.samples} samples in {nf.rounds} rounds, paper preset {pp.samples} in {pp.rounds}"


def _mvp_runner():
    """BlueSky's runner, or None with the reason."""
    try:
        from nftorch import bluesky as nbs
    except ImportError:
        try:
            from nftorch.bsky import runner as nbs  # the split package
        except ImportError as exc:
            return None, str(exc)
    ok, why = nbs.bluesky_available(None)
    return (nbs, "") if ok else (None, why)


def vehicle_of(model) -> str:
    """The vehicle limits of an nftorch :class:`~nftorch.simulation.ModelConfig`, as a table cell."""
    accel = "no acceleration limit" if model.accel_limit_kt_s is None else f"{model.accel_limit_kt_s:g} kt/s"
    bank = "no bank limit" if model.bank_limit_deg is None else f"{model.bank_limit_deg:g} deg bank"
    held = ", filed speed held" if model.filed_speed else ""
    return f"nftorch: envelope {model.speed_envelope.value}, {accel}, {bank}{held}"


def fuel_fields(traj, scenario) -> dict:
    """A row's fuel (:func:`nftorch.metrics.fuel_summary`), every aircraft taken as the BlueSky mapping's
    type at its flight level (an A321 at FL330, :class:`~nftorch.bsky.mapping.BlueSkyMapping`), whoever
    flew it, so that the rows compare; None without OpenAP."""
    import importlib.util

    unmeasured = {"mean_extra_fuel_fraction": None, "total_extra_fuel_kg": None}
    if importlib.util.find_spec("openap") is None:
        return unmeasured
    from nftorch.bsky.mapping import BlueSkyMapping
    from nftorch.errors import ConfigError
    from nftorch.metrics import fuel_summary

    mapping = BlueSkyMapping()
    typed = replace(scenario, aircraft=tuple(replace(a, type=mapping.actype) for a in scenario.aircraft))
    try:
        fuel = fuel_summary(traj, typed, altitude_ft=mapping.altitude_ft)
    except ConfigError as e:  # OpenAP present but unusable: the row without fuel, not a lost run
        return {**unmeasured, "fuel_error": str(e)}
    return {"mean_extra_fuel_fraction": fuel.mean_extra_fuel_fraction,
            "max_extra_fuel_fraction": fuel.max_extra_fuel_fraction,
            "total_extra_fuel_kg": fuel.total_extra_fuel_kg,
            "fuel_type": mapping.actype, "fuel_altitude_ft": mapping.altitude_ft}


def run_one(name: str, planner: str, args: Args, tracks_dir: str) -> dict:
    """Fly encounter ``name`` with ``planner``; the row of ``results.jsonl`` (tracks saved beside)."""
    import torch

    torch.set_num_threads(1)
    from nftorch import MPCPlanner, resolve_scenario
    from nftorch.baseline import fly_straight
    from nftorch.metrics import encounter_summary, scenario_metrics

    scenario = resolve_scenario(scenario_source(name, args.out))
    seed = planner_seed(name)
    started = time.perf_counter()
    extra: dict = {"vehicle": VEHICLE.get(planner)}
    delta = 2.0
    flow = flows_block.is_flow(name)
    minutes = flows_block.run_minutes(scenario, args.max_minutes) if flow else args.max_minutes
    result = None
    if planner == "straight":
        traj = fly_straight(scenario, max_minutes=minutes)
    elif planner in ("nftorch", "paper"):
        config = planner_config(planner, replace(args, max_minutes=minutes), seed)
        delta = config.model.arrival_radius_nm
        result = MPCPlanner(config).run(scenario)
        traj = result.trajectory
        extra = {"vehicle": vehicle_of(config.model), "mpc_steps": result.mpc_steps,
                 "fallback_steps": len(result.fallback_steps),
                 "unheld_steps": sum(not info.speed_hold for info in result.plan_infos),
                 "plan_time_per_step_s": result.plan_time_s / max(1, result.mpc_steps)}
    elif planner in MVP_PERF:
        nbs, why = _mvp_runner()
        if nbs is None:
            return {"encounter": name, "planner": planner, "skipped": why}
        # a flow is logged at nftorch's 0.1 min sample, the detection interval of every flows row (an encounter
        # at every 0.5 s simulator step, as before)
        log = {"log_every_s": 60.0 * flows_block.DETECTION_INTERVAL_MIN, "timeout_s": 6 * 3600.0} if flow else {}
        if name.startswith("super-"):  # BlueSky's own SYN SUPER level
            from nftorch.bsky.mapping import BlueSkyMapping
            from nftorch.bsky.super import SUPER_ALTITUDE_FT

            log["mapping"] = BlueSkyMapping(flight_level=round(SUPER_ALTITUDE_FT / 100))
        run = nbs.run_bluesky(scenario, "MVP", max_minutes=minutes, perf=MVP_PERF[planner], **log)
        traj = run.trajectory
        extra["perf_model"] = run.report.get("perf_model")
    else:
        raise ValueError(f"unknown planner {planner!r}; known: {', '.join(PLANNERS)}")
    metrics = scenario_metrics(traj, scenario)
    summary = encounter_summary(traj, metrics, tuple(a.speed_kt for a in scenario.aircraft), delta)
    # the flyability figures of the audit, from the flown states (BlueSky's trajectories record no inputs)
    extra.update(max_accel_kt_s=metrics.max_accel_kt_s, max_bank_ratio=metrics.max_bank_ratio,
                 max_envelope_excess_kt=metrics.max_envelope_excess_kt, **fuel_fields(traj, scenario))
    if flow:  # the sector metrics over the measurement window, and plan time against the aircraft in the air
        extra.update(flows_block.flow_fields(traj, scenario, result))
    every = max(1, round(1.0 / traj.dt))
    pos = traj.positions_nm[0, :, ::every].double().numpy().astype(np.float32)
    act = traj.active[0, :, ::every].numpy()
    path = Path(tracks_dir) / planner / f"{name}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, positions_nm=pos, active=act, mean_extra_path=summary.mean_extra_path)
    return {"encounter": name, "planner": planner, **summary.to_dict(), **extra,
            "wall_time_s": time.perf_counter() - started}


def load_rows(path: Path) -> list[dict]:
    """Rows of ``results.jsonl``; a trailing partial line (an interrupted write) is dropped."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


def append_row(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


#: the issue's bound on an aircraft's arrival time, in direct times
TIME_RATIO_LIMIT = 1.3


def backfill_time_ratio(row: dict, tracks_dir: Path, arrival_radius_nm: float = 2.0) -> bool:
    """Give a row written before ``max_time_ratio`` existed that field, from its saved 1-min track:
    arrival at the first sample the aircraft no longer flies, so the ratio errs high by less than
    one minute over the direct time; ``time_ratio_from_track`` marks it. True if it was given."""
    if "max_time_ratio" in row or not row.get("n_arrived"):
        return False
    path = tracks_dir / row["planner"] / f"{row['encounter']}.npz"
    if not path.exists():
        return False
    from nftorch import resolve_scenario
    from nftorch.metrics import direct_time_min, time_ratio

    active = np.load(path)["active"]  # (A, minutes + 1)
    scenario = resolve_scenario(scenario_source(row["encounter"], tracks_dir.parent))
    ratios = []
    for i, (ac, direct) in enumerate(zip(scenario.aircraft, scenario.direct_distance_nm())):
        stopped = np.flatnonzero(~active[i])
        ratio = time_ratio(float(stopped[0]) if stopped.size else None,
                           direct_time_min(direct, arrival_radius_nm, ac.speed_kt))
        if ratio is not None:
            ratios.append(ratio)
    row["max_time_ratio"] = max(ratios) if ratios else None
    row["time_ratio_from_track"] = True
    return True


def size_of(row: dict) -> int:
    return int(row["n_aircraft"])


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def intrusion_severity(closest_nm: float) -> float:
    """How deep the closest approach went into the 5 nm separation, ``max((5 nm - closest) / 5 nm, 0)``:
    0 without a loss of separation, 1 at a collision."""
    return max((SEPARATION_NM - closest_nm) / SEPARATION_NM, 0.0)


def _values(rows: list[dict], key: str) -> list[float]:
    """The finite values of ``key`` over ``rows`` (a row written before the field existed has none)."""
    out = []
    for r in rows:
        v = r.get(key)
        if v is not None and math.isfinite(v):
            out.append(float(v))
    return out


def aggregate(rows: list[dict]) -> dict:
    """Per-resolver statistics over encounters (means over aircraft first, then over encounters). Fields
    that older rows lack (fuel, the flyability figures) are taken over the rows that have them, NaN if none
    does (``fuel_encounters``, ``audit_encounters``: how many)."""
    extra = [r["mean_extra_path"] for r in rows if r["mean_extra_path"] is not None]
    delay = [r["mean_delay_min"] for r in rows if r["mean_delay_min"] is not None]
    plan = [r["plan_time_per_step_s"] for r in rows if "plan_time_per_step_s" in r]
    ratios = [r["max_time_ratio"] for r in rows if r.get("max_time_ratio") is not None]
    closest = [r["closest_approach_nm"] for r in rows]
    severity = [intrusion_severity(c) for c in closest]
    fuel, fuel_kg = _values(rows, "mean_extra_fuel_fraction"), _values(rows, "total_extra_fuel_kg")
    audited = [r for r in rows if "max_accel_kt_s" in r]
    return {
        "encounters": len(rows),
        "los_encounters": sum(r["los_pairs"] > 0 for r in rows),
        "los_pairs": sum(r["los_pairs"] for r in rows),
        "closest_nm": min(closest, default=math.nan),
        "closest_median_nm": pct(closest, 50),
        "severity_mean": statistics.fmean(severity) if severity else math.nan,
        "severity_max": max(severity, default=math.nan),
        "extra_mean": statistics.fmean(extra) if extra else math.nan,
        "all_arrived": sum(r["all_arrived"] for r in rows),
        "aircraft_not_arrived": sum(r["n_aircraft"] - r["n_arrived"] for r in rows),
        "extra_median": pct(extra, 50), "extra_p95": pct(extra, 95),
        "delay_median": pct(delay, 50), "delay_p95": pct(delay, 95),
        "max_delay": max((r["max_delay_min"] for r in rows if r["max_delay_min"] is not None), default=math.nan),
        "max_time_ratio": max(ratios, default=math.nan),
        "late_encounters": sum(v > TIME_RATIO_LIMIT for v in ratios),
        "envelope_encounters": sum(r["envelope_violation"] > 0 for r in rows),
        "max_bank_deg": max((r["max_bank_deg"] for r in rows), default=math.nan),
        "fallback_steps": sum(r.get("fallback_steps", 0) for r in rows),
        "planned_encounters": sum("fallback_steps" in r for r in rows),
        "plan_time_per_step_s": statistics.fmean(plan) if plan else math.nan,
        "plan_time_median_s": pct(plan, 50),
        "fuel_encounters": len(fuel),
        "extra_fuel_mean": statistics.fmean(fuel) if fuel else math.nan,
        "extra_fuel_kg_total": sum(fuel_kg) if fuel_kg else math.nan,
        "extra_fuel_kg_mean": statistics.fmean(fuel_kg) if fuel_kg else math.nan,
        "audit_encounters": len(audited),
        "max_accel_kt_s": max(_values(audited, "max_accel_kt_s"), default=math.nan),
        "max_bank_ratio": max(_values(audited, "max_bank_ratio"), default=math.nan),
        "max_envelope_excess_kt": max(_values(audited, "max_envelope_excess_kt"), default=math.nan),
        "wall_time_s": sum(r["wall_time_s"] for r in rows),
    }


def vehicle(planner: str, rows: list[dict]) -> str:
    """The vehicle cell of a resolver: what its rows say (nftorch's: their configuration's limits), else
    :data:`VEHICLE`'s entry (rows written before the field), else blank."""
    said = list(dict.fromkeys(r["vehicle"] for r in rows if r.get("vehicle")))
    return "; ".join(said) if said else VEHICLE.get(planner, "")


def fuel_cell(a: dict) -> str:
    """Extra fuel: the mean over encounters of each one's mean fraction / the total over them (kg); blank
    without fuel rows, the count when only some rows have fuel."""
    if not a["fuel_encounters"]:
        return ""
    part = "" if a["fuel_encounters"] == a["encounters"] else f" ({a['fuel_encounters']} enc.)"
    return f"{fmt(100 * a['extra_fuel_mean'], '.2f')}% / {fmt(a['extra_fuel_kg_total'], '.0f')} kg{part}"


def notes(planners: list[str], rows: list[dict]) -> list[str]:
    """The lines under a table: which MVP row is flyable, and the conditions of the fuel column."""
    out = []
    mvp = [p for p in planners if p in MVP_PERF]
    if mvp:
        out.append("Vehicle: " + "; ".join(f"`{p}` (BlueSky `PERF {MVP_PERF[p]}`: {MVP_LIMITS[p]}) is "
                                           f"{VEHICLE[p].split(':')[0]}" for p in mvp)
                   + "; BlueSky turns at a 25 deg bank." + (
                       " The OpenAP row flies OpenAP's A321 limits converted to TAS at FL330 (nftorch.bsky: BlueSky's "
                       "MVP reads them as TAS while OpenAP holds them as CAS), inside the envelope: at most 459.5 kt "
                       "(Mach 0.79), so aircraft filed faster slow down to it." if "mvp-openap" in mvp else ""))
    conditions = sorted({(r["fuel_type"], r["fuel_altitude_ft"]) for r in rows if r.get("fuel_type")})
    if conditions:
        said = ", ".join(f"{t} at FL{alt / 100:.0f}" for t, alt in conditions)
        out.append(f"Extra fuel (OpenAP, `nftorch.metrics.fuel_summary`): every aircraft of every resolver "
                   f"taken as {said} (the BlueSky mapping's type and level), level, at 0.8 MTOW, against its direct "
                   f"route at the filed speed; mean over encounters of each one's mean fraction / total kg. "
                   f"Blank: rows written before the field, or flown without OpenAP.")
    return out


def table(rows_by: dict[str, list[dict]]) -> str:
    headers = ["resolver", "encounters", "LoS (enc.)", "closest (nm)", "all home", "aircraft not home",
               "extra path median / p95", "delay median / p95 (min)", "extra fuel mean / total", "max delay (min)",
               f"time / direct: max (enc. > {TIME_RATIO_LIMIT:g})", "envelope (enc.)",
               "max bank (deg)", "fallback steps", "plan s/step", "wall (s)", "vehicle"]
    body = []
    for planner, rows in rows_by.items():
        a = aggregate(rows)
        body.append([planner, a["encounters"], a["los_encounters"], fmt(a["closest_nm"]),
                     f"{a['all_arrived']}/{a['encounters']}", a["aircraft_not_arrived"],
                     f"{fmt(100 * a['extra_median'], '.2f')}% / {fmt(100 * a['extra_p95'], '.2f')}%",
                     f"{fmt(a['delay_median'], '.2f')} / {fmt(a['delay_p95'], '.2f')}", fuel_cell(a),
                     fmt(a["max_delay"]), f"{fmt(a['max_time_ratio'], '.2f')} ({a['late_encounters']})",
                     a["envelope_encounters"], fmt(a["max_bank_deg"]),
                     a["fallback_steps"] if a["planned_encounters"] else "",
                     fmt(a["plan_time_per_step_s"], ".2f"), fmt(a["wall_time_s"], ".0f"), vehicle(planner, rows)])
    return markdown_table(headers, body)


def dense_groups(rows_by: dict[str, list[dict]]) -> list[tuple[int, int]]:
    """The density family's groups present in ``rows_by``: traffic-N by N, then ring-N by N."""
    return sorted({dense_group(r["encounter"]) for rows in rows_by.values() for r in rows})


def group_summaries(rows_by: dict[str, list[dict]]) -> dict[str, dict[str, dict]]:
    """Per group of :func:`dense_groups` (e.g. ``traffic-40``), each resolver's :func:`aggregate`."""
    return {group_label(g): {p: aggregate(sel) for p, rs in rows_by.items()
                             if (sel := [r for r in rs if dense_group(r["encounter"]) == g])}
            for g in dense_groups(rows_by)}


def dense_table(rows_by: dict[str, list[dict]]) -> str:
    """The density family, one line per group (traffic-N, ring-N) and resolver."""
    headers = ["encounters", "resolver", "LoS (enc.)", "LoS pairs", "closest min / median (nm)",
               "intrusion mean / max", "extra path mean / p95", "extra fuel mean (% / kg)", "plan s/step median",
               "fallback steps", "max accel (kt/s)", "max bank ratio", "envelope excess max (kt)"]
    body = []
    for group in dense_groups(rows_by):
        for planner, rows in rows_by.items():
            sel = [r for r in rows if dense_group(r["encounter"]) == group]
            if not sel:
                continue
            a = aggregate(sel)
            fuel = (f"{_percent(a['extra_fuel_mean'])} / {fmt(a['extra_fuel_kg_mean'], '.0f')}"
                    if a["fuel_encounters"] else "")
            audit = a["audit_encounters"] > 0
            body.append([group_label(group), planner, f"{a['los_encounters']} / {a['encounters']}", a["los_pairs"],
                         f"{fmt(a['closest_nm'], '.2f')} / {fmt(a['closest_median_nm'], '.2f')}",
                         f"{fmt(a['severity_mean'], '.3f')} / {fmt(a['severity_max'], '.3f')}",
                         f"{_percent(a['extra_mean'])} / {_percent(a['extra_p95'])}", fuel,
                         fmt(a["plan_time_median_s"], ".2f", none=""),
                         a["fallback_steps"] if a["planned_encounters"] else "",
                         fmt(a["max_accel_kt_s"], ".2f", none="") if audit else "",
                         fmt(a["max_bank_ratio"], ".2f", none="") if audit else "",
                         fmt(a["max_envelope_excess_kt"], ".1f", none="") if audit else ""])
    return markdown_table(headers, body)


def dense_targets(rows_by: dict[str, list[dict]], resolver: str = "nftorch",
                  reference: str = "mvp-openap") -> list[str]:
    """Issue 33's targets on the density family, per group: ``resolver`` loses separation in no more
    encounters than the flyable MVP ``reference`` on the encounters both have flown, and in none up to
    N = :data:`CLEAN_UP_TO_N`. One line per group ("met", "not met (why)", or "open" while ``reference``
    has no rows there); empty without ``resolver``'s rows."""
    mine = rows_by.get(resolver, [])
    theirs = {r["encounter"]: r for r in rows_by.get(reference, [])}
    out = []
    for group in dense_groups({resolver: mine}):
        sel = [r for r in mine if dense_group(r["encounter"]) == group]
        lost = sum(r["los_pairs"] > 0 for r in sel)
        reasons = [f"a loss at N <= {CLEAN_UP_TO_N}"] if lost and group[1] <= CLEAN_UP_TO_N else []
        both = [r for r in sel if r["encounter"] in theirs]
        line = f"- {group_label(group)}: {resolver} {lost} of {len(sel)}"
        if both:
            mine_both = sum(r["los_pairs"] > 0 for r in both)
            ref = sum(theirs[r["encounter"]]["los_pairs"] > 0 for r in both)
            line += f"; on the {len(both)} both flew, {resolver} {mine_both}, {reference} {ref}"
            reasons += [f"more than {reference}"] if mine_both > ref else []
            verdict = f"not met ({', '.join(reasons)})" if reasons else "met"
        else:
            verdict = (f"not met ({', '.join(reasons)})" if reasons else
                       f"open (no {reference} rows to compare)")
        out.append(f"{line}: {verdict}")
    return out


def by_size_table(rows_by: dict[str, list[dict]]) -> str:
    sizes = sorted({size_of(r) for rows in rows_by.values() for r in rows})
    headers = ["N"] + [f"{p}: home / extra med / delay med / closest" for p in rows_by]
    body = []
    for n in sizes:
        cells = [n]
        for rows in rows_by.values():
            sel = [r for r in rows if size_of(r) == n]
            if not sel:
                cells.append("")
                continue
            a = aggregate(sel)
            cells.append(f"{a['all_arrived']}/{a['encounters']} / {fmt(100 * a['extra_median'], '.1f')}% / "
                         f"{fmt(a['delay_median'], '.1f')} / {fmt(a['closest_nm'])}")
        body.append(cells)
    return markdown_table(headers, body)


def plot_against_n(rows_by: dict[str, list[dict]], path: Path) -> None:
    from nftorch.io import savefig_atomic

    fig = Figure(figsize=(11, 4), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2, sharex=True)
    for k, (planner, rows) in enumerate(rows_by.items()):
        crossing = [r for r in rows if r["encounter"].startswith("traffic-")]  # the seeded family: a band per N
        rings = [r for r in rows if r["encounter"].startswith("ring-")]  # one encounter per N: markers
        recorded = [r for r in rows if is_flattened(r["encounter"])]  # recorded snapshots: small markers
        levels = [r for r in rows if level_of(r["encounter"]) is not None]
        sizes = sorted({size_of(r) for r in crossing})
        for ax, key, scale in ((ax1, "mean_extra_path", 100.0), (ax2, "mean_delay_min", 1.0)):
            med, lo, hi = [], [], []
            for n in sizes:
                v = [scale * r[key] for r in crossing if size_of(r) == n and r[key] is not None]
                med.append(pct(v, 50))
                lo.append(pct(v, 10))
                hi.append(pct(v, 90))
            line, = ax.plot(sizes, med, marker="o", color=f"C{k}", label=f"{planner}: traffic-N")  # as frontier.png
            ax.fill_between(sizes, lo, hi, color=line.get_color(), alpha=0.15)
            ring = [(size_of(r), scale * r[key]) for r in rings if r[key] is not None]
            if ring:
                ax.scatter(*zip(*ring), marker="D", s=36, color=line.get_color(), edgecolor="k", linewidth=0.5,
                           label=f"{planner}: ring-N", zorder=3)
            rec = [(size_of(r), scale * r[key]) for r in recorded if r[key] is not None]
            if rec:
                ax.scatter(*zip(*rec), marker="s", s=14, color=line.get_color(), alpha=0.6,
                           label=f"{planner}: recorded, flattened", zorder=2)
            lev = [(size_of(r), scale * r[key]) for r in levels if r[key] is not None]
            if lev:
                ax.scatter(*zip(*lev), marker="v", s=14, color=line.get_color(), alpha=0.6,
                           label=f"{planner}: recorded, by level", zorder=2)
    ax1.set_yscale("symlog", linthresh=1.0)  # linear below 1 %, so near-direct resolvers and the paper's fit
    ax1.set_ylabel("mean extra path per encounter (%, log above 1)")
    ax2.set_ylabel("mean delay per encounter (min)")
    for ax in (ax1, ax2):
        ax.set_xlabel("aircraft N")
        ax.grid(alpha=0.3)
    ax2.legend(*ax1.get_legend_handles_labels(), title="traffic-N: median, 10-90 % band", fontsize=7,
               loc="upper left")  # the delay panel has room in its upper left
    savefig_atomic(fig, path)


def plot_frontier(rows_by: dict[str, list[dict]], path: Path) -> None:
    from nftorch.io import savefig_atomic

    fig = Figure(figsize=(6.5, 5), layout="constrained")
    ax = fig.subplots()
    for k, (planner, rows) in enumerate(rows_by.items()):
        if planner == "straight":
            continue
        color = f"C{k}"  # as in extra_path_delay.png
        x = [100 * r["mean_extra_path"] for r in rows if r["mean_extra_path"] is not None]
        y = [r["closest_approach_nm"] for r in rows if r["mean_extra_path"] is not None]
        ax.scatter(x, y, s=12, alpha=0.5, color=color, label=f"{planner} (encounters)")
        if x:
            ax.scatter([np.median(x)], [np.median(y)], s=120, marker="*", edgecolor="k", color=color,
                       label=f"{planner} median", zorder=3)
    ax.axhline(5.0, color="k", ls="--", lw=1, label="5 nm: loss of separation")
    ax.set_xscale("symlog", linthresh=0.1)
    ax.set_xlabel("mean extra path per encounter (%)")
    ax.set_ylabel("closest approach in the encounter (nm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    savefig_atomic(fig, path)


def plot_dense(rows_by: dict[str, list[dict]], path: Path, share: bool = False) -> None:
    """The density family (or the super conflicts) against N: encounters with a loss of separation (their
    share of the resolver's encounters with ``share``: when resolvers fly different numbers, as nftorch's
    planner seeds on super-N) and mean extra path, per resolver (traffic-N, ring-N and super-N: a line each
    over N)."""
    from nftorch.io import savefig_atomic

    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(11, 4), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2, sharex=True)
    for k, (planner, rows) in enumerate(rows_by.items()):
        color = f"C{PLANNERS.index(planner) if planner in PLANNERS else 0}"
        shift = 0.4 * (k - (len(rows_by) - 1) / 2)  # side by side, so that equal counts stay visible
        for kind, style in ((0, dict(marker="o", ls="-")), (1, dict(marker="D", ls=":")), (2, dict(marker="s", ls="--"))):
            groups = [g for g in dense_groups({planner: rows}) if g[0] == kind]
            if not groups:
                continue
            stats = [aggregate([r for r in rows if dense_group(r["encounter"]) == g]) for g in groups]
            sizes = [g[1] for g in groups]
            label = f"{planner}: {GROUP_KINDS[kind]}-N"
            lost = [a["los_encounters"] / a["encounters"] if share else a["los_encounters"] for a in stats]
            ax1.plot([n + shift for n in sizes], lost, color=color, label=label, **style)
            ax2.plot(sizes, [100 * a["extra_mean"] for a in stats], color=color, label=label, **style)
    if share:
        ax1.set_ylabel("share of the encounters with a loss of separation")
        ax1.set_ylim(-0.05, 1.05)
    else:
        ax1.set_ylabel("encounters with a loss of separation")
        ax1.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax1.set_ylim(-0.5, max(1.0, ax1.get_ylim()[1]) + 0.5)
    ax2.set_ylabel("mean extra path over encounters (%, log)")
    ax2.set_yscale("log")  # 0.1-3 % crossings beside 10-140 % rings (MVP without performance, the paper preset)
    ax2.set_ylim(bottom=0.01)  # straight flight's rounding (1e-14 %) off the axis
    for ax in (ax1, ax2):
        ax.set_xlabel("aircraft N")
        ax.grid(alpha=0.3)
    if ax1.get_legend_handles_labels()[0]:  # with shares, in the extra path panel, whose upper left is free
        (ax2 if share else ax1).legend(*ax1.get_legend_handles_labels(), fontsize=7, loc="upper left")
    savefig_atomic(fig, path)


def featured(rows: list[dict]) -> list[tuple[int, dict, dict]]:
    """Per N of the ``traffic-N`` rows, ``(N, typical, worst)``: the encounter of median extra path and
    the worst one (not everyone home first, then the largest extra path)."""
    out = []
    for n in sorted({size_of(r) for r in rows if r["encounter"].startswith("traffic-")}):
        sel = sorted((r for r in rows if size_of(r) == n and r["encounter"].startswith("traffic-")),
                     key=lambda r: (r["all_arrived"], -(r["mean_extra_path"] or 0.0)))
        ranked = sorted(sel, key=lambda r: r["mean_extra_path"] if r["mean_extra_path"] is not None else math.inf)
        out.append((n, ranked[len(ranked) // 2], sel[0]))
    return out


def _rerun_note(track: Path, row: dict) -> str:
    """A title line when the saved track is of another run than the row (a rerun that diverged: the
    closed loop amplifies float-level differences between machines), else ''."""
    if not track.exists():
        return ""
    with np.load(track) as data:
        if "mean_extra_path" not in data.files or row.get("mean_extra_path") is None:
            return ""
        flown = float(data["mean_extra_path"])
    if abs(flown - row["mean_extra_path"]) <= 1e-4 * max(1.0, abs(row["mean_extra_path"])) + 1e-6:
        return ""
    return f"\ntrack: a rerun, {fmt(100 * flown, '.1f')}% extra"


def plot_tracks(rows: list[dict], planner: str, tracks_dir: Path, path: Path) -> None:
    """One column per N: the encounter of median extra path (typical) and the worst one."""
    from nftorch import resolve_scenario
    from nftorch.io import savefig_atomic

    columns = featured(rows)
    if not columns:
        return
    fig = Figure(figsize=(2.6 * len(columns), 5.4), layout="constrained")
    axes = np.atleast_2d(fig.subplots(2, len(columns))).reshape(2, len(columns))
    for col, (n, typical, worst) in enumerate(columns):
        for row, (label, r) in enumerate((("typical", typical), ("worst", worst))):
            ax = axes[row, col]
            sc = resolve_scenario(r["encounter"])
            f = tracks_dir / planner / f"{r['encounter']}.npz"
            if f.exists():
                data = np.load(f)
                for pos, act in zip(data["positions_nm"], data["active"]):
                    k = int(act.sum()) + 1
                    ax.plot(pos[:k, 0], pos[:k, 1], lw=0.8)
            for a in sc.aircraft:
                ax.plot([a.x_nm], [a.y_nm], "o", ms=2, color="k")
                ax.plot([a.dest_x_nm], [a.dest_y_nm], "x", ms=3, color="k")
            t = np.linspace(0, 2 * np.pi, 200)
            ax.plot(sc.workspace_radius_nm * np.cos(t), sc.workspace_radius_nm * np.sin(t), color="0.6", lw=0.6)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            home = "all home" if r["all_arrived"] else f"{r['n_aircraft'] - r['n_arrived']} not home"
            ax.set_title(f"{label}: {r['encounter']}\n{fmt(100 * (r['mean_extra_path'] or 0), '.1f')}% extra, "
                         f"{fmt(r['closest_approach_nm'])} nm, {home}" + _rerun_note(f, r), fontsize=7)
    savefig_atomic(fig, path)


def quick_budget(args: Args, argv: list[str]) -> Args:
    """``--quick``'s tiny budget; an option given explicitly in ``argv`` keeps its value."""
    dense, flows, supers = args.family == "dense", args.family == "flows", args.family == "super"
    budget = {"sizes": "2,3", "seeds_per_size": 1, "rings": "", "recorded": "",
              "super_sizes": "4" if supers else "", "super_seeds": 1,
              "dense_sizes": "40" if dense else "", "dense_seeds_per_size": 1, "dense_rings": "",
              "flow_densities": "1" if flows else "", "flow_seeds_per_density": 1, "flow_non_cooperative": "0",
              "samples": 16, "max_minutes": 30.0 if dense else 90.0,
              "planners": ",".join(p for p in args.planners.split(",") if p.strip() not in MVP_PERF)}
    given = explicit_options(Args, argv)
    return replace(args, **{k: v for k, v in budget.items() if k not in given})


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(Args, argv)
    if args.family not in FAMILIES:
        print(f"traffic: unknown family {args.family!r}; known: {', '.join(FAMILIES)}", file=sys.stderr)
        return 2
    if args.quick:
        args = quick_budget(args, argv)
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    unknown = [p for p in planners if p not in PLANNERS]
    if unknown:
        print(f"traffic: unknown planner(s) {unknown}; known: {', '.join(PLANNERS)}", file=sys.stderr)
        return 2
    if any(p in MVP_PERF for p in planners):
        nbs, why = _mvp_runner()
        if nbs is None:
            skipped = [p for p in planners if p in MVP_PERF]
            print(f"traffic: BlueSky MVP ({', '.join(skipped)}) skipped ({why}); install it with "
                  f"pip install -e \".[bluesky]\"")
            planners = [p for p in planners if p not in MVP_PERF]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tracks_dir = out / "tracks"
    results = out / "results.jsonl"
    bench_names = list(dict.fromkeys(encounter_names(args) + recorded_names(
        args, out, may_import=not args.report_only and args.family in ("all", "benchmark"))))
    dense = list(dict.fromkeys(dense_names(args)))
    flows = list(dict.fromkeys(flow_names_of(args)))
    supers = list(dict.fromkeys(super_names(args)))
    names = list(dict.fromkeys(bench_names + dense + flows + supers))
    fly = {"all": names, "benchmark": bench_names, "dense": dense, "flows": flows, "super": supers}[args.family]
    done = {(r["encounter"], r["planner"]) for r in load_rows(results)}
    # the paper preset is not flown on flows (it gets nobody home from N = 20 up in the benchmark); a
    # deterministic resolver flies a super-N once, not its planner-seed variants
    todo = [] if args.report_only else [(n, p) for n in fly for p in planners if (n, p) not in done
                                        and not (p == "paper" and flows_block.is_flow(n))
                                        and not (p in DETERMINISTIC and is_seed_variant(n))]
    print(f"traffic: {len(fly)} encounters ({args.family}) x {len(planners)} resolvers, {len(todo)} runs to do "
          f"-> {out}", flush=True)
    started = time.perf_counter()
    if todo:
        bar = tqdm(total=len(todo), desc="traffic runs", unit="run")
        los = 0
        with ProcessPoolExecutor(max(1, args.workers), mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(run_one, n, p, args, str(tracks_dir)) for n, p in todo]
            for fut in as_completed(futures):
                row = fut.result()
                append_row(results, row)
                los += row.get("los_pairs", 0)
                bar.update(1)
                bar.set_postfix(los=los)
        bar.close()
    from nftorch.io import atomic_write_text, write_result_json

    every = load_rows(results)
    if sum(backfill_time_ratio(r, tracks_dir) for r in every if "skipped" not in r):
        # kept in the rows, so that the report no longer needs the (uncommitted) tracks for them
        atomic_write_text(results, "".join(json.dumps(r) + "\n" for r in every))
    order = {n: k for k, n in enumerate(names)}
    rows = sorted((r for r in every if r["encounter"] in order and "skipped" not in r),
                  key=lambda r: order[r["encounter"]])
    # each resolver over the encounters it has flown (a resolver may be run on a subset, e.g. the
    # paper preset with --seeds-per-size 3); where the sets differ, a second table compares them all on
    # the encounters every resolver has flown
    in_bench, in_dense, in_flows, in_super = set(bench_names), set(dense), set(flows), set(supers)
    # a resolver with no rows in a family (not flown yet) is left out of its tables, and named
    def flown_by(wanted: set[str]) -> dict[str, list[dict]]:
        return {p: rs for p in planners if (rs := [r for r in rows if r["planner"] == p and r["encounter"] in wanted])}

    rows_by, dense_by, flows_by = flown_by(in_bench), flown_by(in_dense), flown_by(in_flows)
    super_by = flown_by(in_super)
    has_bench, has_dense, has_flows, has_super = bool(rows_by), bool(dense_by), bool(flows_by), bool(super_by)

    def family(keep) -> dict[str, list[dict]]:
        return {p: [r for r in rs if keep(r["encounter"])] for p, rs in rows_by.items()}

    by_level = any(level_of(r["encounter"]) is not None for rs in rows_by.values() for r in rs)
    # the benchmark: the synthetic encounters and the recorded traffic as it flew (by level); the flattened
    # snapshots join it only when no level was flown
    headline_by = family(lambda n: not is_flattened(n)) if by_level else rows_by
    flown = [{r["encounter"] for r in rs} for rs in headline_by.values()]
    common = set.intersection(*flown) if flown else set()
    same = all(f == common for f in flown)
    common_by = {p: [r for r in rs if r["encounter"] in common] for p, rs in headline_by.items()}
    families = {"synthetic": family(lambda n: not is_recorded(n)),
                "recorded_by_level": family(lambda n: level_of(n) is not None),
                "recorded_flattened": family(is_flattened)}
    summary = {p: aggregate(rs) for p, rs in headline_by.items()}
    cmd = ("python experiments/traffic_benchmark.py" + (" --quick" if args.quick else "")
           + ("" if args.family == "all" else f" --family {args.family}"))
    n_enc = len({r["encounter"] for rs in headline_by.values() for r in rs})
    levels = ", ".join(f"FL{v}" for v in _levels(args))
    recorded = (f"recorded snapshots {args.recorded} {args.recorded_at}, flattened and by level ({levels})"
                if args.recorded and levels else
                f"recorded snapshots {args.recorded} {args.recorded_at}" if args.recorded else "no recorded snapshots")
    covered = ("synthetic encounters and recorded traffic by flight level; the flattened snapshots are apart, "
               "below" if by_level else "every encounter")
    dense_what = (f"density family: sizes {args.dense_sizes or 'none'}, {args.dense_seeds_per_size} seeds per size "
                  f"from seed {args.dense_first_seed}, rings {args.dense_rings or 'none'}")
    flows_what = (f"flows: densities {args.flow_densities or 'none'}, {args.flow_seeds_per_density} seeds per density "
                  f"from seed {args.flow_first_seed}, non-cooperative fractions {args.flow_non_cooperative}")
    super_what = f"super conflicts: sizes {args.super_sizes or 'none'}, {args.super_seeds} planner seeds"
    md = ["# Traffic benchmark", "",
          f"Command: `{cmd}` (sizes {args.sizes}, {args.seeds_per_size} seeds per size from seed {args.first_seed}; "
          f"rings {args.rings or 'none'}; {recorded}; {dense_what}; {flows_what}; {super_what}; "
          f"{budget_what(args)}; cap {args.max_minutes:g} min). "
          f"Wall time of this invocation: {time.perf_counter() - started:.0f} s on {os.cpu_count()} cores "
          f"with {args.workers} workers."
          + (f" Encounters in the first table ({covered}): {n_enc}"
             + ("" if same else f"; flown by every resolver: {len(common)} (the second table)") + "."
             if has_bench else " No benchmark encounter has rows yet."), ""]
    note = notes([p for p in planners if p in rows_by or p in dense_by], rows)

    def unflown(by: dict) -> list[str]:
        missing = [p for p in planners if p not in by]
        return [f"Not flown on these encounters yet: {', '.join(missing)}.", ""] if missing else []

    if has_bench:
        md += unflown(rows_by) + [
               "Means over aircraft within an encounter, then median / 95th percentile over encounters. Delay: "
               "arrival minus (direct distance - Delta) / initial speed; extra path: fraction of the direct route; "
               "time / direct: the largest arrival time over that direct time of any aircraft (rows written "
               "before the field existed: from the 1-min tracks, high by < 1 min over the direct time).", "",
               table(headline_by), ""] + [line + "\n" for line in note]
        if not same:
            md += [f"## On the {len(common)} encounters every resolver has flown", "", table(common_by), ""]
        synthetic_by = families["synthetic"]
        if any(is_recorded(r["encounter"]) for rs in rows_by.values() for r in rs):
            md += ["## Synthetic encounters (traffic-N, ring-N)", "", table(synthetic_by), ""]
        if by_level:
            md += [f"## Recorded traffic by flight level ({args.recorded}, {args.recorded_at}; {levels} one at a "
                   "time; scenarios in recorded/flL/)", "", table(families["recorded_by_level"]), ""]
        if any(is_flattened(r["encounter"]) for rs in rows_by.values() for r in rs):
            title = (f"## Recorded snapshots, flattened ({args.recorded}, {args.recorded_at}; the importer's layer in "
                     "one plane, a density stress test: most of its planar conflicts were vertically separated in the "
                     "air; scenarios in recorded/)" if by_level else
                     f"## Recorded snapshots ({args.recorded}, {args.recorded_at}; scenarios in recorded/)")
            md += [title, "", table(families["recorded_flattened"]), ""]
        md += ["## By aircraft count (synthetic encounters)", "", by_size_table(synthetic_by), ""]
    if has_dense:
        md += [f"## Density family (issue 33; {dense_what.removeprefix('density family: ')})", "",
               "Per N (traffic-N: the seeded crossings; ring-N: one ring each) and resolver. Intrusion: "
               f"max(({SEPARATION_NM:g} nm - closest) / {SEPARATION_NM:g} nm, 0) per encounter; extra path: mean "
               "and 95th percentile over encounters of each one's mean over aircraft; extra fuel: mean over "
               "encounters of each one's mean fraction and total kg; max accel, bank ratio (over tan 30 deg) and "
               "envelope excess: the largest over the encounters, from the flown states. Blank: not measured (no "
               "plan steps for straight and MVP; rows written before the field).", "",
               dense_table(dense_by), ""] + [line + "\n" for line in note] + unflown(dense_by)
        targets = dense_targets(dense_by)
        if targets:
            md += [f"Issue 33's targets (encounters with a loss of separation: no more than the flyable MVP's, "
                   f"mvp-openap, on the same encounters, at every N; none up to N = {CLEAN_UP_TO_N}):", ""]
            md += targets + [""]
    if has_flows:
        from nftorch.flow import measurement_window

        t0, t1 = measurement_window()
        md += [f"## Flows (issue 36; {flows_what.removeprefix('flows: ')})", "",
               f"Each flow: the 100 nm sector of `flow-D-sSEED` (nftorch.flow; docs/sector.md) held at D aircraft per "
               f"10,000 nm^2, counted from {t0:g} to {t1:g} min (the warm-up before is flown, not counted). Per "
               f"density and resolver, summed over its flows: conflicts (state-based, 5 nm, 5 min look-ahead, each "
               f"pair once per conflict, every resolver detected every {flows_block.DETECTION_INTERVAL_MIN:g} min) and "
               "LoS per flight hour, IPR (pooled), intrusion severity over the LoS, DEP = conflicts / conflicts of "
               "the same flows flown unresolved (straight) - 1 (pooled); closest approach and extra path (mean over "
               "flows of each one's mean over its arrived aircraft) over the whole flight; mean in the air over "
               "the window, most in the air at once. Non-cooperative aircraft fly straight to their exit; a LoS "
               "between two of them is no resolver's and is shown apart.", "",
               flows_block.table(flows_by), ""] + [line + "\n" for line in notes(list(flows_by), rows)] + unflown(flows_by)
        flow_targets = flows_block.targets(flows_by)
        if flow_targets:
            md += ["Issue 36's targets (0 LoS and IPR 1.0 up to D = 20, fewer LoS than the flyable MVP at 30; DEP at "
                   "most MVP's; extra path at most MVP's + 0.2 point):", ""] + flow_targets + [""]
    if has_super:
        md += [f"## BlueSky's super conflict (issue 37; {super_what.removeprefix('super conflicts: ')})", "",
               "super-N (nftorch.bsky.super; docs/bluesky.md): BlueSky's `SYN SUPER N`, N aircraft on a 30 nm ring "
               "flying at its centre at 510.7 kt (CAS 200 m/s at FL200), each to its antipode. nftorch flies each "
               "with every planner seed (encounters = N x seeds), straight and MVP once; BlueSky flies it at FL200. "
               "Columns as the density family's.", "",
               dense_table(super_by), ""] + [line + "\n" for line in notes(list(super_by), rows)]
        if "mvp-openap" in super_by:
            md += ["Here BlueSky flies at FL200, not FL330: OpenAP's A321 is capped at its VMO, 350 kt CAS = 463 kt TAS "
                   "at FL200, below the ring's 510.7 kt, so the mvp-openap aircraft slow down (a delay, and extra fuel "
                   "below 0 against the filed speed).", ""]
        md += unflown(super_by)
    atomic_write_text(out / "table.md", "\n".join(md) + "\n")
    write_result_json(out / "summary.json", {
        "args": vars(args), "summary": summary,
        "summary_common": {p: aggregate(rs) for p, rs in common_by.items()},
        "summary_families": {f: {p: aggregate(rs) for p, rs in by.items() if rs} for f, by in families.items()},
        "summary_dense": group_summaries(dense_by),
        "summary_flows": flows_block.summaries(flows_by),
        "summary_super": group_summaries(super_by)})
    if has_bench:  # the benchmark's figures are left as they are when it has no rows (a --family dense run)
        plot_against_n(rows_by, out / "extra_path_delay.png")
        plot_frontier(rows_by, out / "frontier.png")
    if has_dense:
        plot_dense(dense_by, out / "dense.png")
    if has_super:
        plot_dense(super_by, out / "super.png", share=True)
    if has_flows:
        flows_block.plot_against_density(flows_by, out / "flows.png")
        flows_block.plot_plan_time(flows_by, out / "flows_plan_time.png")
        for p in flows_by:
            if p != "straight" and not flows_block.plot_worst_tracks(flows_by[p], p, tracks_dir,
                                                                       out / f"flows_worst_{p}.png"):
                print(f"traffic: flows_worst_{p}.png left as it is (tracks missing under {tracks_dir})")
    for p in rows_by:
        if p == "straight":
            continue
        shown = sorted({r["encounter"] for _, typical, worst in featured(rows_by[p]) for r in (typical, worst)})
        missing = [name for name in shown if not (tracks_dir / p / f"{name}.npz").exists()]
        if not missing:
            plot_tracks(rows_by[p], p, tracks_dir, out / f"tracks_{p}.png")
        else:  # the tracks are not committed: a report on another machine keeps the figure it has
            print(f"traffic: {len(missing)} of the {len(shown)} tracks tracks_{p}.png shows are missing under "
                  f"{tracks_dir} ({', '.join(missing)}); the figure is left as it is")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
