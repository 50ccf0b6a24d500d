"""Real traffic (issue 16): snapshots of recorded ADS-B, flown as recorded, straight, by nftorch and by MVP.

    python experiments/real_traffic.py                        # every hour of the switzerland sample (~60 min)
    python experiments/real_traffic.py --quick --out /tmp/rt  # two snapshots, tiny planner budget (smoke test)

Needs the extra ``pip install -e ".[traffic]"``. Snapshots (:func:`nftorch.adsb.importer.snapshots`)
of ``--source`` at ``--at`` (default every whole hour of the recording), one cruise layer
(``--layer-lo``..``--layer-hi``), a ``--radius`` nm workspace around the middle of the recording,
destinations ``--horizon`` minutes ahead. Per snapshot, four ways to fly it:

    recorded   the recorded flights, replayed from the snapshot to their destinations
    straight   the unresolved baseline: each aircraft straight at its destination at its initial
               speed (it turns onto the bearing at once; no resolution)
    nftorch    ``MPCPlanner(MPCConfig(seed=...))``: today's default planner
    mvp        BlueSky's MVP (``run_bluesky`` of ``nftorch.bsky``, or of ``nftorch.bluesky`` before
               it became a package), when bluesky-simulator is installed

Every run becomes a planar trajectory sampled every ``dt`` (0.1 min) and is measured by
:func:`nftorch.metrics.compute_metrics`, the function nftorch's own runs use; an aircraft has
arrived once within ``Delta`` (2 nm) of its destination, in every run. Per snapshot and way:
losses of separation (pairs closer than 5 nm; the recording's are aircraft vertically separated in
the air, flattened into one layer here), closest approach, whether every aircraft arrived, delay and
extra path against the recorded flight and against the straight route, envelope violations, heading
rates. Writes ``table.md``, ``results.json``, ``map.png`` (one snapshot: recorded against flown
tracks), ``snapshots.png`` (per-snapshot losses, delays) into ``--out``.
"""

from __future__ import annotations

import math
import statistics
import subprocess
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

from nftorch import MPCConfig, MPCPlanner  # noqa: E402
from nftorch.io import atomic_write_text, savefig_atomic, write_result_json  # noqa: E402
from nftorch.metrics import compute_metrics  # noqa: E402
from nftorch.rollout import Trajectory  # noqa: E402
from nftorch.simulation import ModelConfig  # noqa: E402

WAYS = ("recorded", "straight", "nftorch", "mvp")


@dataclass
class Args:
    """Recorded ADS-B snapshots flown as recorded, straight, by nftorch's planner and by BlueSky MVP."""

    source: str = "switzerland"
    """traffic sample name, or a CSV/Parquet of state vectors"""
    at: str = "all"
    """snapshot times: all (every whole hour), START/END/STEP, or one time"""
    layer_lo: int = 340
    """lowest flight level of the cruise layer"""
    layer_hi: int = 380
    """highest flight level of the cruise layer"""
    radius: float = 300.0
    """workspace radius, nm"""
    horizon: float = 30.0
    """destinations this many minutes ahead (or where the flight leaves layer, workspace, recording)"""
    min_lead: float = 1.0
    """leave out one of each pair whose recorded positions come within 5 nm in the first this many minutes
    (vertically separated in the air; 0: only pairs that overlap at the start)"""
    samples: int = 0
    """proposals per MPC step (0: MPCConfig's default)"""
    max_minutes: float = 0.0
    """closed-loop time cap of nftorch and MVP (0: MPCConfig's default)"""
    seed: int = 0
    """planner seed"""
    bluesky: bool = True
    """also fly BlueSky MVP when bluesky-simulator is installed"""
    map_time: str = ""
    """snapshot drawn in map.png: a time of day (12:00), an ISO time or a scenario name (default: the one
    whose straight baseline loses most separation)"""
    out: str = "experiments/results/real_traffic"
    """output directory"""
    quick: bool = False
    """tiny budget for the smoke test: two snapshots, 12 samples, horizon 3"""


