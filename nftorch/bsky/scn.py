"""BlueSky stack commands of a scenario and the ``.scn`` export (``nftorch export-scn``).

The file writes the commands of :func:`aircraft_commands` and :func:`conflict_commands` with timestamps
(``ASAS CSTATEBASED``; an aircraft with ``enter_min > 0`` under ``enter_min * 60`` s, a non-cooperative
one with ``RESOOFF``, and one with a recorded track along it as waypoints with speeds), plus,
optionally, nftorch's executed trajectory as waypoints with speeds; its comments explain the
performance-model trap, which a ``.scn`` cannot avoid (:mod:`nftorch.bsky`)."""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from .mapping import BlueSkyMapping, mapping_error_bounds, math_to_compass_deg, tas_to_cas_kt
from .worker import BLUESKY_DIST, BLUESKY_VERSION

#: nftorch's vehicle substep (minutes; ``simulate``'s and the MPC loop's ``dt``): an aircraft with
#: ``enter_min`` is in the air from substep ``round(enter_min / dt)`` on (docs/model.md, "Entries over time")
ENTRY_DT_MIN = 0.1
#: minutes between the waypoints of a recorded track flown in BlueSky (:func:`track_waypoints`): the
#: export's default for an executed trajectory (``--waypoint-every``), not every sample of a 10 s
#: recording (1.3 nm apart at 450 kt)
TRACK_WAYPOINT_EVERY_MIN = 0.5


_ID_OK = set("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789")


def bluesky_callsign(ac_id: str) -> str:
    """The BlueSky callsign of an aircraft id: BlueSky upper-cases callsigns and splits
    arguments at spaces and commas, so an id must be letters and digits only."""
    from ..errors import ConfigError

    cs = ac_id.upper()
    if not cs or not set(cs) <= _ID_OK or len(cs) > 16:
        raise ConfigError(f"aircraft id {ac_id!r:.40} cannot be a BlueSky callsign "
                          "(letters and digits only, at most 16)")
    return cs


def _num(v: float, decimals: int) -> str:
    s = f"{v:.{decimals}f}"
    return "0" if float(s) == 0.0 else s.rstrip("0").rstrip(".") if "." in s else s


def _route_commands(cs: str, a: Any, mapping: BlueSkyMapping, waypoints: Sequence | None) -> list[str]:
    """Aircraft ``a``'s route: one ``ADDWPT`` at its destination or, with ``waypoints`` (``[(t_min, x_nm,
    y_nm, leg_tas_kt), ...]``, :func:`trajectory_waypoints`), ``SPD`` of the first leg, a waypoint at each
    with the speed (CAS) of the leg after it (BlueSky flies a waypoint's speed on the leg after it), the
    destination unless the last waypoint is at it, and ``VNAV ON``."""
    fl = f"FL{mapping.flight_level}"
    dlat, dlon = mapping.to_latlon(a.dest_x_nm, a.dest_y_nm)
    dest = f"ADDWPT {cs} {_num(dlat, 8)} {_num(dlon, 8)} {fl}"
    if waypoints is None:
        return [dest]
    cas = [tas_to_cas_kt(p[3], mapping.altitude_ft) for p in waypoints]
    lines = [f"SPD {cs} {_num(cas[0], 2)}"]
    for k, (_, x, y, _) in enumerate(waypoints):
        lat, lon = mapping.to_latlon(x, y)
        spd = cas[k + 1] if k + 1 < len(waypoints) else cas[k]
        lines.append(f"ADDWPT {cs} {_num(lat, 8)} {_num(lon, 8)} {fl} {_num(spd, 2)}")
    if math.hypot(waypoints[-1][1] - a.dest_x_nm, waypoints[-1][2] - a.dest_y_nm) > 1e-6:
        lines.append(dest)
    return lines + [f"VNAV {cs} ON"]


