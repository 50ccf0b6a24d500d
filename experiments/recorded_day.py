"""A recorded day (issue 36): every flight of a layer between two times, flown as recorded and by nftorch.

    python experiments/recorded_day.py                         # the Swiss sample 05:00-22:00, by level and flattened
    python experiments/recorded_day.py --quick --out /tmp/rd   # half an hour, FL380 and flattened, tiny budget (smoke)

Needs the extra ``pip install -e ".[traffic]"``. ``import-adsb --from --to`` (:mod:`nftorch.adsb.day`) turns
``--source`` between ``--start`` and ``--end`` into one scenario with entries per flight level of
``--layer-lo``..``--layer-hi`` (``fl340`` ...) and one of the flattened layer (``flat``): each flight enters
where and when it entered in level flight and its destination is where it left, with an exit gate of
``--exit-gate`` nm (5, as the flows'; 0: none): it has arrived once abeam its destination within that
distance (docs/model.md, "Exit gates"). Each scenario is flown:

    recorded   the recorded flights, from their entries to their destinations
    onboard    the on-board layer alone (``nftorch.simulate``: no ground plan, every uplink silent)
    nftorch    the default resolver (``MPCPlanner(MPCConfig(seed=...))``), flying everything from entry
    mvp        BlueSky's MVP with its OpenAP performance model (``nftorch.bsky.run_bluesky(..., perf="OPENAP")``,
               the flyable MVP: A321 limits at FL330), each aircraft created at its entry, logged every
               0.1 min; needs ``pip install -e ".[bluesky]"`` (skipped with a note without it). Its
               non-cooperative aircraft (``RESOOFF``) fly their recorded track as waypoints every 0.5 min
               (:func:`nftorch.bsky.track_waypoints`)

and measured by the code nftorch's runs use (:func:`nftorch.metrics.scenario_metrics`,
:func:`nftorch.metrics.fuel_summary` with OpenAP when installed, :func:`nftorch.sector_metrics.flown_sector_metrics`):
losses of separation, closest approach, everyone home, each aircraft's flight time against the direct
time at its filed speed (the issue's 1.3x), delay, extra path and extra fuel against what was really
flown, conflicts and LoS per flight hour, IPR, the vehicle's limits, wall and plan time. Writes
``table.md``, ``results.json``, ``day_tracks.png`` (the flattened day: recorded and flown tracks
coloured by entry time) and ``day_in_air.png`` (aircraft in the air against time) into ``--out``.
"""

from __future__ import annotations

import math
import statistics
import sys
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import fmt, markdown_table, parse_args  # noqa: E402
from real_traffic import git_commit, planar_trajectory  # noqa: E402

from nftorch import MPCConfig, MPCPlanner, simulate  # noqa: E402
from nftorch.io import atomic_write_text, savefig_atomic, write_result_json  # noqa: E402
from nftorch.metrics import fuel_summary, scenario_metrics  # noqa: E402
from nftorch.rollout import Trajectory  # noqa: E402
from nftorch.sector_metrics import flown_sector_metrics  # noqa: E402

WAYS = ("recorded", "onboard", "nftorch", "mvp")


@dataclass
class Args:
    """A recorded day flown as recorded, by the on-board layer alone and by nftorch's default resolver."""

    source: str = "switzerland"
    """traffic sample name, or a CSV/Parquet of state vectors"""
    start: str = "2018-08-01T05:00"
    """the window's start (as import-adsb --from)"""
    end: str = "2018-08-01T22:00"
    """the window's end (as import-adsb --to)"""
    layer_lo: int = 340
    """lowest flight level of the layer"""
    layer_hi: int = 380
    """highest flight level of the layer"""
    levels: bool = True
    """also fly each flight level apart (as flown: aircraft on different levels are vertically separated)"""
    ways: str = ",".join(WAYS)
    """ways to fly each scenario (comma-separated: recorded, onboard, nftorch, mvp)"""
    non_cooperative: float = 0.0
    """fraction of the aircraft made cooperative: false (import-adsb --non-cooperative; chosen by --nc-seed):
    they fly their recorded track whatever the others do (in BlueSky: as waypoints every 0.5 min), and the others must keep
    clear"""
    nc_seed: int = 0
    """seed of the non-cooperative choice"""
    exit_gate: float = 5.0
    """every aircraft's exit gate half-width, nm (import-adsb --exit-gate; 0: none, arrival in the 2 nm disc only)"""
    seed: int = 0
    """planner seed"""
    samples: int = 0
    """proposals per MPC step (0: MPCConfig's default)"""
    out: str = "experiments/results/recorded_day"
    """output directory"""
    quick: bool = False
    """smoke test: 10:00-10:30, FL380 and the flattened layer, 12 samples, horizon 3"""