# ------------------------------------------------------------------------------ trajectories
def planar_trajectory(x: np.ndarray, y: np.ndarray, heading_rad: np.ndarray, speed_kt: np.ndarray,
                      active: np.ndarray, radius_nm: float, dt: float) -> Trajectory:
    """A one-candidate :class:`Trajectory` (internal units) from ``(A, K+1)`` planar arrays."""
    states = np.stack((x / radius_nm, y / radius_nm, heading_rad, speed_kt / (60.0 * radius_nm)), -1)
    st = torch.from_numpy(states).unsqueeze(0)  # (1, A, K+1, 4)
    return Trajectory(states=st, inputs=torch.zeros(1, st.shape[1], st.shape[2] - 1, 2, dtype=st.dtype),
                      active=torch.from_numpy(active).unsqueeze(0),
                      goals=torch.zeros(1, st.shape[1], 1, 3, dtype=st.dtype), dt=dt,
                      steps_per_segment=max(1, st.shape[2] - 1), length_scale_nm=radius_nm)


def _freeze_after_arrival(x, y, dest, delta_nm):
    """``active`` (A, K+1): True until the first sample within ``delta_nm`` of the destination;
    positions held there afterwards (in place)."""
    d = np.hypot(x - dest[:, :1], y - dest[:, 1:])
    n = x.shape[1]
    arrival = np.where((d <= delta_nm).any(1), (d <= delta_nm).argmax(1), n)
    k = np.arange(n)[None, :]
    active = k < arrival[:, None]
    for i, a in enumerate(arrival):
        if a < n:
            x[i, a:], y[i, a:] = x[i, a], y[i, a]
    return active


def recorded_trajectory(snapshot, dt: float, delta_nm: float) -> Trajectory:
    """The recorded flights resampled every ``dt`` minutes (linear; headings unwrapped)."""
    sc = snapshot.scenario
    tracks = [snapshot.recorded[i] for i in sc.ids]
    end = max(t[-1, 0] for t in tracks)
    grid = np.arange(0.0, end + dt + 1e-9, dt)
    cols = []
    for t in tracks:
        h = np.unwrap(np.radians(t[:, 3]))
        cols.append([np.interp(grid, t[:, 0], t[:, c]) for c in (1, 2)] + [np.interp(grid, t[:, 0], h),
                                                                          np.interp(grid, t[:, 0], t[:, 4])])
    x, y, h, v = (np.array([c[j] for c in cols]) for j in range(4))
    dest = sc.destinations().numpy()[:, :2]
    active = _freeze_after_arrival(x, y, dest, delta_nm)
    return planar_trajectory(x, y, h, v, active, sc.workspace_radius_nm, dt)


def straight_trajectory(scenario, dt: float, delta_nm: float) -> Trajectory:
    """Each aircraft straight at its destination at its initial speed, unresolved."""
    start = scenario.initial_state().numpy()
    dest = scenario.destinations().numpy()[:, :2]
    vec = dest - start[:, :2]
    dist = np.hypot(vec[:, 0], vec[:, 1])
    speed_nm_min = start[:, 3] / 60.0
    end = float(np.max(np.maximum(dist - delta_nm, 0.0) / speed_nm_min))
    grid = np.arange(0.0, end + 2 * dt + 1e-9, dt)
    unit = np.where(dist[:, None] > 0, vec / np.maximum(dist[:, None], 1e-12), 0.0)
    s = np.minimum(speed_nm_min[:, None] * grid[None, :], dist[:, None])
    x = start[:, :1] + unit[:, :1] * s
    y = start[:, 1:2] + unit[:, 1:] * s
    heading = np.where(dist > 0, np.arctan2(vec[:, 1], vec[:, 0]), start[:, 2])[:, None] + 0.0 * grid[None, :]
    speed = np.repeat(start[:, 3:4], len(grid), 1)
    active = _freeze_after_arrival(x, y, dest, delta_nm)
    return planar_trajectory(x, y, heading, speed, active, scenario.workspace_radius_nm, dt)