def aircraft_command_groups(scenario: Any, mapping: BlueSkyMapping | None = None,
                            waypoints: dict[str, Sequence] | None = None,
                            track_every_min: float = TRACK_WAYPOINT_EVERY_MIN) -> list[list[str]]:
    """Each aircraft's commands, in scenario order: ``CRE`` + its route (+ ``ZONER`` if radii differ,
    + ``RESOOFF`` for a non-cooperative aircraft: it does not resolve, the others resolve against it).

    The route (:func:`_route_commands`): the aircraft's ``waypoints`` if given (an executed trajectory's,
    :func:`trajectory_waypoints`), else, for a non-cooperative aircraft with a recorded ``track``, the
    track as waypoints every ``track_every_min`` with the speeds that keep its timing
    (:func:`track_waypoints`), else one waypoint at its destination."""
    mapping = mapping or BlueSkyMapping()
    callsigns = [bluesky_callsign(a.id) for a in scenario.aircraft]
    from ..errors import ConfigError

    if len(set(callsigns)) != len(callsigns):
        raise ConfigError("aircraft ids must stay distinct once upper-cased for BlueSky")
    fl = f"FL{mapping.flight_level}"
    radii = {a.radius_nm for a in scenario.aircraft}
    waypoints = waypoints or {}
    groups = []
    for cs, a in zip(callsigns, scenario.aircraft):
        lat, lon = mapping.to_latlon(a.x_nm, a.y_nm)
        cas = tas_to_cas_kt(a.speed_kt, mapping.altitude_ft)
        lines = [f"CRE {cs} {mapping.actype} {_num(lat, 8)} {_num(lon, 8)} "
                 f"{_num(math_to_compass_deg(a.heading_deg), 6)} {fl} {_num(cas, 4)}"]
        if len(radii) > 1:
            lines.append(f"ZONER {_num(2.0 * a.radius_nm, 6)} {cs}")
        route = waypoints.get(a.id)
        if route is None and a.track is not None:
            route = track_waypoints(a, track_every_min)
        lines += _route_commands(cs, a, mapping, route)
        if not a.cooperative:
            lines.append(f"RESOOFF {cs}")
        groups.append(lines)
    return groups


def aircraft_commands(scenario: Any, mapping: BlueSkyMapping | None = None) -> list[str]:
    """The commands of :func:`aircraft_command_groups`, every aircraft's in scenario order (all at
    t = 0: :func:`entry_steps` and the ``.scn`` export's time stamps create them at their entries)."""
    return [c for g in aircraft_command_groups(scenario, mapping) for c in g]


def entry_time_s(enter_min: float, entry_dt_min: float = ENTRY_DT_MIN) -> float:
    """When an aircraft entering at ``enter_min`` is in the air in nftorch: at substep
    ``round(enter_min / dt)`` of the ``dt = entry_dt_min`` vehicle substep (seconds)."""
    return round(enter_min / entry_dt_min) * entry_dt_min * 60.0


def entry_steps(scenario: Any, simdt_s: float, entry_dt_min: float = ENTRY_DT_MIN) -> list[int]:
    """The simulator step (of ``simdt_s``) each aircraft is created at: the first whose time reaches its
    nftorch entry time :func:`entry_time_s` (0 for an aircraft in the air from the start)."""
    return [max(0, math.ceil(entry_time_s(a.enter_min, entry_dt_min) / simdt_s - 1e-6)) for a in scenario.aircraft]


def conflict_commands(scenario: Any, resolution: str = "MVP", dtlook_s: float = 300.0,
                      rfach: float = 1.05, detection: str = "STATEBASED") -> list[str]:
    """Conflict detection and resolution commands: zone, look-ahead, methods."""
    from ..errors import ConfigError

    resolution = resolution.upper()
    if resolution not in ("MVP", "OFF"):
        raise ConfigError(f"resolution must be MVP or OFF, got {resolution!r}")
    r = max(a.radius_nm for a in scenario.aircraft)
    # methods first: ZONER/DTLOOK/RFACH set the *selected* implementation's values, and selecting
    # another one afterwards (ASAS STATEBASED) brings back the settings-file defaults silently
    return [f"ASAS {detection}", f"RESO {resolution}", f"ZONER {_num(2.0 * r, 6)}", "ZONEDH 1000",
            f"DTLOOK {_num(dtlook_s, 3)}", f"RFACH {_num(rfach, 4)}"]


# ------------------------------------------------------------------------------ .scn export
def _timestamp(t_s: float) -> str:
    h, rem = divmod(round(max(0.0, t_s), 2), 3600.0)
    m, s = divmod(rem, 60.0)
    return f"{int(h):02d}:{int(m):02d}:{s:05.2f}"