def recorded_trajectory(window, dt: float) -> Trajectory:
    """The recorded flights of ``window`` on the grid ``k dt`` from its start: each aircraft frozen at its
    start state until its entry sample and at its destination from its last recorded sample on."""
    sc = window.scenario
    entry = scenario_entry_samples_of(sc, dt)
    tracks = [window.recorded[i] for i in sc.ids]
    grid = np.arange(0.0, max(t[-1, 0] for t in tracks) + 2 * dt + 1e-9, dt)
    x, y, h, v = (np.empty((sc.n_aircraft, len(grid))) for _ in range(4))
    active = np.zeros((sc.n_aircraft, len(grid)), dtype=bool)
    for a, t in enumerate(tracks):
        x[a], y[a] = np.interp(grid, t[:, 0], t[:, 1]), np.interp(grid, t[:, 0], t[:, 2])
        h[a] = np.interp(grid, t[:, 0], np.unwrap(np.radians(t[:, 3])))
        v[a] = np.interp(grid, t[:, 0], t[:, 4])
        last = int(math.floor(t[-1, 0] / dt + 1e-9))
        active[a, int(entry[a]):last] = True  # flying from its entry up to its destination (its arrival sample)
    return planar_trajectory(x, y, h, v, active, sc.workspace_radius_nm, dt)


def scenario_entry_samples_of(sc, dt: float) -> np.ndarray:
    return np.array([round(a.enter_min / dt) for a in sc.aircraft])


def fly(window, way: str, cfg: MPCConfig, minutes: float) -> tuple[Trajectory, float, dict]:
    """The trajectory of one way of flying ``window``, its wall time (s) and extras (plan times)."""
    sc = window.scenario
    t0 = time.perf_counter()
    extra: dict[str, Any] = {}
    if way == "recorded":
        traj = recorded_trajectory(window, cfg.model.dt_min)
    elif way == "onboard":
        traj = simulate(sc, minutes=minutes, model=cfg.model).trajectory
    elif way == "mvp":
        from nftorch.bsky import run_bluesky

        run = run_bluesky(bluesky_ids(sc), "MVP", perf="OPENAP", max_minutes=minutes, log_every_s=6.0,
                          timeout_s=6 * 3600.0)
        traj = run.trajectory
        extra["arrived_past_route_end"] = len(run.report.get("arrived_past_route_end") or [])
    else:
        run = MPCPlanner(replace(cfg, max_minutes=minutes)).run(sc, progress=False)
        traj = run.trajectory
        extra["plan_time_s_per_step"] = run.plan_time_s / max(1, run.mpc_steps)
        extra["steps"] = run.mpc_steps
        extra["fallback_steps"] = len(run.fallback_steps)
    return traj, time.perf_counter() - t0, extra


def bluesky_ids(sc):
    """``sc`` with ids BlueSky takes as callsigns (letters and digits): a later stay's ``NAME-2`` becomes
    ``NAME2`` (``NAME2X``... if taken). The trajectory keeps the scenario's order, so rows are measured on
    ``sc`` itself."""
    taken, ids = set(), []
    for a in sc.aircraft:
        cs = "".join(ch for ch in a.id.upper() if ch.isascii() and ch.isalnum())[:15] or "AC"
        while cs in taken:
            cs = (cs + "X")[-16:]
        taken.add(cs)
        ids.append(cs)
    if ids == [a.id for a in sc.aircraft]:
        return sc
    return replace(sc, aircraft=tuple(replace(a, id=i) for a, i in zip(sc.aircraft, ids)))