def heading_rates_deg_min(traj: Trajectory, every_min: float = 0.1) -> tuple[float, float]:
    """``(max, mean)`` absolute heading rate (deg/min) of flying aircraft over ``every_min`` windows."""
    step = max(1, round(every_min / traj.dt))
    theta = traj.states[0, :, ::step, 2].double().numpy()
    act = traj.active[0, :, ::step].numpy()
    if theta.shape[1] < 2:
        return math.nan, math.nan
    turn = (np.diff(theta, axis=1) + math.pi) % (2.0 * math.pi) - math.pi  # wrapped or not, the turn between samples
    rate = np.abs(np.degrees(turn)) / (step * traj.dt)
    both = act[:, 1:] & act[:, :-1]
    return (float(rate[both].max()), float(rate[both].mean())) if both.any() else (math.nan, math.nan)


# ----------------------------------------------------------------------------------- the runs
def _bluesky_module():
    """nftorch's BlueSky interop (the package :mod:`nftorch.bsky`, formerly the module
    ``nftorch.bluesky``) if it offers a usable MVP run, else None."""
    import importlib

    for name in ("nftorch.bsky", "nftorch.bluesky"):
        try:
            nbs = importlib.import_module(name)
        except Exception:
            continue
        if hasattr(nbs, "run_bluesky") and hasattr(nbs, "bluesky_available"):
            return nbs if nbs.bluesky_available()[0] else None
    return None


def fly(snapshot, way: str, args: Args, cfg: MPCConfig, nbs) -> tuple[Trajectory, float]:
    """The trajectory of one way of flying a snapshot, and the wall time it took (s)."""
    sc = snapshot.scenario
    dt, delta = cfg.model.dt_min, cfg.model.arrival_radius_nm
    t0 = time.perf_counter()
    if way == "recorded":
        traj = recorded_trajectory(snapshot, dt, delta)
    elif way == "straight":
        traj = straight_trajectory(sc, dt, delta)
    elif way == "nftorch":
        traj = MPCPlanner(cfg).run(sc, progress=False).trajectory
    else:
        traj = nbs.run_bluesky(sc, "MVP", max_minutes=cfg.max_minutes).trajectory
    return traj, time.perf_counter() - t0


def measure(snapshot, traj: Trajectory, reference: dict[str, Any]) -> dict[str, Any]:
    """The row of one run: metrics against the recorded flight and the straight route."""
    sc = snapshot.scenario
    m = compute_metrics(traj, sc.ids, sc.radii(), sc.speed_limits_kt, sc.direct_distance_nm())
    arrival, path = m.arrival_time_min, m.path_length_nm
    done = [i for i in sc.ids if arrival[i] is not None]

    def mean_of(values):
        values = [v for v in values if v is not None and math.isfinite(v)]
        return statistics.fmean(values) if values else None

    row = {"aircraft": sc.n_aircraft, "los_pairs": m.los_count, "closest_nm": m.min_separation_nm,
           "arrived": len(done), "all_arrived": m.all_arrived,
           "envelope_violation": m.speed_violation_fraction,
           "arrival_time_min": arrival, "path_length_nm": path, "los_events": m.los_events}
    for ref in ("recorded", "straight"):
        if ref not in reference:
            continue
        r_arr, r_path = reference[ref]["arrival_time_min"], reference[ref]["path_length_nm"]
        both = [i for i in done if r_arr[i] is not None]
        row[f"delay_vs_{ref}_min"] = mean_of(arrival[i] - r_arr[i] for i in both)
        row[f"max_delay_vs_{ref}_min"] = max((arrival[i] - r_arr[i] for i in both), default=None)
        row[f"extra_path_vs_{ref}"] = mean_of(path[i] / r_path[i] - 1.0 for i in both if r_path[i] > 0.5)
    row["heading_rate_max_deg_min"], row["heading_rate_mean_deg_min"] = heading_rates_deg_min(traj)
    return row