def _waypoints_along(rows: Any, every_min: float) -> list[tuple[float, float, float, float]]:
    """``[(t_min, x_nm, y_nm, leg_tas_kt), ...]`` along ``rows`` ``(n, 5)`` ``[t, x, y, heading, speed]``:
    at the first row at or after ``t0 + every_min, t0 + 2 every_min, ...`` and at the last row, with the
    speed of the leg from the previous waypoint (or the first row): flown distance over time."""
    import numpy as np

    t = rows[:, 0]
    marks = list(np.arange(t[0] + every_min, t[-1] - 1e-9, every_min)) + [t[-1]]
    wps, prev = [], 0
    for tm in marks:
        k = int(np.searchsorted(t, tm - 1e-9))
        k = min(k, len(t) - 1)
        sel = np.flatnonzero((t >= t[prev] - 1e-9) & (t <= t[k] + 1e-9))
        if t[k] - t[prev] > 1e-9:  # flown distance / time: the speed that keeps the timing
            dist = np.hypot(np.diff(rows[sel, 1]), np.diff(rows[sel, 2])).sum()
            speed = 60.0 * dist / (t[k] - t[prev])
        else:
            speed = float(rows[k, 4])
        wps.append((float(t[k]), float(rows[k, 1]), float(rows[k, 2]), float(speed)))
        prev = k
    return wps


def trajectory_waypoints(tracks: dict, scenario: Any, every_min: float = 0.5) -> dict[str, list]:
    """Waypoints along an executed trajectory, from :func:`nftorch.io.read_trajectory_csv` rows.

    For each aircraft: ``[(t_min, x_nm, y_nm, leg_tas_kt), ...]`` at ``t = every_min, 2
    every_min, ...`` and at its last row (its arrival), where ``leg_tas_kt`` is the speed of the
    leg from the waypoint's predecessor (or the start) to it: flown distance over time (BlueSky
    flies a waypoint's speed on the leg *after* it, so the export shifts it by one)."""
    from ..errors import ConfigError

    out: dict[str, list] = {}
    for a in scenario.aircraft:
        rows = tracks.get(a.id)
        if rows is None or len(rows) < 2:
            raise ConfigError(f"trajectory has no rows for aircraft {a.id!r}")
        out[a.id] = _waypoints_along(rows, every_min)
    return out


def track_waypoints(aircraft: Any, every_min: float = TRACK_WAYPOINT_EVERY_MIN) -> list[tuple]:
    """Waypoints along a non-cooperative aircraft's recorded ``track``, as :func:`trajectory_waypoints`
    along an executed trajectory: from its start at ``enter_min`` (where the track is replayed from,
    :func:`nftorch.simulation.scenario_tracks`) through the samples, a waypoint every ``every_min`` and
    one at the track's last sample (its destination), each with the speed of the leg before it (the
    track's length over its time: flown at it, the aircraft keeps the recording's timing)."""
    import numpy as np

    pts = np.array(aircraft.track, dtype=np.float64)
    if pts.shape[1] == 3:  # positions only: heading and speed matter only for a leg of no duration
        pts = np.column_stack((pts, np.full(len(pts), aircraft.heading_deg), np.full(len(pts), aircraft.speed_kt)))
    if pts[0, 0] > aircraft.enter_min:
        start = [aircraft.enter_min, aircraft.x_nm, aircraft.y_nm, aircraft.heading_deg, aircraft.speed_kt]
        pts = np.vstack((start, pts))
    if len(pts) == 1:  # one sample at the entry: the destination, reached at once
        pts = np.vstack((pts, pts + np.eye(1, 5)))
    return _waypoints_along(pts, every_min)


