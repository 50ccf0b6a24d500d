"""BlueSky (bluesky-simulator 1.1.1) interop: the planar -> BlueSky mapping, ``.scn`` export, and
a headless BlueSky run of a scenario in a subprocess.

Importing this module needs neither BlueSky nor its dependencies; only :func:`run_bluesky` does,
and it runs BlueSky in a child process (BlueSky keeps global state, and may live in another
virtual environment: ``python=...``). Install it with ``pip install -e ".[bluesky]"``.

The mapping (:class:`BlueSkyMapping`), used both by the run and by the export:

* position: ``lat = y_nm * deg_per_nm``, ``lon = x_nm * deg_per_nm`` around (0, 0) with
  ``deg_per_nm = 1/60`` (1 nm = one arc-minute). BlueSky flies on a sphere of radius 6371 km, on
  which one arc-minute is 1.000674 nm, and a degree of longitude shrinks with ``cos(lat)``. So a
  BlueSky distance is the planar one times a factor in ``[0.99686, 1.000674]`` for
  ``|y| <= 300 nm`` (``[0.99898, 1.000674]`` within 200 nm, where the built-ins fly): an error of
  at most 0.31 % (0.10 %), i.e. 0.016 nm (0.005 nm) on a 5 nm separation, and BlueSky's 454 kt
  covers 0.07 % fewer planar nm per hour. :func:`mapping_error_bounds` gives the numbers for any
  workspace. Positions read back from BlueSky are mapped with the exact inverse, and every metric
  is computed in the planar frame by :func:`nftorch.metrics.compute_metrics`, as for nftorch's
  own runs.
* heading: compass (clockwise from north) ``= (90 - mathematical) mod 360``.
* altitude and speed: every aircraft at one flight level (FL330), with the scenario's speed as
  true airspeed: ``CRE`` takes a calibrated airspeed, computed with BlueSky's own ISA formulas
  (:func:`tas_to_cas_kt`); the run reads BlueSky's TAS back and refuses to go on if it differs.
* route: each aircraft to its destination by one waypoint at the same flight level
  (``ADDWPT acid lat lon FL330``; ``DEST`` is not used: it adds a waypoint at altitude 0, which
  makes VNAV descend).
* protected zone: BlueSky compares a pair's distance with ``max(rpz_i, rpz_j)``; with
  ``rpz_i = 2 r_i`` that is exactly ``r_i + r_j`` when radii are equal (all built-ins) and a
  conservative (larger) zone otherwise.
* arrival: as in nftorch, an aircraft within ``Delta = 2 nm`` (planar) of its destination has
  arrived and leaves: the run deletes it from BlueSky at that step.

Traps of bluesky-simulator 1.1.1 and what :func:`run_bluesky` does about them
(:data:`FAIR_SETTINGS`):

* the compiled geo functions (``prefer_compiled = True`` in the shipped settings): given the same
  arrays for both position sets, as ``StateBased.detect`` passes them (ownship = intruder =
  traffic), the compiled ``kwikqdrdist_matrix`` mirrors the bearing like the distance, so pair
  (j, i) gets the bearing of (i, j) and conflict detection is one-sided (ring-8 under MVP: 5
  losses of separation, down to 0.07 nm). The run writes its own settings file with
  ``prefer_compiled = False`` (the Python geo functions are right), selects ``ASAS STATEBASED``,
  and checks the bearings of the functions in use before flying. (The compiled detector
  ``CSTATEBASED`` is right even with the compiled geo functions: the ``.scn`` export uses it.)
* the OpenAP performance model: MVP caps the ground speed it commands with the model's
  ``vmin``/``vmax``, which OpenAP holds as CAS (A321 in cruise: 136-323 kt), so every MVP speed
  command at FL330 is at most 323 kt TAS, below the [366, 540] kt envelope (ring-8: 13 % of the
  samples outside). ``PERF OFF`` breaks: before any aircraft exists it selects the bare
  ``PerfBase``, and the next ``CRE`` recurses without end (RecursionError); with aircraft it
  fails on an AttributeError. The run selects a performance model of its own, ``ENVELOPE``: a
  ``PerfBase`` whose ``vmin``/``vmax`` are the scenario's TAS envelope, enforced by MVP's cap and
  by the commanded-speed limiter (nothing else is limited; BlueSky's default acceleration 2 m/s^2
  and bank 25 deg).
* ``ZONER``, ``DTLOOK`` and ``RFACH`` set values of the *selected* detection/resolution
  implementation: selecting one afterwards (``ASAS STATEBASED``) silently brings back the
  settings-file defaults. The commands select the methods first, and the run checks the zone and
  look-ahead in force.

The ``.scn`` export (:func:`export_scn`) writes the same commands with timestamps (``ASAS
CSTATEBASED``), plus, optionally, nftorch's executed trajectory as waypoints with speeds; its
comments explain the performance-model trap, which a ``.scn`` cannot avoid.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

#: BlueSky's constants (bluesky.tools.aero), repeated so the mapping needs no BlueSky
KTS_MS = 0.514444  # BlueSky's m/s per knot
FT_M = 0.3048
NM_M = 1852.0
R_EARTH_M = 6371000.0
_P0, _RHO0, _R_AIR = 101325.0, 1.225, 287.05287
_T0, _TSTRAT = 288.15, 216.65

BLUESKY_DIST = "bluesky-simulator"
BLUESKY_VERSION = "1.1.1"

#: BlueSky settings of a fair run (written to the run's own settings.cfg) and why
FAIR_SETTINGS: dict[str, Any] = {
    "prefer_compiled": False,  # the compiled kwikqdrdist_matrix has the bearing bug
    "performance_model": "openap",  # loaded, then replaced by ENVELOPE before any aircraft exists
    "simdt": 0.5,  # s (shipped 0.05: 10x slower; tracks within 0.6 nm, min separation within 0.4 nm)
    "asas_dt": 1.0,  # s, conflict detection/resolution interval (shipped default)
    "asas_dtlookahead": 300.0,  # s, look-ahead (shipped default; DTLOOK)
    "asas_pzh": 1000.0,  # ft, vertical half-height (all aircraft at one level)
    "asas_marh": 1.05,  # MVP resolves to 1.05 x the protected zone (shipped default; RFACH)
    "asas_marv": 1.05,
    "performance_dt": 1.0,
    "fms_dt": 1.0,
    "enabled_plugins": [],  # no AREA/DATAFEED: a bare simulator
}


# --------------------------------------------------------------------------------- mapping
@dataclass(frozen=True)
class BlueSkyMapping:
    """How a planar scenario becomes BlueSky traffic.

    Attributes:
        deg_per_nm: degrees of latitude/longitude per planar nm (1/60: 1 nm = one arc-minute).
        flight_level: the one flight level of every aircraft (hundreds of ft).
        actype: the ICAO aircraft type given to ``CRE`` (the paper's A321).
        arrival_radius_nm: ``Delta``, as nftorch's ``ModelConfig.arrival_radius_nm``.
    """

    deg_per_nm: float = 1.0 / 60.0
    flight_level: int = 330
    actype: str = "A321"
    arrival_radius_nm: float = 2.0

    def __post_init__(self) -> None:
        from .errors import ConfigError

        if not (isinstance(self.deg_per_nm, (int, float)) and 0 < self.deg_per_nm <= 1.0):
            raise ConfigError(f"deg_per_nm must be in (0, 1], got {self.deg_per_nm!r}")
        if isinstance(self.flight_level, bool) or not isinstance(self.flight_level, int) \
                or not 10 <= self.flight_level <= 600:
            raise ConfigError(f"flight_level must be an integer in [10, 600], got {self.flight_level!r}")
        if not (isinstance(self.actype, str) and self.actype.isalnum() and len(self.actype) <= 8):
            raise ConfigError(f"actype must be a short alphanumeric ICAO type, got {self.actype!r}")
        if not (isinstance(self.arrival_radius_nm, (int, float)) and 0 < self.arrival_radius_nm < 100):
            raise ConfigError(f"arrival_radius_nm must be in (0, 100), got {self.arrival_radius_nm!r}")

    @property
    def altitude_ft(self) -> float:
        return 100.0 * self.flight_level

    @property
    def altitude_m(self) -> float:
        return self.altitude_ft * FT_M

    def to_latlon(self, x_nm: Any, y_nm: Any) -> tuple[Any, Any]:
        """Planar ``(x, y)`` nm -> ``(lat, lon)`` degrees (scalars or numpy arrays)."""
        return y_nm * self.deg_per_nm, x_nm * self.deg_per_nm

    def to_planar(self, lat: Any, lon: Any) -> tuple[Any, Any]:
        """``(lat, lon)`` degrees -> planar ``(x, y)`` nm: the exact inverse of :meth:`to_latlon`."""
        return lon / self.deg_per_nm, lat / self.deg_per_nm

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def math_to_compass_deg(heading_deg: float) -> float:
    """Mathematical heading (counter-clockwise from east) -> compass heading (clockwise from
    north), in [0, 360)."""
    h = (90.0 - float(heading_deg)) % 360.0
    return 0.0 if h >= 360.0 or h == 0.0 else h


def compass_to_math_deg(heading_deg: Any) -> Any:
    """Compass heading -> mathematical heading in [0, 360) (scalar or numpy array)."""
    return (90.0 - heading_deg) % 360.0


def mapping_error_bounds(extent_nm: float, deg_per_nm: float = 1.0 / 60.0) -> tuple[float, float]:
    """``(lo, hi)``: the ratio of BlueSky's distance to the planar distance for displacements
    within ``|y| <= extent_nm`` (BlueSky's sphere of radius 6371 km; short-range limit)."""
    nm_per_deg = R_EARTH_M * math.pi / 180.0 / NM_M  # 60.0405 nm per degree on BlueSky's sphere
    k = nm_per_deg * deg_per_nm
    return k * math.cos(math.radians(extent_nm * deg_per_nm)), k


# ----------------------------------------------------------------- ISA (as bluesky.tools.aero)
def _atmos(h_m: float) -> tuple[float, float, float]:
    """``(p, rho, T)`` at altitude ``h_m``, BlueSky's ``vatmos`` formulas."""
    T = max(_T0 - 0.0065 * h_m, _TSTRAT)
    rhotrop = 1.225 * (T / 288.15) ** 4.256848030018761
    rho = rhotrop * math.exp(-max(0.0, h_m - 11000.0) / 6341.552161)
    return rho * _R_AIR * T, rho, T


def tas_to_cas_kt(tas_kt: float, altitude_ft: float) -> float:
    """True -> calibrated airspeed (kt) in ISA, as BlueSky's ``vtas2cas`` (with its knot)."""
    p, rho, _ = _atmos(altitude_ft * FT_M)
    tas = tas_kt * KTS_MS
    qdyn = p * ((1.0 + rho * tas * tas / (7.0 * p)) ** 3.5 - 1.0)
    return math.sqrt(7.0 * _P0 / _RHO0 * ((qdyn / _P0 + 1.0) ** (2.0 / 7.0) - 1.0)) / KTS_MS


def cas_to_tas_kt(cas_kt: float, altitude_ft: float) -> float:
    """Calibrated -> true airspeed (kt) in ISA, as BlueSky's ``vcas2tas``."""
    p, rho, _ = _atmos(altitude_ft * FT_M)
    cas = cas_kt * KTS_MS
    qdyn = _P0 * ((1.0 + _RHO0 * cas * cas / (7.0 * _P0)) ** 3.5 - 1.0)
    return math.sqrt(7.0 * p / rho * ((1.0 + qdyn / p) ** (2.0 / 7.0) - 1.0)) / KTS_MS


def tas_to_mach(tas_kt: float, altitude_ft: float) -> float:
    _, _, T = _atmos(altitude_ft * FT_M)
    return tas_kt * KTS_MS / math.sqrt(1.4 * _R_AIR * T)


# ------------------------------------------------------------------------- stack commands
_ID_OK = set("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789")


def bluesky_callsign(ac_id: str) -> str:
    """The BlueSky callsign of an aircraft id: BlueSky upper-cases callsigns and splits
    arguments at spaces and commas, so an id must be letters and digits only."""
    from .errors import ConfigError

    cs = ac_id.upper()
    if not cs or not set(cs) <= _ID_OK or len(cs) > 16:
        raise ConfigError(f"aircraft id {ac_id!r:.40} cannot be a BlueSky callsign "
                          "(letters and digits only, at most 16)")
    return cs


def _num(v: float, decimals: int) -> str:
    s = f"{v:.{decimals}f}"
    return "0" if float(s) == 0.0 else s.rstrip("0").rstrip(".") if "." in s else s


def aircraft_commands(scenario: Any, mapping: BlueSkyMapping | None = None) -> list[str]:
    """``CRE`` + ``ADDWPT`` (+ per-aircraft ``ZONER`` if radii differ) for every aircraft."""
    mapping = mapping or BlueSkyMapping()
    callsigns = [bluesky_callsign(a.id) for a in scenario.aircraft]
    from .errors import ConfigError

    if len(set(callsigns)) != len(callsigns):
        raise ConfigError("aircraft ids must stay distinct once upper-cased for BlueSky")
    fl = f"FL{mapping.flight_level}"
    radii = {a.radius_nm for a in scenario.aircraft}
    lines = []
    for cs, a in zip(callsigns, scenario.aircraft):
        lat, lon = mapping.to_latlon(a.x_nm, a.y_nm)
        dlat, dlon = mapping.to_latlon(a.dest_x_nm, a.dest_y_nm)
        cas = tas_to_cas_kt(a.speed_kt, mapping.altitude_ft)
        lines.append(f"CRE {cs} {mapping.actype} {_num(lat, 8)} {_num(lon, 8)} "
                     f"{_num(math_to_compass_deg(a.heading_deg), 6)} {fl} {_num(cas, 4)}")
        if len(radii) > 1:
            lines.append(f"ZONER {_num(2.0 * a.radius_nm, 6)} {cs}")
        lines.append(f"ADDWPT {cs} {_num(dlat, 8)} {_num(dlon, 8)} {fl}")
    return lines


def conflict_commands(scenario: Any, resolution: str = "MVP", dtlook_s: float = 300.0,
                      rfach: float = 1.05, detection: str = "STATEBASED") -> list[str]:
    """Conflict detection and resolution commands: zone, look-ahead, methods."""
    from .errors import ConfigError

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
    h, rem = divmod(max(0.0, t_s), 3600.0)
    m, s = divmod(rem, 60.0)
    return f"{int(h):02d}:{int(m):02d}:{s:05.2f}"


def trajectory_waypoints(tracks: dict, scenario: Any, every_min: float = 0.5) -> dict[str, list]:
    """Waypoints along an executed trajectory, from :func:`nftorch.io.read_trajectory_csv` rows.

    For each aircraft: ``[(t_min, x_nm, y_nm, leg_tas_kt), ...]`` at ``t = every_min, 2
    every_min, ...`` and at its last row (its arrival), where ``leg_tas_kt`` is the speed of the
    leg from the waypoint's predecessor (or the start) to it: flown distance over time (BlueSky
    flies a waypoint's speed on the leg *after* it, so the export shifts it by one)."""
    import numpy as np
    from .errors import ConfigError

    out: dict[str, list] = {}
    for a in scenario.aircraft:
        rows = tracks.get(a.id)
        if rows is None or len(rows) < 2:
            raise ConfigError(f"trajectory has no rows for aircraft {a.id!r}")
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
        out[a.id] = wps
    return out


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
        "#   which leaves it; PERF OFF recurses at the next CRE in 1.1.1. nftorch's runs use their own",
        "#   ENVELOPE performance model (see nftorch/bluesky.py).",
    ]
    setup = conflict_commands(scenario, resolution, dtlook_s, rfach, detection)
    if trajectory_csv is None:
        head.append("# Route: one waypoint at each destination.")
        cmds = setup + aircraft_commands(scenario, mapping)
    else:
        from .io import read_trajectory_csv

        wps = trajectory_waypoints(read_trajectory_csv(trajectory_csv), scenario, waypoint_every_min)
        head.append(f"# Route: nftorch's executed trajectory ({Path(trajectory_csv).name}): a waypoint every "
                    f"{waypoint_every_min:g} min with the speed (CAS) of the leg after it, then the destination.")
        fl = f"FL{mapping.flight_level}"
        cmds = list(setup)
        for a in scenario.aircraft:
            cs = bluesky_callsign(a.id)
            one = aircraft_commands(dataclasses.replace(scenario, aircraft=(a,)), mapping)
            cmds += [c for c in one if not c.startswith("ADDWPT")]
            pts = wps[a.id]
            cas = [tas_to_cas_kt(p[3], mapping.altitude_ft) for p in pts]
            cmds.append(f"SPD {cs} {_num(cas[0], 2)}")
            for k, (_, x, y, _) in enumerate(pts):
                lat, lon = mapping.to_latlon(x, y)
                spd = cas[k + 1] if k + 1 < len(pts) else cas[k]
                cmds.append(f"ADDWPT {cs} {_num(lat, 8)} {_num(lon, 8)} {fl} {_num(spd, 2)}")
            dlat, dlon = mapping.to_latlon(a.dest_x_nm, a.dest_y_nm)
            cmds.append(f"ADDWPT {cs} {_num(dlat, 8)} {_num(dlon, 8)} {fl}")
            cmds.append(f"VNAV {cs} ON")
    body = [f"{_timestamp(0.0)}>{c}" for c in cmds]
    return "\n".join(head + body + [f"{_timestamp(0.0)}>OP", ""])


def export_scn(scenario: Any, path: str | os.PathLike, trajectory_csv: str | os.PathLike | None = None, *,
               mapping: BlueSkyMapping | None = None, resolution: str = "MVP",
               waypoint_every_min: float = 0.5, dtlook_s: float = 300.0, rfach: float = 1.05) -> Path:
    """Write ``scenario`` (a Scenario, built-in name or file) as a BlueSky ``.scn`` file, atomically.

    Every aircraft is created at t = 0 at one flight level with its TAS, and flies to its
    destination by a waypoint or, with ``trajectory_csv`` (a run's ``trajectory.csv``), along
    nftorch's executed trajectory as waypoints every ``waypoint_every_min`` with speeds.
    ``resolution`` is ``MVP`` or ``OFF`` (``RESO OFF`` replays the trajectory without BlueSky's
    own resolution; detection stays on, so BlueSky still reports conflicts). Returns the path.
    """
    from .io import atomic_write_text
    from .scenario import resolve_scenario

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
    from .errors import ConfigError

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
    from .errors import NFTorchError

    args = build_export_parser().parse_args(argv)
    try:
        return run_export_scn(args)
    except NFTorchError as e:
        print(f"nftorch export-scn: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"nftorch export-scn: error: {e}", file=sys.stderr)
        return 1


# ------------------------------------------------------------------------ running BlueSky
def bluesky_available(python: str | None = None) -> tuple[bool, str]:
    """``(True, version)`` if ``bluesky-simulator`` is importable by ``python`` (default: this
    interpreter), else ``(False, reason)``."""
    if python is None or Path(python).resolve() == Path(sys.executable).resolve():
        from importlib import metadata, util

        try:
            version = metadata.version(BLUESKY_DIST)
        except metadata.PackageNotFoundError:
            return False, f"{BLUESKY_DIST} is not installed (pip install -e \".[bluesky]\")"
        if util.find_spec("bluesky") is None:
            return False, f"{BLUESKY_DIST} {version} is installed but 'bluesky' is not importable"
        return True, version
    import subprocess

    code = f"from importlib import metadata; print(metadata.version({BLUESKY_DIST!r}))"
    try:
        out = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, f"cannot run {python}: {e}"
    if out.returncode != 0:
        return False, f"{BLUESKY_DIST} is not installed for {python}"
    return True, out.stdout.strip()


def default_workdir() -> Path:
    """BlueSky's work directory (navigation-data cache, output): ``$NFTORCH_BLUESKY_WORKDIR`` or
    ``~/.cache/nftorch/bluesky-<version>``. The first run builds the cache (~20 s)."""
    env = os.environ.get("NFTORCH_BLUESKY_WORKDIR")
    if env:
        return Path(env)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "nftorch" / f"bluesky-{BLUESKY_VERSION}"


@dataclass
class BlueSkyRun:
    """A headless BlueSky run of a scenario, in nftorch's terms.

    trajectory: the executed trajectory (:class:`~nftorch.rollout.Trajectory`, one candidate,
    samples every ``simdt``); metrics: :func:`~nftorch.metrics.compute_metrics` of it, with
    ``wall_time_s`` the time BlueSky took to fly it (init excluded); report: the settings in force
    as BlueSky reported them (geo functions, CD/CR/performance implementations, zone, look-ahead,
    TAS read back, ...), and BlueSky's own conflict and LoS counts.
    """

    scenario: Any
    resolution: str
    trajectory: Any
    metrics: Any
    report: dict
    init_time_s: float
    wall_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"scenario": self.scenario.to_dict(), "mode": f"bluesky-{self.resolution.lower()}",
                "metrics": self.metrics.to_dict(), "bluesky": self.report,
                "init_time_s": self.init_time_s, "wall_time_s": self.wall_time_s}


def run_bluesky(scenario: Any, resolution: str = "MVP", *, mapping: BlueSkyMapping | None = None,
                settings: dict[str, Any] | None = None, max_minutes: float = 240.0,
                dtlook_s: float | None = None, python: str | None = None,
                workdir: str | os.PathLike | None = None, timeout_s: float = 1800.0,
                detection: str = "STATEBASED", perf: str = "ENVELOPE",
                allow_traps: bool = False, scn: str | os.PathLike | None = None) -> BlueSkyRun:
    """Fly ``scenario`` in BlueSky headless (a child process) with ``resolution`` ``MVP`` or
    ``OFF`` (the unresolved baseline) under :data:`FAIR_SETTINGS` (``settings`` overrides them),
    until every aircraft has arrived or ``max_minutes`` have passed.

    ``detection`` (``STATEBASED`` or the compiled ``CSTATEBASED``) and ``perf`` (``ENVELOPE``, or
    BlueSky's ``OPENAP``/``LEGACY``) choose BlueSky's implementations; the run refuses geo
    functions with the bearing bug unless ``allow_traps`` (used to show what the traps do).
    With ``scn`` (a file from :func:`export_scn` of this scenario), BlueSky flies that file's
    commands instead of the mapping's (its settings lines then come from the file)."""
    import subprocess
    import tempfile

    import numpy as np
    import torch

    from .errors import ConfigError
    from .metrics import compute_metrics
    from .rollout import Trajectory
    from .scenario import resolve_scenario

    scenario = resolve_scenario(scenario)
    mapping = mapping or BlueSkyMapping()
    cfg = dict(FAIR_SETTINGS, **(settings or {}))
    dtlook_s = cfg["asas_dtlookahead"] if dtlook_s is None else dtlook_s
    ok, why = bluesky_available(python)
    if not ok:
        raise ConfigError(f"BlueSky is not available: {why}")
    if perf.upper() not in ("ENVELOPE", "OPENAP", "LEGACY"):
        raise ConfigError(f"perf must be ENVELOPE, OPENAP or LEGACY, got {perf!r}")
    if detection.upper() not in ("STATEBASED", "CSTATEBASED"):
        raise ConfigError(f"detection must be STATEBASED or CSTATEBASED, got {detection!r}")
    commands = (conflict_commands(scenario, resolution, dtlook_s, cfg["asas_marh"], detection.upper())
                + aircraft_commands(scenario, mapping))
    job = {
        "settings": cfg,
        "workdir": str(Path(workdir) if workdir else default_workdir()),
        "commands": commands,
        "perf": perf.upper(),
        "allow_traps": bool(allow_traps),
        "envelope_kt": list(scenario.speed_limits_kt),
        "callsigns": [bluesky_callsign(a.id) for a in scenario.aircraft],
        "speeds_kt": [a.speed_kt for a in scenario.aircraft],
        "dest": [[a.dest_x_nm, a.dest_y_nm] for a in scenario.aircraft],
        "deg_per_nm": mapping.deg_per_nm,
        "arrival_radius_nm": mapping.arrival_radius_nm,
        "max_minutes": float(max_minutes),
        "altitude_ft": mapping.altitude_ft,
        "scn": str(Path(scn).resolve()) if scn is not None else None,
        "expect_rpz_nm": [2.0 * a.radius_nm for a in scenario.aircraft] if len({a.radius_nm for a in scenario.aircraft}) > 1
        else [2.0 * scenario.aircraft[0].radius_nm] * scenario.n_aircraft,
        "expect_dtlook_s": float(dtlook_s),
    }
    with tempfile.TemporaryDirectory(prefix="nftorch-bluesky-") as tmp:
        jpath, opath = Path(tmp) / "job.json", Path(tmp) / "out.npz"
        jpath.write_text(json.dumps(job))
        env = dict(os.environ, MPLBACKEND="Agg")
        cmd = [python or sys.executable, str(Path(__file__).resolve()), "--worker", str(jpath), str(opath)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
        except subprocess.TimeoutExpired:
            raise ConfigError(f"BlueSky run of {scenario.name!r} did not finish in {timeout_s:g} s") from None
        if proc.returncode != 0 or not opath.exists():
            tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-25:])
            raise ConfigError(f"BlueSky run failed (exit {proc.returncode}):\n{tail}")
        with np.load(opath, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    report = json.loads(str(data.pop("report")))

    # logged lat/lon/TAS/heading -> planar Trajectory (internal units), frozen after arrival
    R = scenario.workspace_radius_nm
    lat, lon, tas, hdg, alive = data["lat"], data["lon"], data["tas_kt"], data["hdg_deg"], data["alive"]
    x, y = mapping.to_planar(lat, lon)  # (K+1, A)
    theta = np.unwrap(np.radians(compass_to_math_deg(hdg)), axis=0)
    states = np.stack((x / R, y / R, theta, tas / (60.0 * R)), -1).transpose(1, 0, 2)  # (A, K+1, 4)
    active = alive.T.copy()  # (A, K+1): True while flying; False from the arrival sample on
    arrived_at = data["arrival_index"]
    for i, k in enumerate(arrived_at):
        if k >= 0:
            states[i, k + 1:] = states[i, k]
            active[i, k:] = False
    st = torch.from_numpy(states).unsqueeze(0)
    dt_min = float(cfg["simdt"]) / 60.0
    traj = Trajectory(states=st, inputs=torch.zeros(1, st.shape[1], st.shape[2] - 1, 2, dtype=st.dtype),
                      active=torch.from_numpy(active).unsqueeze(0),
                      goals=torch.zeros(1, st.shape[1], 1, 3, dtype=st.dtype), dt=dt_min,
                      steps_per_segment=st.shape[2] - 1, length_scale_nm=R)
    metrics = compute_metrics(traj, scenario.ids, scenario.radii(dtype=torch.float64),
                              scenario.speed_limits_kt, scenario.direct_distance_nm())
    metrics.wall_time_s = float(report["run_s"])
    return BlueSkyRun(scenario, resolution.upper(), traj, metrics, report, float(report["init_s"]),
                      float(report["run_s"]))


# ------------------------------------------------------------- the worker (child process)
def _write_settings(path: Path, settings: dict[str, Any], workdir: Path) -> None:
    lines = ["# written by nftorch.bluesky for a fair headless run"]
    paths = {"log_path": "output", "scenario_path": "scenario", "cache_path": "cache",
             "navdata_path": "navdata", "perf_path": "performance", "perf_path_bada": "performance/BADA",
             "plugin_path": "plugins", "gfx_path": "graphics"}
    for k, v in {**paths, **settings}.items():
        lines.append(f"{k} = {v!r}")
    path.write_text("\n".join(lines) + "\n")


def _worker(job_path: str, out_path: str) -> int:  # pragma: no cover - runs in the child process
    import contextlib
    import io

    import numpy as np

    job = json.loads(Path(job_path).read_text())
    workdir = Path(job["workdir"])
    workdir.mkdir(parents=True, exist_ok=True)
    cfg = Path(job_path).with_name("settings.cfg")  # per run: runs may share the work directory
    _write_settings(cfg, job["settings"], workdir)
    t0 = time.perf_counter()
    log = io.StringIO()
    with contextlib.redirect_stdout(log):
        import bluesky as bs

        bs.init(mode="sim", detached=True, workdir=str(workdir), configfile=str(cfg))
        from bluesky.tools import aero, geo
        from bluesky.traffic.performance.perfbase import PerfBase

    echoes: list[tuple[str, int]] = []
    bs.net.send = lambda topic, data="", to_group=b"": echoes.append(
        (data.get("text", ""), int(data.get("flags", 0)))) if topic == "ECHO" and isinstance(data, dict) else None

    lo, hi = (v * aero.kts for v in job["envelope_kt"])

    class Envelope(PerfBase):
        """Performance limits = the scenario's TAS envelope, nothing else."""

        def create(self, n=1):
            super().create(n)
            self.vmin[-n:] = lo
            self.vmax[-n:] = hi

        def limits(self, intent_v, intent_vs, intent_h, ax):
            return np.clip(intent_v, self.vmin, self.vmax), intent_vs, intent_h

    def run(cmds):
        n0 = len(echoes)
        for c in cmds:
            bs.stack.stack(c)
        bs.stack.process()
        bad = [(t, f) for t, f in echoes[n0:] if f != 0 or "error" in t.lower() or "not found" in t.lower()]
        if bad:
            raise RuntimeError(f"BlueSky refused commands: {bad}")

    run([f"PERF {job['perf']}"])
    if PerfBase.selected().__name__.upper() != job["perf"]:
        raise RuntimeError(f"performance model not selected: {PerfBase.selected().__name__}")
    if job.get("scn"):
        # a .scn file, parsed by BlueSky's own reader; all its commands are at t = 0 (IC would
        # reset the simulator, and with it the performance model chosen above)
        from bluesky.stack.simstack import readscn

        lines = readscn(job["scn"])
        if any(t != 0.0 for t, _ in lines):
            raise RuntimeError("only .scn files with every command at 00:00:00 are supported")
        job["commands"] = [c for _, c in lines if c.strip().upper() != "OP"]
    run(job["commands"])
    # bearing check of the geo functions in use, called as StateBased.detect calls them (ownship
    # and intruder are the same arrays): the bearing of (j, i) must be that of (i, j) + 180
    plat, plon = np.asmatrix(np.array([0.0, 1.0])), np.asmatrix(np.array([0.0, 0.0]))
    q, _ = geo.kwikqdrdist_matrix(plat, plon, plat, plon)
    q = np.asarray(q)
    bearing_ok = abs(((q[1, 0] - q[0, 1]) % 360.0) - 180.0) < 1e-6
    traf = bs.traf
    ids = job["callsigns"]
    if list(traf.id) != ids:
        raise RuntimeError(f"aircraft not created as asked: {traf.id}")
    tas_back = (np.asarray(traf.tas) / aero.kts).tolist()
    tas_err = max(abs(a - b) for a, b in zip(tas_back, job["speeds_kt"]))
    if tas_err > 0.05:
        raise RuntimeError(f"BlueSky TAS {tas_back} differs from the scenario's {job['speeds_kt']} kt")
    alt_back = (np.asarray(traf.alt) / aero.ft).tolist()
    cd, cr = traf.cd, traf.cr
    report = {
        "bluesky_version": __import__("importlib.metadata").metadata.version(BLUESKY_DIST),
        "settings": job["settings"],
        "geo_functions": geo.kwikqdrdist_matrix.__module__,
        "bearing_check_ok": bool(bearing_ok),
        "cd_method": type(cd._refobj if hasattr(cd, "_refobj") else cd).__name__,
        "cr_method": type(cr._refobj if hasattr(cr, "_refobj") else cr).__name__,
        "perf_model": PerfBase.selected().__name__,
        "rpz_nm": (np.asarray(cd.rpz) / aero.nm).tolist(),
        "dtlookahead_s": np.asarray(cd.dtlookahead).tolist(),
        "resofach": float(cr.resofach),
        "simdt_s": float(bs.sim.simdt),
        "tas_readback_kt": tas_back,
        "cas_kt": (np.asarray(traf.cas) / aero.kts).tolist(),
        "mach": np.asarray(traf.M).tolist(),
        "alt_readback_ft": alt_back,
        "envelope_tas_kt": job["envelope_kt"],
        "vmin_vmax_kt": [(np.asarray(traf.perf.vmin) / aero.kts).tolist(),
                         (np.asarray(traf.perf.vmax) / aero.kts).tolist()],
        "commands": job["commands"],
    }
    want_rpz = np.asarray(job["expect_rpz_nm"])
    if not np.allclose(report["rpz_nm"], want_rpz, atol=1e-9):
        raise RuntimeError(f"protected zones {report['rpz_nm']} nm are not the requested {want_rpz.tolist()}")
    if not np.allclose(report["dtlookahead_s"], job["expect_dtlook_s"], atol=1e-9):
        raise RuntimeError(f"look-ahead {report['dtlookahead_s']} s is not the requested {job['expect_dtlook_s']}")
    if not bearing_ok and not job["allow_traps"]:
        raise RuntimeError(f"geo functions {report['geo_functions']} have the one-sided bearing bug")
    if abs(bs.sim.simdt - float(job["settings"]["simdt"])) > 1e-9:
        raise RuntimeError(f"simdt {bs.sim.simdt} is not the requested {job['settings']['simdt']}")
    init_s = time.perf_counter() - t0

    k_per_nm = job["deg_per_nm"]
    dest = np.asarray(job["dest"], dtype=float)
    delta2 = job["arrival_radius_nm"] ** 2
    n = len(ids)
    max_steps = int(round(job["max_minutes"] * 60.0 / float(job["settings"]["simdt"])))
    rows = {k: [] for k in ("lat", "lon", "tas_kt", "hdg_deg", "alt_ft", "alive")}
    last = {"lat": np.zeros(n), "lon": np.zeros(n), "tas_kt": np.zeros(n), "hdg_deg": np.zeros(n),
            "alt_ft": np.zeros(n)}
    arrival = np.full(n, -1, dtype=np.int64)
    alive = np.ones(n, dtype=bool)
    sim_t = [0.0]

    def record(k):
        idx = {cs: j for j, cs in enumerate(traf.id)}
        arrived_now = []
        for i, cs in enumerate(ids):
            j = idx.get(cs)
            if j is not None:
                last["lat"][i], last["lon"][i] = traf.lat[j], traf.lon[j]
                last["tas_kt"][i], last["hdg_deg"][i] = traf.tas[j] / aero.kts, traf.hdg[j]
                last["alt_ft"][i] = traf.alt[j] / aero.ft
                x, y = last["lon"][i] / k_per_nm, last["lat"][i] / k_per_nm
                if (x - dest[i, 0]) ** 2 + (y - dest[i, 1]) ** 2 < delta2:
                    arrived_now.append(i)
        for i in arrived_now:
            arrival[i] = k
            alive[i] = False
            traf.delete(traf.id.index(ids[i]))
        for key in last:
            rows[key].append(last[key].copy())
        rows["alive"].append(alive.copy())

    t1 = time.perf_counter()
    record(0)
    with contextlib.redirect_stdout(log):
        for k in range(1, max_steps + 1):
            if not alive.any():
                break
            bs.sim.step()
            record(k)
        sim_t[0] = bs.sim.simt
    run_s = time.perf_counter() - t1
    report.update({
        "init_s": init_s, "run_s": run_s, "simulated_s": sim_t[0],
        "bluesky_conflict_pairs": sorted(sorted(p) for p in {frozenset(p) for p in cd.confpairs_all}),
        "bluesky_los_pairs": sorted(sorted(p) for p in {frozenset(p) for p in cd.lospairs_all}),
        "echo": [t for t, _ in echoes][-50:],
    })
    arrays = {key: np.asarray(v) for key, v in rows.items()}
    np.savez(out_path, arrival_index=arrival, report=np.array(json.dumps(report)), **arrays)
    return 0


if __name__ == "__main__":  # pragma: no cover - the BlueSky child process
    # run as a script file: keep this directory off sys.path, or 'import bluesky' finds this file
    here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        sys.exit(_worker(sys.argv[2], sys.argv[3]))
    print("usage: python -m nftorch.bluesky is not a CLI; use nftorch export-scn or "
          "experiments/compare_bluesky.py", file=sys.stderr)
    sys.exit(2)