# -------------------------------------------------------------------------------------- output
def summary_rows(results: list[dict], ways: tuple[str, ...]) -> list[list[Any]]:
    rows = []
    for way in ways:
        runs = [r["runs"][way] for r in results if way in r["runs"]]
        if not runs:
            continue

        def mean(key):
            vals = [x[key] for x in runs if x.get(key) is not None and math.isfinite(x[key])]
            return statistics.fmean(vals) if vals else None

        rows.append([way, len(runs), sum(x["los_pairs"] for x in runs),
                     sum(1 for x in runs if x["los_pairs"]), fmt(min(x["closest_nm"] for x in runs), ".2f"),
                     f"{sum(x['all_arrived'] for x in runs)}/{len(runs)}",
                     fmt(mean("delay_vs_recorded_min"), ".1f"), fmt(mean("delay_vs_straight_min"), ".1f"),
                     fmt(100 * (mean("extra_path_vs_recorded") or math.nan), ".1f"),
                     fmt(100 * (mean("extra_path_vs_straight") or math.nan), ".1f"),
                     fmt(100 * mean("envelope_violation"), ".2f"),
                     fmt(max((x["heading_rate_max_deg_min"] for x in runs), default=math.nan), ".0f"),
                     fmt(mean("heading_rate_mean_deg_min"), ".2f"), fmt(mean("wall_s"), ".1f")])
    return rows


SUMMARY_HEAD = ["way", "snapshots", "LoS pairs", "snapshots with LoS", "closest (nm)", "all arrived",
                "delay vs recorded (min)", "delay vs straight (min)", "extra path vs recorded (%)",
                "extra path vs straight (%)", "envelope violation (%)", "max heading rate (deg/min)",
                "mean heading rate (deg/min)", "wall (s)"]
DETAIL_HEAD = ["snapshot", "aircraft", "way", "LoS", "closest (nm)", "arrived", "delay vs rec (min)",
               "max delay vs rec", "delay vs straight", "extra path vs rec (%)", "extra vs straight (%)",
               "envelope (%)", "max hdg rate", "wall (s)"]


def detail_rows(results: list[dict]) -> list[list[Any]]:
    rows = []
    for r in results:
        for way, x in r["runs"].items():
            rows.append([r["time_utc"][11:16], x["aircraft"], way, x["los_pairs"], fmt(x["closest_nm"], ".2f"),
                         f"{x['arrived']}/{x['aircraft']}", fmt(x.get("delay_vs_recorded_min"), ".1f"),
                         fmt(x.get("max_delay_vs_recorded_min"), ".1f"), fmt(x.get("delay_vs_straight_min"), ".1f"),
                         fmt(100 * x["extra_path_vs_recorded"] if x.get("extra_path_vs_recorded") is not None else None, ".1f"),
                         fmt(100 * x["extra_path_vs_straight"] if x.get("extra_path_vs_straight") is not None else None, ".1f"),
                         fmt(100 * x["envelope_violation"], ".2f"), fmt(x["heading_rate_max_deg_min"], ".0f"),
                         fmt(x["wall_s"], ".1f")])
    return rows