def scn_text(scenario: Any, mapping: BlueSkyMapping | None = None, *, resolution: str = "MVP",
             trajectory_csv: str | os.PathLike | None = None, waypoint_every_min: float = 0.5,
             dtlook_s: float = 300.0, rfach: float = 1.05, detection: str = "CSTATEBASED") -> str:
    """The text of a BlueSky ``.scn`` file for ``scenario`` (see :func:`export_scn`)."""
    mapping = mapping or BlueSkyMapping()
    lo_kt, hi_kt = scenario.speed_limits_kt
    ratio_lo, ratio_hi = mapping_error_bounds(scenario.workspace_radius_nm, mapping.deg_per_nm)
    head = [
        f"# BlueSky scenario exported by nftorch from {scenario.name!r} "
        f"({scenario.n_aircraft} aircraft) for {BLUESKY_DIST} {BLUESKY_VERSION}.",
        f"# Mapping: lat = y_nm * {mapping.deg_per_nm:.10g}, lon = x_nm * {mapping.deg_per_nm:.10g} "
        "(1 nm = one arc-minute around (0, 0));",
        f"#   BlueSky distance / planar distance in [{ratio_lo:.5f}, {ratio_hi:.6f}] within the workspace.",
        "# Headings: compass = (90 - mathematical) mod 360. Speeds: the scenario's speed as TAS at "
        f"FL{mapping.flight_level}, given to CRE as CAS (ISA).",
        "# Protected zone r_i + r_j (ZONER = 2 r); arrival: nftorch counts an aircraft as arrived "
        f"within {mapping.arrival_radius_nm:g} nm of its destination (BlueSky does not delete it).",
        "# Conflict detection: ASAS CSTATEBASED (compiled, correct). With the shipped settings",
        "#   (prefer_compiled = True) ASAS STATEBASED / ASAS ON is one-sided in 1.1.1: the compiled",
        "#   kwikqdrdist_matrix, given the same arrays twice, gives pair (j, i) the bearing of (i, j).",
        f"# Speed envelope [{lo_kt:g}, {hi_kt:g}] kt TAS: BlueSky's OpenAP model caps MVP's speeds with "
        "CAS limits (and the A321's MMO),",
        "#   which leaves it; PERF OFF recurses at the next CRE in 1.1.1. nftorch's runs use performance",
        "#   models of their own (ENVELOPE, or OpenAP with its limits as TAS: see nftorch/bsky).",
    ]
    setup = conflict_commands(scenario, resolution, dtlook_s, rfach, detection)
    if trajectory_csv is None:
        groups = aircraft_command_groups(scenario, mapping)
        head.append("# Route: one waypoint at each destination.")
    else:
        from ..io import read_trajectory_csv

        wps = trajectory_waypoints(read_trajectory_csv(trajectory_csv), scenario, waypoint_every_min)
        groups = aircraft_command_groups(scenario, mapping, wps)
        head.append(f"# Route: nftorch's executed trajectory ({Path(trajectory_csv).name}): a waypoint every "
                    f"{waypoint_every_min:g} min with the speed (CAS) of the leg after it, then the destination.")
    if scenario.has_entries:
        head += ["# Entries: an aircraft with enter_min > 0 is created at its time stamp, enter_min * 60 s "
                 "(BlueSky creates it at the first",
                 f"#   simulator step that reaches it; nftorch puts it in the air at substep round(enter_min / "
                 f"{ENTRY_DT_MIN:g} min))."]
    if not all(a.cooperative for a in scenario.aircraft):
        head.append("# Non-cooperative aircraft (cooperative: false): RESOOFF, they fly their route and do not "
                    "resolve; the others resolve against them.")
    if trajectory_csv is None and any(a.track is not None for a in scenario.aircraft):
        head.append(f"# Recorded tracks: a non-cooperative aircraft with one flies it as waypoints every "
                    f"{TRACK_WAYPOINT_EVERY_MIN:g} min with the speed (CAS) of the leg after it.")
    at0 = [c for g, a in zip(groups, scenario.aircraft) if a.enter_min <= 0.0 for c in g]
    body = [f"{_timestamp(0.0)}>{c}" for c in setup + at0]
    later = sorted(((a.enter_min, i) for i, a in enumerate(scenario.aircraft) if a.enter_min > 0.0))
    body += [f"{_timestamp(60.0 * t)}>{c}" for t, i in later for c in groups[i]]
    return "\n".join(head + body + [f"{_timestamp(0.0)}>OP", ""])