def measure(window, traj: Trajectory, recorded: dict | None) -> dict[str, Any]:
    """One run's row; ``recorded``: the recorded run's row (None for itself)."""
    sc = window.scenario
    m = scenario_metrics(traj, sc)
    ids = sc.ids
    direct_min = {a.id: d / a.speed_kt * 60.0 for a, d in zip(sc.aircraft, sc.direct_distance_nm())}
    flight = {i: m.flight_time_min(i) for i in ids}
    ratio = {i: flight[i] / direct_min[i] for i in ids if flight[i] is not None and direct_min[i] > 0.5}
    ratios = list(ratio.values())
    enter = {a.id: a.enter_min for a in sc.aircraft}
    free = {a.id for a in sc.aircraft if not a.cooperative}
    row: dict[str, Any] = {
        "aircraft": sc.n_aircraft, "los_pairs": m.los_count, "closest_nm": m.min_separation_nm,
        "arrived": sum(v is not None for v in flight.values()), "all_arrived": m.all_arrived,
        "time_ratio_max": max(ratios, default=None), "time_ratio_over_1_3": sum(r > 1.3 for r in ratios),
        "max_accel_kt_s": m.max_accel_kt_s, "max_bank_ratio": m.max_bank_ratio,
        "max_envelope_excess_kt": m.max_envelope_excess_kt, "min_speed_kt": m.min_speed_kt,
        "max_speed_kt": m.max_speed_kt, "flight_time_min": flight, "path_length_nm": m.path_length_nm,
        # who: the aircraft above 1.3x their direct time, and each loss of separation (kept in results.json)
        "time_ratio_outliers": [{"id": i, "ratio": ratio[i], "enter_min": enter[i], "flight_min": flight[i],
                                 "direct_min": direct_min[i]}
                                for i in sorted((i for i in ratio if ratio[i] > 1.3), key=lambda i: -ratio[i])],
        "los_events": [{**e, "both_non_cooperative": all(p in free for p in e["pair"])} for e in m.los_events],
    }
    row["los_pairs_non_cooperative"] = sum(e["both_non_cooperative"] for e in row["los_events"])
    extra = [v for v in m.extra_path_fraction.values() if v is not None]
    row["extra_path_vs_direct_mean"] = statistics.fmean(extra) if extra else None
    try:
        fuel = fuel_summary(traj, sc)
        row["fuel_kg"] = fuel.fuel_kg
        row["extra_fuel_vs_direct_mean"] = fuel.mean_extra_fuel_fraction
    except Exception as e:  # OpenAP not installed: no fuel figures
        row["fuel_kg"], row["extra_fuel_vs_direct_mean"], row["fuel_note"] = None, None, str(e).split("\n")[0]
    s = flown_sector_metrics(traj, sc)
    row.update(conflicts=s.conflicts, conflicts_per_hour=s.conflicts_per_hour, losses_per_hour=s.losses_per_hour,
               ipr=s.ipr, flight_hours=s.flight_hours)
    if recorded is not None:
        both = [i for i in ids if flight[i] is not None and recorded["flight_time_min"][i] is not None]
        delays = [flight[i] - recorded["flight_time_min"][i] for i in both]
        paths = [m.path_length_nm[i] / recorded["path_length_nm"][i] - 1.0 for i in both
                 if recorded["path_length_nm"][i] > 0.5]
        row["delay_vs_recorded_median_min"] = statistics.median(delays) if delays else None
        row["delay_vs_recorded_max_min"] = max(delays, default=None)
        row["extra_path_vs_recorded_mean"] = statistics.fmean(paths) if paths else None
        fr, fo = recorded.get("fuel_kg"), row.get("fuel_kg")
        if isinstance(fr, dict) and isinstance(fo, dict):
            pairs = [(fo[i], fr[i]) for i in both if fo.get(i) and fr.get(i)]
            row["extra_fuel_vs_recorded"] = (sum(a for a, _ in pairs) / sum(b for _, b in pairs) - 1.0) if pairs \
                else None
    return row


def in_the_air(traj: Trajectory) -> np.ndarray:
    return traj.active[0].sum(0).numpy()


