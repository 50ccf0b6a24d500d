"""One continuous scenario from a recording: every flight in a layer and workspace over a window.

``nftorch import-adsb SOURCE --from T1 --to T2`` (:func:`take_window`). Where a snapshot
(:mod:`nftorch.adsb.snapshot`) takes the aircraft in the air at one instant, a window takes every
flight that is in the layer and the workspace at some time between ``T1`` and ``T2``, each entering
the scenario where and when it really entered (``enter_min``, minutes after ``T1``; docs/model.md,
"Entries over time").

Each flight (a run of one icao24's samples with no gap over :data:`~nftorch.adsb.snapshot.MAX_GAP_S`)
is interpolated on the grid ``T1 + k dt`` (``dt`` = :data:`GRID_MIN`, the default integration step,
so that an entry falls on a sample of the simulation). At a grid time it is *present* when it is
inside the layer's altitude band and its protected disc is strictly inside the workspace, as in a
snapshot. A maximal run of present grid times is one *stay*:

* it **enters** at the first grid time of the stay at which it is in level flight
  (``|vertical_rate| <= max_vertical_rate_fpm``), at its interpolated position, heading and speed
  (ground speed as airspeed); a flight already present at ``T1`` enters at 0;
* its **destination** is where the stay ends: its last present grid time before it left the layer
  or the workspace, or where it was when its recording ended or the window closed at ``T2``
  (:attr:`FlightStay.reason`); the destination heading is its recorded track there.

Every destination is an exit: the flight flew on past it, out of the workspace, the layer, the recorded
area or the window. So each aircraft gets an exit gate (``Aircraft.exit_gate_nm``, :data:`EXIT_GATE_NM` =
5 nm by default, the gate the Swiss day was measured with; the built-in flows have 10 nm; ``exit_gate_nm=None`` or 0: none): it
has arrived once abeam its destination within the gate's half-width, as a sector hands an aircraft over
near the agreed exit point (docs/model.md, "Exit gates"). Without one an aircraft displaced more than the
2 nm arrival radius near its destination must come round for the point, as on the flows. An aircraft that
enters abeam its destination or past it (along its destination heading: its recorded track turned more
than 90 deg on the way, or its recorded track angle disagrees with where its positions go) gets none, as
a gate it starts beyond would let it leave at once far from its destination (on the Swiss day HFY312P,
whose recorded track points south while its positions move north-west).

A stay shorter than :data:`MIN_STAY_MIN` after its entry is left out (a flight crossing a corner of
the workspace); a flight that leaves and comes back has one aircraft per stay (ids ``NAME``,
``NAME-2``, ...). Entries are then checked in time order, as a snapshot checks its start: an
aircraft whose recorded positions disagree with its ground speed is dropped, and so is one whose
protected disc overlaps that of an aircraft already in the air at its entry (recorded positions),
or whose recorded track comes within the protected distance of one in the first ``min_lead_min``
minutes after it: flattened into one plane, a loss of separation no turn avoids (in the air they
are vertically separated). Each drop is listed in one :class:`~nftorch.adsb.snapshot.ADSBWarning`.

The recorded tracks (``recorded``: ``{id: (n, 5) [t_min, x, y, heading, speed]}``, ``t_min`` from
``T1``, from the entry to the destination) are written beside the scenario, as for a snapshot; the
envelope is widened to hold every recorded speed, as for a snapshot.

A non-cooperative aircraft (``non_cooperative``) carries its recorded track in the scenario itself
(the aircraft's ``track``, :func:`scenario_track`): its recorded samples strictly between its entry and
its destination with their recorded velocity (heading and ground speed), at the recording's own
resolution (10 s in the Swiss sample; no resampling, which would cut the corners of its turns: a chord
of 1 min at 450 kt is 7.5 nm), rounded to 1e-6, then its destination. The recorded velocity, not the
positions' differences, gives its heading and speed: over 10 s the recorded positions of the Swiss
FL380 day's non-cooperative aircraft move at 0-900 kt (2 % of the intervals outside 248-587 kt: ADS-B
positions and times jitter), their recorded ground speeds 415-495 kt. It flies that track whatever the
others do (docs/model.md, "Non-cooperative aircraft"), so the scenario file alone replays it.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..scenario import DEFAULT_SPEED_LIMITS_KT, Aircraft, Scenario
from .snapshot import ADSBWarning, NoAircraftError, Recording, Sector, Snapshot, _speed_mismatch

#: the grid entries and destinations are taken on, minutes (the default ``ModelConfig.dt_min``)
GRID_MIN = 0.1
#: a stay shorter than this after its entry is left out (min)
MIN_STAY_MIN = 1.0
#: each aircraft's exit gate by default (``Aircraft.exit_gate_nm``), nm: the gate the recorded day was
#: measured with (half the built-in flows' ``nftorch.flow.EXIT_GATE_NM``, which is 10 nm)
EXIT_GATE_NM = 5.0


@dataclass(frozen=True)
class FlightStay:
    """Where an aircraft of a window comes from in the recording (the metadata's ``aircraft``)."""

    id: str
    icao24: str
    callsign: str
    altitude_ft: float  # at its entry
    enter_min: float  # minutes after T1
    destination_min: float  # minutes after T1
    reason: str  # "left layer", "left workspace", "recording ends", "window ends"
    cooperative: bool = True
    destination_reason: str = ""  # the same, under the snapshot metadata's name

    def __post_init__(self) -> None:
        object.__setattr__(self, "destination_reason", self.reason)


@dataclass
class Window(Snapshot):
    """A scenario with entries taken from a recording between ``time`` (``T1``) and ``end`` (``T2``);
    ``recorded`` and the files as for :class:`~nftorch.adsb.snapshot.Snapshot`, times from ``T1``."""

    end: object = None  # pandas Timestamp (UTC)
    non_cooperative: float = 0.0  # the fraction made cooperative: false, chosen by seed
    seed: int = 0
    exit_gate_nm: float | None = None  # the aircraft's exit gate (but those entering past their exit line); None: none

    def most_in_the_air(self) -> int:
        """The most aircraft in the air at once (from their entries and destinations' recorded times)."""
        events = sorted([(f.enter_min, 1) for f in self.flights] + [(f.destination_min, -1) for f in self.flights])
        count = most = 0
        for _, step in events:  # a departure at the time of an entry is counted first
            count += step
            most = max(most, count)
        return most

    def metadata(self) -> dict:
        meta = super().metadata()
        meta.update({"time_end_utc": self.end.isoformat(), "grid_min": GRID_MIN, "min_stay_min": MIN_STAY_MIN,
                     "non_cooperative": self.non_cooperative, "non_cooperative_seed": self.seed,
                     "exit_gate_nm": self.exit_gate_nm,
                     **({"non_cooperative_tracks": "each non-cooperative aircraft flies its recorded track (its "
                                                   "scenario track: the recorded samples of its stay, then its "
                                                   "destination; nftorch.adsb.day.scenario_track)"}
                        if self.non_cooperative else {}),
                     "entries": "each flight enters where and when it entered the layer and workspace in level "
                                "flight; its destination is where it left them, its recording ended or the window "
                                "closed (nftorch.adsb.day)"})
        meta.pop("horizon_min", None)
        return meta


def window_name(source_name: str, t1, t2) -> str:
    """``<source>-<T1>-<T2>``, ``T2`` without its date when on ``T1``'s day (``switzerland-20180801T0500Z-2200Z``)."""
    def stamp(ts, date: bool) -> str:
        return ts.strftime(("%Y%m%dT" if date else "") + "%H%M" + ("%S" if ts.second else "") + "Z")

    return f"{source_name}-{stamp(t1, True)}-{stamp(t2, t2.date() != t1.date())}"


def _stays(f, t1: float, t2: float, sector: Sector) -> tuple[tuple, list[tuple[int, int, str]]]:
    """Flight ``f`` on the grid from ``t1`` (s) to ``t2``: the grid ``(k, x, y, heading, speed, alt)``
    and its stays ``(grid index of the entry, of the destination, reason)``."""
    dt = 60.0 * GRID_MIN
    k0 = max(0, math.ceil((f.t[0] - t1) / dt - 1e-9))
    k1 = math.floor((min(t2, f.t[-1]) - t1) / dt + 1e-9)
    if k1 < k0:
        return (), []
    k = np.arange(k0, k1 + 1)
    t = t1 + dt * k
    x, y, alt = (np.interp(t, f.t, v) for v in (f.x, f.y, f.alt))
    heading = np.interp(t, f.t, np.unwrap(f.heading, period=360.0)) % 360.0
    speed = np.interp(t, f.t, f.speed)
    finite = np.isfinite(f.vrate)
    if finite.all():
        vrate = np.interp(t, f.t, f.vrate)
    else:  # from the altitudes where the column has no value
        span = np.maximum(np.diff(f.t), 1e-9) / 60.0
        slope = np.diff(f.alt) / span
        derived = np.interp(f.t, 0.5 * (f.t[1:] + f.t[:-1]), slope) if len(f.t) > 1 else np.zeros(1)
        vrate = np.interp(t, f.t, np.where(finite, f.vrate, derived))
    lo, hi = sector.altitude_band_ft
    inside = np.hypot(x, y) < sector.radius_nm - sector.protected_radius_nm
    in_band = (alt >= lo) & (alt <= hi)
    present = inside & in_band
    level = np.abs(vrate) <= sector.max_vertical_rate_fpm
    grid = (k, x, y, heading, speed, alt)
    stays = []
    n = len(k)
    i = 0
    while i < n:
        if not present[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and present[j + 1]:
            j += 1
        entry = next((e for e in range(i, j + 1) if level[e]), None)
        if j + 1 < n:
            reason = "left workspace" if not inside[j + 1] else "left layer"
        else:
            reason = "window ends" if f.t[-1] >= t2 else "recording ends"
        if entry is not None and (j - entry) * GRID_MIN >= MIN_STAY_MIN - 1e-9:
            stays.append((entry, j, reason))
        i = j + 1
    return grid, stays


def _route(f, grid: tuple, entry: int, end: int, t1: float) -> np.ndarray:
    """The recorded track of a stay: the entry's grid state, the recorded samples strictly between, the
    destination's grid state; rows ``[t_min from t1, x, y, heading, speed]``."""
    k, x, y, heading, speed, _ = grid
    ta, tb = t1 + 60.0 * GRID_MIN * k[entry], t1 + 60.0 * GRID_MIN * k[end]
    rows = [((ta - t1) / 60.0, x[entry], y[entry], heading[entry], speed[entry])]
    between = (f.t > ta) & (f.t < tb)
    rows += [((tt - t1) / 60.0, xx, yy, hh, vv) for tt, xx, yy, hh, vv in
             zip(f.t[between], f.x[between], f.y[between], f.heading[between], f.speed[between])]
    rows.append(((tb - t1) / 60.0, x[end], y[end], heading[end], speed[end]))
    return np.array(rows, dtype=float)


def scenario_track(route: np.ndarray, enter_min: float, dest: tuple[float, float]) -> list[list[float]]:
    """The ``track`` of a non-cooperative aircraft from its recorded ``route`` (rows ``[t_min, x, y, heading,
    speed]`` from its entry to its destination, :func:`_route`): the samples strictly between, as ``[t_min,
    x_nm, y_nm, heading_deg, speed_kt]`` (the recorded velocity, what ADS-B gives; every value rounded to
    1e-6, kept while the rounded times increase after ``enter_min`` and before the end), then the end's
    (rounded) at ``dest``, the aircraft's destination (exactly)."""
    end = round(float(route[-1, 0]), 6)
    rows, before = [], enter_min
    for t, x, y, heading, speed in route[1:-1, :5]:
        t = round(float(t), 6)
        if before < t < end:
            rows.append([t] + [round(float(v), 6) for v in (x, y, heading, speed)])
            before = t
    return rows + [[end, float(dest[0]), float(dest[1]), round(float(route[-1, 3]), 6), round(float(route[-1, 4]), 6)]]


def _position_at(route: np.ndarray, t_min: float) -> tuple[float, float] | None:
    if not route[0, 0] - 1e-9 <= t_min <= route[-1, 0] + 1e-9:
        return None
    return float(np.interp(t_min, route[:, 0], route[:, 1])), float(np.interp(t_min, route[:, 0], route[:, 2]))


def take_window(recording: Recording, t1, t2, sector: Sector, name: str | None = None,
                non_cooperative: float = 0.0, seed: int = 0, exit_gate_nm: float | None = EXIT_GATE_NM) -> Window:
    """The scenario of ``recording`` from ``t1`` to ``t2`` (pandas Timestamps, UTC) in ``sector``
    (module docstring). ``non_cooperative``: the fraction of its aircraft made ``cooperative: false``
    (``round(fraction N)`` of them, a permutation seeded by ``seed``; each carries its recorded track,
    :func:`scenario_track`, and flies it whatever the others do, docs/model.md). ``exit_gate_nm``: every
    aircraft's exit gate but those entering abeam their destination or past it (None or 0: none). ConfigError if the window is empty or outside the recording,
    the fraction is not in [0, 1] or the gate is not None or a number of nm in [0, the workspace radius];
    :class:`~nftorch.adsb.snapshot.NoAircraftError` if no flight qualifies."""
    if isinstance(non_cooperative, bool) or not (isinstance(non_cooperative, (int, float))
                                                  and 0.0 <= non_cooperative <= 1.0):
        raise ConfigError(f"non-cooperative fraction must be in [0, 1], got {non_cooperative!r:.60}")
    gate = exit_gate(exit_gate_nm, sector.radius_nm)
    vectors = recording.vectors
    first, last = vectors.span
    fmt = "%Y-%m-%dT%H:%M:%SZ"
    if not t2 > t1:
        raise ConfigError(f"--to {t2:{fmt}} must be after --from {t1:{fmt}}")
    if t2 < first or t1 > last:
        raise ConfigError(f"{vectors.source}: the window {t1:{fmt}} to {t2:{fmt}} is outside the recording "
                          f"({first:{fmt}} to {last:{fmt}})")
    s1, s2 = t1.value / 1e9, t2.value / 1e9
    label = name or window_name(vectors.name, t1, t2) + (f"-nc{100.0 * non_cooperative:g}" if non_cooperative else "")
    found = []  # (flight, its grid, entry, destination, reason) for every stay
    for i in np.flatnonzero((recording.last >= s1) & (recording.first <= s2)):
        f = recording.flights[i]
        grid, stays = _stays(f, s1, s2, sector)
        found += [(f, grid, entry, end, reason) for entry, end, reason in stays]
    if not found:
        raise NoAircraftError(f"{vectors.source}: no flight in {sector.describe()} between {t1:{fmt}} and {t2:{fmt}}")
    ids = _stay_ids([f for f, *_ in found])
    order = sorted(range(len(found)), key=lambda n: (found[n][1][0][found[n][2]], ids[n]))  # by entry, then id
    contact = 2.0 * sector.protected_radius_nm
    kept: list[tuple[int, np.ndarray]] = []
    mismatched, overlaps, imminent = [], [], []
    for n in order:
        f, grid, entry, end, reason = found[n]
        route = _route(f, grid, entry, end, s1)
        bad = _speed_mismatch(route)
        if bad:
            mismatched.append(f"{ids[n]} (positions move at {bad[0]:.0f} kt, ground speed {bad[1]:.0f} kt)")
            continue
        t_in = route[0, 0]
        clash = None
        for m, other in kept:
            if other[-1, 0] < t_in - 1e-9:
                continue
            here = _position_at(other, t_in)
            if here is not None and math.hypot(here[0] - route[0, 1], here[1] - route[0, 2]) <= contact:
                clash = ("overlap", m, math.hypot(here[0] - route[0, 1], here[1] - route[0, 2]), t_in)
                break
            if sector.min_lead_min > 0 and other[0, 0] <= t_in + sector.min_lead_min:
                d, t = _closest_after(route, other, t_in, sector.min_lead_min)
                if d <= contact:
                    clash = ("imminent", m, d, t)
                    break
        if clash is None:
            kept.append((n, route))
        elif clash[0] == "overlap":
            overlaps.append(f"{ids[n]} ({clash[2]:.2f} nm from {ids[clash[1]]} at its entry, {t_in:.1f} min)")
        else:
            imminent.append(f"{ids[n]} ({clash[2]:.2f} nm from {ids[clash[1]]} {clash[3] - t_in:.2f} min after "
                            f"its entry at {t_in:.1f} min)")
    for items, what in ((mismatched, "whose recorded positions disagree with their ground speed"),
                        (overlaps, "whose protected zones overlap another's in the air at their entry (vertically "
                                   "separated in the recording)"),
                        (imminent, f"whose recorded positions come within {contact:g} nm of another's in the first "
                                   f"{sector.min_lead_min:g} min after their entry (vertically separated in the "
                                   f"recording; flattened, a loss of separation no turn avoids)")):
        if items:
            warnings.warn(f"{label}: dropped {len(items)} aircraft {what}: {', '.join(items)}", ADSBWarning,
                          stacklevel=2)
    if not kept:
        raise NoAircraftError(f"{vectors.source}: no aircraft left between {t1:{fmt}} and {t2:{fmt}} in "
                              f"{sector.describe()}")
    recorded, flights, aircraft, speeds = {}, [], [], []
    free = np.zeros(len(kept), dtype=bool)
    free[np.random.default_rng([int(seed), 36, 2]).permutation(len(kept))[:round(non_cooperative * len(kept))]] = True
    for (n, route), own in zip(kept, free):
        f, grid, entry, end, reason = found[n]
        alt = float(grid[5][entry])
        start, stop = route[0], route[-1]
        recorded[ids[n]] = route
        speeds.append(route[:, 4])
        enter_min = round(float(start[0]), 6)
        track = scenario_track(route, enter_min, (float(stop[1]), float(stop[2]))) if own else None
        behind = ((start[1] - stop[1]) * math.cos(math.radians(stop[3]))
                  + (start[2] - stop[2]) * math.sin(math.radians(stop[3]))) < 0.0  # entry behind the exit line
        aircraft.append(Aircraft(ids[n], float(start[1]), float(start[2]), float(start[3]), float(start[4]),
                                 float(stop[1]), float(stop[2]), float(stop[3]), sector.protected_radius_nm,
                                 enter_min=enter_min, cooperative=not bool(own), track=track,
                                 exit_gate_nm=gate if behind else None))
        flights.append(FlightStay(ids[n], f.icao24, f.callsign, round(alt, 1), round(float(start[0]), 4),
                                  round(float(stop[0]), 4), reason, not bool(own)))
    allspeeds = np.concatenate(speeds)
    d_lo, d_hi = DEFAULT_SPEED_LIMITS_KT
    limits = (min(d_lo, math.floor(allspeeds.min())), max(d_hi, math.ceil(allspeeds.max())))
    scenario = Scenario(label, sector.radius_nm, tuple(aircraft), speed_limits_kt=limits)
    dropped = tuple(mismatched + overlaps + imminent)
    return Window(scenario, t1, sector, recorded, tuple(flights), dropped, limits != DEFAULT_SPEED_LIMITS_KT,
                  vectors.source, end=t2, non_cooperative=float(non_cooperative), seed=int(seed),
                  exit_gate_nm=gate)


def exit_gate(value, radius_nm: float) -> float | None:
    """A window's exit gate half-width: None for None or 0, else a finite number of nm in (0, ``radius_nm``]
    (ConfigError otherwise)."""
    if value is None:
        return None
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not 0.0 <= value <= radius_nm:
        raise ConfigError(f"exit gate must be a number of nm in [0, {radius_nm:g}] (0: none), got {value!r:.60}")
    return float(value) or None


def _closest_after(route: np.ndarray, other: np.ndarray, t_in: float, minutes: float) -> tuple[float, float]:
    """Closest approach of two recorded routes (rows ``[t_min, x, y, ...]``, times from T1) while both are
    in the air within ``[t_in, t_in + minutes]``, both interpolated every second: ``(distance_nm,
    t_min)``, ``(inf, t_in)`` when they share no such time."""
    lo = max(t_in, route[0, 0], other[0, 0])
    hi = min(t_in + minutes, route[-1, 0], other[-1, 0])
    if hi < lo:
        return math.inf, t_in
    t = np.linspace(lo, hi, max(2, int(round((hi - lo) * 60.0)) + 1))
    d = np.hypot(np.interp(t, route[:, 0], route[:, 1]) - np.interp(t, other[:, 0], other[:, 1]),
                 np.interp(t, route[:, 0], route[:, 2]) - np.interp(t, other[:, 0], other[:, 2]))
    k = int(np.argmin(d))
    return float(d[k]), float(t[k])


def _stay_ids(flights: list) -> list[str]:
    """Ids of the stays: the callsign when one flight alone has it, else the icao24; a flight's
    second stay and later get ``-2``, ``-3``, ... (so do stays of two flights with one name)."""
    calls = {}
    for f in flights:
        calls.setdefault(f.callsign, set()).add(f.icao24)
    ids, seen = [], set()
    for f in flights:
        base = f.callsign if f.callsign and len(calls[f.callsign]) == 1 else f.icao24
        name, n = base, 2
        while name in seen:
            name, n = f"{base}-{n}", n + 1
        seen.add(name)
        ids.append(name)
    return ids


__all__ = ["EXIT_GATE_NM", "FlightStay", "GRID_MIN", "MIN_STAY_MIN", "Window", "exit_gate", "scenario_track",
           "take_window", "window_name"]