def export_scn(scenario: Any, path: str | os.PathLike, trajectory_csv: str | os.PathLike | None = None, *,
               mapping: BlueSkyMapping | None = None, resolution: str = "MVP",
               waypoint_every_min: float = 0.5, dtlook_s: float = 300.0, rfach: float = 1.05) -> Path:
    """Write ``scenario`` (a Scenario, built-in name or file) as a BlueSky ``.scn`` file, atomically.

    Every aircraft is created at one flight level with its TAS, at t = 0 or, with ``enter_min > 0``,
    under the time stamp ``enter_min * 60`` s (``HH:MM:SS.ss>``; a non-cooperative one gets ``RESOOFF``),
    and flies to its destination by a waypoint or, with ``trajectory_csv`` (a run's ``trajectory.csv``), along
    nftorch's executed trajectory as waypoints every ``waypoint_every_min`` with speeds.
    ``resolution`` is ``MVP`` or ``OFF`` (``RESO OFF`` replays the trajectory without BlueSky's
    own resolution; detection stays on, so BlueSky still reports conflicts). Returns the path.
    """
    from ..io import atomic_write_text
    from ..scenario import resolve_scenario

    scenario = resolve_scenario(scenario)
    text = scn_text(scenario, mapping, resolution=resolution, trajectory_csv=trajectory_csv,
                    waypoint_every_min=waypoint_every_min, dtlook_s=dtlook_s, rfach=rfach)
    return atomic_write_text(Path(path), text)


def add_export_arguments(p) -> None:
    """Add the ``export-scn`` arguments to an ``argparse`` parser (for ``nftorch export-scn``)."""
    p.add_argument("scenario", help="built-in name (paper3, paper6, ring-N, random-N-sSEED) or scenario JSON file")
    p.add_argument("-o", "--out", required=True, help="output .scn path")
    p.add_argument("--trajectory", default=None, metavar="CSV",
                   help="a run's trajectory.csv: fly nftorch's executed trajectory as waypoints")
    p.add_argument("--waypoint-every", type=float, default=0.5, metavar="MIN",
                   help="minutes between trajectory waypoints (default 0.5: BlueSky then keeps nftorch's "
                        "separation; 3, the MPC segment, cuts corners)")
    p.add_argument("--reso", choices=("MVP", "OFF"), default=None,
                   help="BlueSky resolution in the file (default MVP, or OFF with --trajectory)")
    p.add_argument("--flight-level", type=int, default=330, help="flight level of every aircraft (default 330)")
    p.add_argument("--actype", default="A321", help="ICAO aircraft type (default A321)")
    p.add_argument("--dtlook", type=float, default=300.0, metavar="S", help="conflict look-ahead, s (default 300)")


def build_export_parser():
    import argparse

    p = argparse.ArgumentParser(prog="nftorch export-scn",
                                description="Write a scenario (and optionally nftorch's executed trajectory) "
                                            "as a BlueSky .scn file.")
    add_export_arguments(p)
    return p


def run_export_scn(args) -> int:
    """Run ``export-scn`` on parsed ``args``: prints the path, returns 0. Bad input raises an
    :class:`~nftorch.errors.NFTorchError`, unwritable files an ``OSError`` (as ``nftorch.cli`` expects)."""
    from ..errors import ConfigError

    if not (args.waypoint_every > 0 and math.isfinite(args.waypoint_every)):
        raise ConfigError(f"--waypoint-every must be a positive number of minutes, got {args.waypoint_every}")
    if not (args.dtlook > 0 and math.isfinite(args.dtlook)):
        raise ConfigError(f"--dtlook must be a positive number of seconds, got {args.dtlook}")
    if args.trajectory is not None and not Path(args.trajectory).is_file():
        raise ConfigError(f"--trajectory {args.trajectory}: no such file")
    reso = args.reso or ("OFF" if args.trajectory else "MVP")
    mapping = BlueSkyMapping(flight_level=args.flight_level, actype=args.actype)
    path = export_scn(args.scenario, args.out, args.trajectory, mapping=mapping, resolution=reso,
                      waypoint_every_min=args.waypoint_every, dtlook_s=args.dtlook)
    print(path)
    return 0


def export_scn_main(argv: Sequence[str] | None = None) -> int:
    """``nftorch export-scn`` as a function: returns the exit status (0; 2 bad input, 1 an
    operating-system error), errors as one line on stderr."""
    from ..errors import NFTorchError

    args = build_export_parser().parse_args(argv)
    try:
        return run_export_scn(args)
    except NFTorchError as e:
        print(f"nftorch export-scn: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"nftorch export-scn: error: {e}", file=sys.stderr)
        return 1