def plot_tracks(window, trajs: dict[str, Trajectory], path: Path) -> Path:
    """The recorded tracks and nftorch's (or the on-board layer's) side by side, coloured by entry time."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    ways = [w for w in ("recorded", "nftorch", "onboard") if w in trajs][:2]
    fig = Figure(figsize=(6.0 * len(ways) + 1.0, 5.0), layout="constrained")
    sc = window.scenario
    enter = np.array([a.enter_min for a in sc.aircraft])
    norm, cmap = Normalize(0.0, max(1.0, float(enter.max())) / 60.0), colormaps["viridis"]
    axes = [fig.add_subplot(1, len(ways), n + 1) for n in range(len(ways))]
    for ax, way in zip(axes, ways):
        pos, act = trajs[way].positions_nm[0].numpy(), trajs[way].active[0].numpy()
        for a in range(sc.n_aircraft):
            k = act[a]
            if k.any():
                ax.plot(pos[a, k, 0], pos[a, k, 1], lw=0.5, color=cmap(norm(enter[a] / 60.0)))
        ax.set_aspect("equal")
        ax.set_title(f"{way} ({sc.n_aircraft} aircraft)")
        ax.set_xlabel("x (nm)")
        ax.set_ylabel("y (nm)")
    fig.colorbar(ScalarMappable(norm, cmap), ax=axes, label="entry (hours from the start)", shrink=0.8)
    fig.suptitle(f"{sc.name}: tracks coloured by entry time")
    return savefig_atomic(fig, path, dpi=120)


def plot_in_air(curves: dict[str, dict[str, np.ndarray]], dt: float, start_label: str, path: Path) -> Path:
    fig = Figure(figsize=(10.0, 4.0), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    for name, ways in curves.items():
        for way, c in ways.items():
            if way in ("recorded", "nftorch"):
                ax.plot(np.arange(len(c)) * dt / 60.0, c, lw=0.8, label=f"{name} {way}",
                        ls="-" if way == "recorded" else "--")
    ax.set_xlabel(f"hours from {start_label}")
    ax.set_ylabel("aircraft in the air")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    return savefig_atomic(fig, path, dpi=120)


HEAD = ["scenario", "way", "aircraft", "LoS pairs", "closest (nm)", "home", "time / direct max (> 1.3x)",
        "delay vs recorded median / max (min)", "extra path vs recorded", "extra path vs direct", "extra fuel vs recorded",
        "conflicts / flight h", "LoS / flight h", "IPR", "max kt/s, bank ratio", "speeds (kt)", "wall (s)",
        "plan s / step"]


def table_row(name: str, way: str, r: dict) -> list:
    pct = lambda v: fmt(None if v is None else 100.0 * v, ".2f") + (" %" if v is not None else "")  # noqa: E731
    nc = r.get("los_pairs_non_cooperative")
    los = f"{r['los_pairs']}" + (f" ({nc} between two non-coop.)" if nc else "")
    return [name, way, r["aircraft"], los, fmt(r["closest_nm"], ".2f"),
            f"{r['arrived']}/{r['aircraft']}", f"{fmt(r['time_ratio_max'], '.2f')} ({r['time_ratio_over_1_3']})",
            f"{fmt(r.get('delay_vs_recorded_median_min'), '.2f')} / {fmt(r.get('delay_vs_recorded_max_min'), '.1f')}",
            pct(r.get("extra_path_vs_recorded_mean")), pct(r.get("extra_path_vs_direct_mean")),
            pct(r.get("extra_fuel_vs_recorded")), fmt(r["conflicts_per_hour"], ".3f"),
            fmt(r["losses_per_hour"], ".3f"), fmt(r["ipr"], ".3f"),
            f"{fmt(r['max_accel_kt_s'], '.2f')}, {fmt(r['max_bank_ratio'], '.3f')}",
            f"{fmt(r['min_speed_kt'], '.0f')}-{fmt(r['max_speed_kt'], '.0f')}", fmt(r["wall_s"], ".0f"),
            fmt(r.get("plan_time_s_per_step"), ".2f")]


def write_outputs(args, cfg, results: dict, notes: list, out: Path, partial: bool) -> None:
    """table.md and results.json of the scenarios flown so far (written after each, so that a run stopped
    part-way keeps them; ``partial`` says so in both)."""
    commit = git_commit()
    table = [table_row(name, way, r) for name, res in results.items() for way, r in res["runs"].items()]
    lines = [f"# A recorded day: {args.source} {args.start} to {args.end}", "",
             f"FL{args.layer_lo}-FL{args.layer_hi} flattened (`flat`) and by flight level, 300 nm workspace, "
             + (f"exit gates {args.exit_gate:g} nm" if args.exit_gate else "no exit gates (arrival within 2 nm)")
             + (f", {100 * args.non_cooperative:g} % of the aircraft non-cooperative (seed {args.nc_seed}: they fly "
                "their recorded tracks; in BlueSky as waypoints every 0.5 min)" if args.non_cooperative else "") + "; planner "
             f"`MPCConfig` (samples {cfg.search.samples}, seed {cfg.seed}); nftorch commit {commit}"
             + (" (quick budget)" if args.quick else "") + "."
             + (" **Partial: the scenarios flown so far.**" if partial else ""), "",
             markdown_table(HEAD, table), "",
             "Time / direct: each aircraft's flight time from its entry over its direct distance at its filed speed "
             "(the largest, and how many exceed 1.3x). Delay, extra path and extra fuel against the recorded flight "
             "of the same aircraft (arrived in both). Conflicts and LoS per flight hour: BlueSky's state-based "
             "test (5 nm, 5 min), each pair once per conflict; in `recorded`, the vertically separated pairs a "
             "flattened layer puts in one plane.", "", "## Aircraft left out", ""] + [f"- {n}" for n in notes or ["none"]]
    slow = [f"- {name} {way}: " + ", ".join(f"{o['id']} {o['ratio']:.2f}x (entered {o['enter_min']:.0f} min, "
                                           f"{o['flight_min']:.0f} of {o['direct_min']:.0f} min)" for o in r["time_ratio_outliers"][:8])
            + (f", and {len(r['time_ratio_outliers']) - 8} more" if len(r["time_ratio_outliers"]) > 8 else "")
            for name, res in results.items() for way, r in res["runs"].items()
            if way != "recorded" and r.get("time_ratio_outliers")]
    lines += ["", "## Aircraft above 1.3x their direct time", ""] + (slow or ["- none"])
    atomic_write_text(out / "table.md", "\n".join(lines) + "\n")
    write_result_json(out / "results.json", {"args": asdict(args), "planner": cfg.to_dict(), "commit": commit,
                                             "warnings": notes, "scenarios": results, "partial": partial})


def main(argv=None) -> int:
    args = parse_args(Args, argv)
    from nftorch.adsb._deps import require

    require("pandas", "pyproj", why="experiments/recorded_day.py")
    from nftorch.adsb.importer import import_adsb_window, import_adsb_window_by_level
    from nftorch.adsb.snapshot import ADSBWarning

    if args.quick:
        args = replace(args, start="2018-08-01T10:00", end="2018-08-01T10:30", samples=args.samples or 12)
    ways = tuple(w.strip() for w in args.ways.split(",") if w.strip())
    unknown = [w for w in ways if w not in WAYS]
    if unknown:
        raise SystemExit(f"recorded_day.py: unknown ways {unknown} (choose from {', '.join(WAYS)})")
    if "mvp" in ways:
        from nftorch.bsky import bluesky_available

        ok, why = bluesky_available()
        if not ok:
            print(f"recorded_day.py: BlueSky MVP skipped ({why}); install it with pip install -e \".[bluesky]\"")
            ways = tuple(w for w in ways if w != "mvp")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = MPCConfig(seed=args.seed)
    if args.samples:
        cfg = cfg.with_options(samples=args.samples)
    if args.quick:
        cfg = replace(cfg, horizon=3)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ADSBWarning)
        nc = dict(non_cooperative=args.non_cooperative, seed=args.nc_seed, exit_gate_nm=args.exit_gate)
        windows = {"flat": import_adsb_window(args.source, args.start, args.end, out / "scenarios",
                                              layer=(args.layer_lo, args.layer_hi), **nc)}
        if args.levels:  # --quick: the top level only
            by_level = import_adsb_window_by_level(args.source, args.start, args.end, out / "scenarios",
                                                   layer=(args.layer_hi if args.quick else args.layer_lo, args.layer_hi),
                                                   **nc)
            windows.update({f"fl{level}": w for level, w in sorted(by_level.items())})
    notes = [" ".join(str(w.message).split()) for w in caught if issubclass(w.category, ADSBWarning)]

    results, curves, flat_trajs = {}, {}, {}
    for name, win in windows.items():
        sc = win.scenario
        minutes = math.ceil(max(f.destination_min for f in win.flights) + 60.0)
        rows, recorded = {}, None
        curves[name] = {}
        for way in ways:
            traj, wall, extra = fly(win, way, cfg, minutes)
            row = measure(win, traj, None if way == "recorded" else recorded)
            row.update(wall_s=wall, **extra)
            rows[way] = row
            curves[name][way] = in_the_air(traj)
            if way == "recorded":
                recorded = row
            if name == "flat":
                flat_trajs[way] = traj
            print(f"{name:5s} {way:8s} {sc.n_aircraft} aircraft: LoS {row['los_pairs']} closest "
                  f"{row['closest_nm']:.2f} nm, home {row['arrived']}/{row['aircraft']}, time ratio max "
                  f"{fmt(row['time_ratio_max'], '.2f')}, {wall:.0f} s", flush=True)
        results[name] = {"scenario": sc.name, "aircraft": sc.n_aircraft, "most_in_the_air": win.most_in_the_air(),
                         "dropped": list(win.dropped), "speed_limits_kt": list(sc.speed_limits_kt),
                         "runs": {w: {k: v for k, v in r.items() if k not in ("flight_time_min", "path_length_nm",
                                                                             "fuel_kg")}
                                  for w, r in rows.items()}}
        write_outputs(args, cfg, results, notes, out, partial=name != list(windows)[-1])
        if name == "flat":
            plot_tracks(windows["flat"], flat_trajs, out / "day_tracks.png")
            flat_trajs.clear()
    plot_in_air(curves, cfg.model.dt_min, args.start, out / "day_in_air.png")
    print(f"wrote {out / 'table.md'}, results.json, day_tracks.png, day_in_air.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