def plot_map(snapshot, trajs: dict[str, Trajectory], path: Path) -> Path:
    sc = snapshot.scenario
    ways = [w for w in ("straight", "nftorch", "mvp") if w in trajs]
    rec = trajs["recorded"].positions_nm[0].numpy()
    # one extent for every panel (so they compare), and a figure shaped to it
    every = np.concatenate([rec.reshape(-1, 2)] + [trajs[w].positions_nm[0].numpy().reshape(-1, 2) for w in ways])
    pad = 10.0
    lo, hi = every.min(0) - pad, every.max(0) + pad
    width = 5.5
    height = min(2.0 * width, max(0.5 * width, width * (hi[1] - lo[1]) / (hi[0] - lo[0])))
    fig = Figure(figsize=(width * len(ways), height + 1.0), layout="constrained")
    colors = [f"C{k % 10}" for k in range(sc.n_aircraft)]
    for k, way in enumerate(ways):
        ax = fig.add_subplot(1, len(ways), k + 1)
        pos = trajs[way].positions_nm[0].numpy()
        act = trajs[way].active[0].numpy()
        for i, ac in enumerate(sc.aircraft):
            ax.plot(rec[i, :, 0], rec[i, :, 1], color=colors[i], lw=3.0, alpha=0.25)
            flying = act[i] | np.roll(act[i], 1)
            ax.plot(pos[i, flying, 0], pos[i, flying, 1], color=colors[i], lw=1.0)
            ax.plot(ac.x_nm, ac.y_nm, "o", color=colors[i], ms=4)
            ax.plot(ac.dest_x_nm, ac.dest_y_nm, "x", color=colors[i], ms=6)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x (nm, east)")
        ax.set_ylabel("y (nm, north)")
        ax.set_title(f"{way} (thin) vs recorded (wide)")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{sc.name}: {sc.n_aircraft} aircraft, o start, x destination")
    return savefig_atomic(fig, path)


def plot_snapshots(results: list[dict], ways: tuple[str, ...], path: Path) -> Path:
    fig = Figure(figsize=(12, 4))
    labels = [r["time_utc"][11:16] for r in results]
    xs = np.arange(len(results))
    width = 0.8 / len(ways)
    for k, (key, title) in enumerate((("los_pairs", "losses of separation (pairs)"),
                                      ("delay_vs_recorded_min", "mean delay vs recorded (min)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        for j, way in enumerate(ways):
            vals = [r["runs"].get(way, {}).get(key) for r in results]
            ax.bar(xs + j * width, [v if v is not None else np.nan for v in vals], width, label=way)
        ax.set_xticks(xs + 0.4 - width / 2, labels, rotation=60, fontsize=7)
        ax.set_title(title)
        ax.grid(alpha=0.3, axis="y")
        if k == 0:
            ax.legend(fontsize=8)
    fig.suptitle("per snapshot (UTC)")
    return savefig_atomic(fig, path)


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def map_snapshot(snaps: list, spec: str):
    """The snapshot of ``snaps`` that ``--map-time`` ``spec`` names: its scenario name, the start of its
    ISO time (``2018-08-01T12``), or its UTC time of day (``12:00``); ConfigError naming the choices if none."""
    for s in snaps:
        iso = s.time.isoformat()
        if s.scenario.name == spec or iso.startswith(spec) or iso[11:].startswith(spec):
            return s
    from nftorch.errors import ConfigError

    raise ConfigError(f"--map-time {spec!r} names none of the snapshots: "
                      + ", ".join(s.time.strftime("%H:%M") for s in snaps)
                      + " (a time of day, an ISO time or a scenario name)")


def main(argv=None) -> int:
    args = parse_args(Args, argv)
    from nftorch.adsb._deps import require

    require("pandas", "pyproj", why="experiments/real_traffic.py")
    from nftorch.adsb.importer import snapshots
    from nftorch.adsb.read import load_state_vectors
    from nftorch.adsb.snapshot import ADSBWarning

    if args.quick:
        args = replace(args, at=args.at if args.at != "all" else "2018-08-01T10:00/2018-08-01T11:00/1h",
                       samples=args.samples or 12, max_minutes=args.max_minutes or 60.0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = MPCConfig(seed=args.seed)
    if args.samples:
        cfg = cfg.with_options(samples=args.samples)
    if args.max_minutes:
        cfg = replace(cfg, max_minutes=args.max_minutes)
    if args.quick:
        cfg = replace(cfg, horizon=3)
    nbs = _bluesky_module() if args.bluesky else None
    ways = tuple(w for w in WAYS if w != "mvp" or nbs is not None)
    print(f"ways: {', '.join(ways)}" + ("" if nbs else " (BlueSky MVP skipped: bluesky-simulator not installed)"))

    vectors = load_state_vectors(args.source)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ADSBWarning)
        snaps = snapshots(vectors, args.at, layer=(args.layer_lo, args.layer_hi), radius_nm=args.radius,
                          horizon_min=args.horizon, min_lead_min=args.min_lead)
    notes = [" ".join(str(w.message).split()) for w in caught if issubclass(w.category, ADSBWarning)]
    print(f"{len(snaps)} snapshots of {vectors.source}: " + ", ".join(str(s.scenario.n_aircraft) for s in snaps)
          + " aircraft")

    mapped = map_snapshot(snaps, args.map_time) if args.map_time else None  # checked before anything is flown

    results, trajs_of = [], {}
    for snap in snaps:
        trajs, runs, reference = {}, {}, {}
        for way in ways:
            traj, wall = fly(snap, way, args, cfg, nbs)
            trajs[way] = traj
            row = measure(snap, traj, reference)
            row["wall_s"] = wall
            runs[way] = row
            if way in ("recorded", "straight"):
                reference[way] = row
            print(f"  {snap.scenario.name} {way:9s} LoS {row['los_pairs']:2d} closest {row['closest_nm']:6.2f} nm "
                  f"arrived {row['arrived']}/{row['aircraft']} delay vs recorded "
                  f"{fmt(row.get('delay_vs_recorded_min'), '.1f')} min  ({wall:.1f} s)", flush=True)
        trajs_of[snap.scenario.name] = trajs
        results.append({"scenario": snap.scenario.name, "time_utc": snap.time.isoformat(),
                        "aircraft": snap.scenario.n_aircraft, "dropped": list(snap.dropped),
                        "speed_limits_kt": list(snap.scenario.speed_limits_kt),
                        "destination_reasons": {f.id: f.destination_reason for f in snap.flights},
                        "runs": runs})

    if mapped is not None:
        chosen = mapped
    else:
        chosen = max(snaps, key=lambda s: (next(r for r in results if r["scenario"] == s.scenario.name)
                                           ["runs"]["straight"]["los_pairs"], s.scenario.n_aircraft))
    plot_map(chosen, trajs_of[chosen.scenario.name], out / "map.png")
    plot_snapshots(results, ways, out / "snapshots.png")

    commit = git_commit()
    lines = [f"# Real traffic: {vectors.source}", "",
             f"Snapshots {args.at} in FL{args.layer_lo}-FL{args.layer_hi}, workspace {args.radius:g} nm, "
             f"destinations {args.horizon:g} min ahead, pairs within 5 nm in the first {args.min_lead:g} min of the "
             f"recording left out; planner `MPCConfig` "
             f"(samples {cfg.search.samples}, horizon {cfg.horizon} x {cfg.sampling_time_min:g} min, max {cfg.max_minutes:g} min, "
             f"seed {cfg.seed}); nftorch commit {commit}" + (" (quick budget)" if args.quick else "") + ".",
             "", "## Summary (over snapshots)", "", markdown_table(SUMMARY_HEAD, summary_rows(results, ways)), "",
             "Delays and extra paths are means over the aircraft that arrived in both runs; LoS = pairs closer "
             "than 5 nm (in the recording: vertically separated aircraft flattened into one layer).", "",
             "## Per snapshot", "", markdown_table(DETAIL_HEAD, detail_rows(results)), "",
             "## Aircraft left out of the snapshots", ""] + [f"- {n}" for n in notes or ["none"]] + [""]
    atomic_write_text(out / "table.md", "\n".join(lines))
    write_result_json(out / "results.json", {"args": asdict(args), "planner": cfg.to_dict(), "commit": commit,
                                             "ways": list(ways), "map_snapshot": chosen.scenario.name,
                                             "warnings": notes, "snapshots": results})
    print(f"wrote {out / 'table.md'}, results.json, map.png ({chosen.scenario.name}), snapshots.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
