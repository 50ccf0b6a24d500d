"""One scenario from a recording: the aircraft in level flight inside a layer and a workspace at a time.

At the snapshot time ``at`` every flight recorded at that instant is interpolated (linearly
between its two samples around ``at``; a flight is a run of one icao24's samples with no gap over
:data:`MAX_GAP_S`). It becomes an aircraft of the scenario if it is

* in level flight: ``|vertical_rate| <= max_vertical_rate_fpm`` (500 ft/min; without a
  ``vertical_rate`` column, the rate between its two samples around ``at``),
* inside the layer: altitude within ``[100 FL_LO - 200 ft, 100 FL_HI + 200 ft]`` (the 200 ft
  allow for the altitude an aircraft holds at its assigned level), and
* inside the workspace: its protected disc strictly inside the disc of radius ``radius_nm``
  around the centre, in the plane of :class:`~nftorch.adsb.project.SectorPlane`.

Start: the interpolated position, heading (from the track, see ``project``) and speed (the ground
speed, taken as airspeed: no wind). Destination: where the flight really was ``horizon_min``
minutes later, or its last recorded sample before it left the layer, left the workspace or its
recording ended, whichever comes first; the destination heading is its recorded track there.
Its recorded trajectory from ``at`` to there is kept (:class:`Snapshot.recorded`).

A flight whose recorded positions do not move as its ground speed says (over a recorded route of
at least a minute, the straight distance covered differs from the mean recorded ground speed times
the time by more than :data:`MAX_SPEED_MISMATCH` of it: a frozen or jumping position) is
dropped with an :class:`ADSBWarning` naming it.

Two aircraft whose protected discs overlap at the start (in the air they are vertically
separated, the plane cannot be) cannot both be in a scenario: one of each such pair is dropped,
keeping aircraft in order of id, with an :class:`ADSBWarning` listing who and why. So is one of each
pair whose *recorded* positions come that close within the first ``Sector.min_lead_min`` minutes
(default :data:`MIN_LEAD_MIN`): such a pair passes above or below each other in the air, and
flattened into one plane it is a loss of separation within seconds that no resolver can avoid by a
turn (on the Swiss sample, BlueSky MVP's only losses of separation were three such pairs,
docs/model.md). ``min_lead_min = 0`` keeps them.

Speeds: the scenario's envelope ``speed_limits_kt`` is the default [366, 540] kt, widened (to
whole knots) just enough to hold every speed its aircraft were recorded at from the start to the
destination, so that the recorded flight is inside the envelope it is compared in; the widening is
in :attr:`Snapshot.envelope_widened` and the metadata. (Clipping the start speeds instead would
start the aircraft at speeds they did not fly.)
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, ScenarioError
from ..scenario import DEFAULT_RADIUS_NM, DEFAULT_SPEED_LIMITS_KT, Aircraft, Scenario
from .project import SectorPlane
from .read import StateVectors

#: a flight ends at a gap between two of its samples longer than this (s)
MAX_GAP_S = 120.0
#: level flight: at most this vertical rate (ft/min)
MAX_VERTICAL_RATE_FPM = 500.0
#: the layer's altitude band extends this far beyond its flight levels (ft)
LEVEL_TOLERANCE_FT = 200.0
#: a recording is inconsistent when its positions move this fraction slower or faster than its ground speed
MAX_SPEED_MISMATCH = 0.25
#: pairs whose recorded positions come within the protected distance this soon are dropped (min)
MIN_LEAD_MIN = 1.0


class NoAircraftError(ScenarioError):
    """No aircraft qualifies for a snapshot (none in level flight in the layer and workspace, or none
    with a consistent recording)."""


class ADSBWarning(UserWarning):
    """Recorded aircraft left out of a scenario (the message lists them and why)."""


@dataclass(frozen=True)
class Sector:
    """Where and what to take: the plane, the workspace radius, the layer and the horizon."""

    plane: SectorPlane
    radius_nm: float = 300.0
    layer_fl: tuple[int, int] = (340, 380)
    horizon_min: float = 30.0
    protected_radius_nm: float = DEFAULT_RADIUS_NM
    max_vertical_rate_fpm: float = MAX_VERTICAL_RATE_FPM
    min_lead_min: float = MIN_LEAD_MIN

    def __post_init__(self) -> None:
        lo, hi = self.layer_fl
        if not (0 <= lo <= hi <= 1000):
            raise ConfigError(f"layer must be two flight levels 0 <= FL_LO <= FL_HI <= 1000, got FL{lo} FL{hi}")
        if not (math.isfinite(self.radius_nm) and self.radius_nm > self.protected_radius_nm):
            raise ConfigError(f"radius must be a number of nm larger than the protected radius "
                              f"{self.protected_radius_nm:g} nm, got {self.radius_nm}")
        if not (math.isfinite(self.horizon_min) and self.horizon_min > 0):
            raise ConfigError(f"horizon must be a positive number of minutes, got {self.horizon_min}")
        if not (math.isfinite(self.min_lead_min) and self.min_lead_min >= 0):
            raise ConfigError(f"min lead must be a number of minutes >= 0, got {self.min_lead_min}")

    @property
    def altitude_band_ft(self) -> tuple[float, float]:
        lo, hi = self.layer_fl
        return 100.0 * lo - LEVEL_TOLERANCE_FT, 100.0 * hi + LEVEL_TOLERANCE_FT

    def describe(self) -> str:
        lo, hi = self.layer_fl
        return (f"level flight in FL{lo:03d}-FL{hi:03d} within {self.radius_nm:g} nm of "
                f"({self.plane.lat_deg:.4f}, {self.plane.lon_deg:.4f})")


@dataclass(frozen=True)
class FlightInfo:
    """Where an aircraft of a snapshot comes from in the recording."""

    id: str
    icao24: str
    callsign: str
    altitude_ft: float
    destination_reason: str  # "horizon", "left layer", "left workspace", "recording ends"
    destination_min: float  # minutes after the snapshot


@dataclass
class Snapshot:
    """A scenario taken from a recording, with the recorded flights it came from.

    ``recorded``: ``{id: (n, 5) [t_min, x_nm, y_nm, heading_deg, speed_kt]}``, minutes from the
    snapshot time, from the start to the destination (the columns of ``trajectory.csv``).
    """

    scenario: Scenario
    time: object  # pandas Timestamp (UTC)
    sector: Sector
    recorded: dict[str, np.ndarray]
    flights: tuple[FlightInfo, ...]
    dropped: tuple[str, ...] = ()
    envelope_widened: bool = False
    source: str = ""
    paths: dict = field(default_factory=dict)  # "scenario", "recorded", "metadata" once written

    def metadata(self) -> dict:
        lo, hi = self.sector.layer_fl
        return {
            "source": self.source, "time_utc": self.time.isoformat(), "scenario": self.scenario.name,
            "center_lat_deg": self.sector.plane.lat_deg, "center_lon_deg": self.sector.plane.lon_deg,
            "projection": "azimuthal equidistant (pyproj, WGS84), x east, y north, nm",
            "workspace_radius_nm": self.sector.radius_nm, "layer_fl": [lo, hi],
            "horizon_min": self.sector.horizon_min, "min_lead_min": self.sector.min_lead_min,
            "speed_limits_kt": list(self.scenario.speed_limits_kt),
            "envelope_widened": self.envelope_widened,
            "aircraft": [vars(f) for f in self.flights], "dropped": list(self.dropped),
        }


@dataclass
class _Flight:
    """One flight's samples: times (s since epoch), planar position, heading, speed, altitude."""

    icao24: str
    callsign: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    alt: np.ndarray
    vrate: np.ndarray


class Recording:
    """A recording's flights in one sector's plane, ready for snapshots at any time."""

    def __init__(self, vectors: StateVectors, plane: SectorPlane) -> None:
        d = vectors.data
        self.vectors, self.plane = vectors, plane
        t = d["timestamp"].astype("int64").to_numpy() / 1e9
        x, y = plane.xy_nm(d["latitude"].to_numpy(), d["longitude"].to_numpy())
        heading = plane.heading_deg(d["latitude"].to_numpy(), d["longitude"].to_numpy(), d["track"].to_numpy())
        icao = d["icao24"].to_numpy(dtype=object)
        new = np.ones(len(d), dtype=bool)
        new[1:] = (icao[1:] != icao[:-1]) | (np.diff(t) > MAX_GAP_S)
        keep = np.ones(len(d), dtype=bool)
        keep[1:] = ~((icao[1:] == icao[:-1]) & (np.diff(t) == 0))  # duplicate times: the first row counts
        starts = np.flatnonzero(new)
        ends = np.append(starts[1:], len(d))
        cols = {k: d[k].to_numpy() for k in ("callsign", "altitude", "groundspeed", "vertical_rate")}
        self.flights: list[_Flight] = []
        for a, b in zip(starts, ends):
            s = slice(a, b)
            m = keep[s]
            self.flights.append(_Flight(
                icao24=str(icao[a]), callsign=_callsign(cols["callsign"][s]), t=t[s][m], x=x[s][m], y=y[s][m],
                heading=heading[s][m], speed=cols["groundspeed"][s][m].astype(float),
                alt=cols["altitude"][s][m].astype(float), vrate=cols["vertical_rate"][s][m].astype(float)))
        self.first = np.array([f.t[0] for f in self.flights])
        self.last = np.array([f.t[-1] for f in self.flights])


def _callsign(values: np.ndarray) -> str:
    names = [v for v in values if isinstance(v, str) and v]
    return max(sorted(set(names)), key=names.count) if names else ""  # the most frequent, ties by name


def _lerp_state(f: _Flight, k: int, w: float) -> tuple[float, float, float, float, float]:
    """``(x, y, heading, speed, alt)`` a fraction ``w`` of the way from sample k to k + 1."""
    if w == 0.0:
        return f.x[k], f.y[k], f.heading[k], f.speed[k], f.alt[k]
    dh = (f.heading[k + 1] - f.heading[k] + 180.0) % 360.0 - 180.0
    return (f.x[k] + w * (f.x[k + 1] - f.x[k]), f.y[k] + w * (f.y[k + 1] - f.y[k]),
            (f.heading[k] + w * dh) % 360.0, f.speed[k] + w * (f.speed[k + 1] - f.speed[k]),
            f.alt[k] + w * (f.alt[k + 1] - f.alt[k]))


def _locate(f: _Flight, t: float) -> tuple[int, float]:
    """Sample index k and fraction w in [0, 1) with ``t`` between samples k and k + 1."""
    k = int(np.searchsorted(f.t, t, side="right")) - 1
    if k >= len(f.t) - 1:
        return len(f.t) - 1, 0.0
    return k, float((t - f.t[k]) / (f.t[k + 1] - f.t[k]))


def _vertical_rate(f: _Flight, k: int, w: float) -> float:
    if np.isfinite(f.vrate[k]) and (w == 0.0 or np.isfinite(f.vrate[k + 1])):
        return float(f.vrate[k] if w == 0.0 else f.vrate[k] + w * (f.vrate[k + 1] - f.vrate[k]))
    a, b = (k, k + 1) if k + 1 < len(f.t) else (k - 1, k)
    if a < 0:
        return 0.0
    return float((f.alt[b] - f.alt[a]) / ((f.t[b] - f.t[a]) / 60.0))


def _route(f: _Flight, t0: float, start: tuple, sector: Sector) -> tuple[np.ndarray, str]:
    """The recorded track from ``t0`` to the destination: ``(n, 5)`` rows and the reason it ends."""
    lo, hi = sector.altitude_band_ft
    limit = sector.radius_nm - sector.protected_radius_nm
    t_end = t0 + 60.0 * sector.horizon_min
    rows = [(0.0,) + tuple(start[:4])]

    def leaves(x: float, y: float, alt: float) -> str | None:
        if not math.hypot(x, y) < limit:
            return "left workspace"
        return None if lo <= alt <= hi else "left layer"

    k = int(np.searchsorted(f.t, t0, side="right"))
    while k < len(f.t) and f.t[k] <= t_end:
        reason = leaves(f.x[k], f.y[k], f.alt[k])
        if reason:
            return np.array(rows), reason
        rows.append(((f.t[k] - t0) / 60.0, f.x[k], f.y[k], f.heading[k], f.speed[k]))
        k += 1
    if rows[-1][0] >= sector.horizon_min - 1e-9:
        return np.array(rows), "horizon"
    if k == len(f.t):
        return np.array(rows), "recording ends"
    x, y, h, v, alt = _lerp_state(f, *_locate(f, t_end))
    reason = leaves(x, y, alt)
    if reason:
        return np.array(rows), reason
    rows.append((sector.horizon_min, x, y, h, v))
    return np.array(rows), "horizon"


def _speed_mismatch(route: np.ndarray) -> tuple[float, float] | None:
    """``(speed the positions move at, mean recorded ground speed)`` in kt if they disagree."""
    minutes = route[-1, 0] - route[0, 0]
    if minutes < 1.0:
        return None
    moved = math.hypot(route[-1, 1] - route[0, 1], route[-1, 2] - route[0, 2]) / minutes * 60.0
    stated = float(route[:, 4].mean())
    return (moved, stated) if abs(moved - stated) > MAX_SPEED_MISMATCH * stated else None


def _closest_recorded(a: np.ndarray, b: np.ndarray, minutes: float) -> tuple[float, float]:
    """``(distance_nm, t_min)`` of the closest approach of two recorded routes (``[t_min, x, y, ...]``
    rows from the snapshot time) over their first ``minutes``, both linearly interpolated every second;
    ``(inf, 0)`` when they share no such time."""
    if minutes <= 0:
        return math.inf, 0.0
    end = min(minutes, a[-1, 0], b[-1, 0])  # routes start at t = 0
    t = np.linspace(0.0, end, max(2, int(round(end * 60.0)) + 1))
    d = np.hypot(np.interp(t, a[:, 0], a[:, 1]) - np.interp(t, b[:, 0], b[:, 1]),
                 np.interp(t, a[:, 0], a[:, 2]) - np.interp(t, b[:, 0], b[:, 2]))
    k = int(np.argmin(d))
    return float(d[k]), float(t[k])


def _altitudes(start_j: tuple, start_i: tuple) -> str:
    """The two start altitudes of a left-out pair, for its warning."""
    return f"{start_j[4]:.0f} ft vs {start_i[4]:.0f} ft"


def _unique_ids(chosen: list[_Flight]) -> list[str]:
    calls = [f.callsign for f in chosen]
    ids = []
    for f in chosen:
        base = f.callsign if f.callsign and calls.count(f.callsign) == 1 else f.icao24
        name, n = base, 2
        while name in ids:
            name, n = f"{base}-{n}", n + 1
        ids.append(name)
    return ids


def take_snapshot(recording: Recording, at, sector: Sector, name: str | None = None) -> Snapshot:
    """The scenario of ``recording`` at ``at`` (a pandas Timestamp, UTC) in ``sector``.

    ScenarioError if ``at`` lies outside the recording or no aircraft qualifies (the message names
    the source, the time and the selection); ADSBWarning if overlapping aircraft are dropped.
    """
    vectors = recording.vectors
    t0 = at.value / 1e9
    first, last = vectors.span
    when = at.strftime("%Y-%m-%dT%H:%M:%SZ")
    if not first.value / 1e9 <= t0 <= last.value / 1e9:
        raise ScenarioError(f"{vectors.source}: time {when} is outside the recording "
                            f"({first:%Y-%m-%dT%H:%M:%SZ} to {last:%Y-%m-%dT%H:%M:%SZ})")
    lo, hi = sector.altitude_band_ft
    limit = sector.radius_nm - sector.protected_radius_nm
    chosen: list[tuple[_Flight, tuple, np.ndarray, str]] = []
    for i in np.flatnonzero((recording.first <= t0) & (recording.last >= t0)):
        f = recording.flights[i]
        k, w = _locate(f, t0)
        start = _lerp_state(f, k, w)
        x, y, _, _, alt = start
        if not (lo <= alt <= hi and math.hypot(x, y) < limit):
            continue
        if abs(_vertical_rate(f, k, w)) > sector.max_vertical_rate_fpm:
            continue
        route, reason = _route(f, t0, start, sector)
        chosen.append((f, start, route, reason))
    if not chosen:
        raise NoAircraftError(f"{vectors.source}: no aircraft at {when} in {sector.describe()}")
    ids = _unique_ids([c[0] for c in chosen])
    label = name or f"{vectors.name}-{at.strftime('%Y%m%dT%H%M' + ('%S' if at.second else '') + 'Z')}"
    order, dropped = [], []
    for j in sorted(range(len(chosen)), key=lambda j: ids[j]):
        bad = _speed_mismatch(chosen[j][2])
        if bad:
            dropped.append(f"{ids[j]} (inconsistent recording: positions move at {bad[0]:.0f} kt, "
                           f"ground speed {bad[1]:.0f} kt)")
        else:
            order.append(j)
    if dropped:
        warnings.warn(f"{label}: dropped {len(dropped)} aircraft whose recorded positions disagree with their "
                      f"ground speed: {', '.join(dropped)}", ADSBWarning, stacklevel=2)
    if not order:
        raise NoAircraftError(f"{vectors.source}: no aircraft with a consistent recording at {when} in "
                            f"{sector.describe()}")
    kept: list[int] = []
    overlaps: list[str] = []
    imminent: list[str] = []
    contact = 2.0 * sector.protected_radius_nm
    for j in order:
        xj, yj = chosen[j][1][:2]
        clash = [i for i in kept if math.hypot(chosen[i][1][0] - xj, chosen[i][1][1] - yj) <= contact]
        if clash:
            i = clash[0]
            d = math.hypot(chosen[i][1][0] - xj, chosen[i][1][1] - yj)
            overlaps.append(f"{ids[j]} ({d:.2f} nm from {ids[i]}; {_altitudes(chosen[j][1], chosen[i][1])})")
            continue
        soon = [(i, *_closest_recorded(chosen[i][2], chosen[j][2], sector.min_lead_min)) for i in kept]
        soon = [c for c in soon if c[1] <= contact]
        if soon:
            i, d, t = min(soon, key=lambda c: c[2])
            imminent.append(f"{ids[j]} ({d:.2f} nm from {ids[i]} at {t:.2f} min; "
                            f"{_altitudes(chosen[j][1], chosen[i][1])})")
            continue
        kept.append(j)
    if overlaps:
        warnings.warn(f"{label}: dropped {len(overlaps)} aircraft whose protected zones overlap another's at the "
                      f"start (vertically separated in the recording): {', '.join(overlaps)}", ADSBWarning,
                      stacklevel=2)
    if imminent:
        warnings.warn(f"{label}: dropped {len(imminent)} aircraft whose recorded positions come within "
                      f"{contact:g} nm of another's in the first {sector.min_lead_min:g} min (vertically separated "
                      f"in the recording; flattened, a loss of separation no turn avoids): {', '.join(imminent)}",
                      ADSBWarning, stacklevel=2)
    dropped += overlaps + imminent
    recorded, flights, aircraft = {}, [], []
    all_speeds = []
    for j in kept:
        f, start, route, reason = chosen[j]
        recorded[ids[j]] = route
        all_speeds.append(route[:, 4])
        end = route[-1]
        aircraft.append(Aircraft(ids[j], float(start[0]), float(start[1]), float(start[2]), float(start[3]),
                                 float(end[1]), float(end[2]), float(end[3]), sector.protected_radius_nm))
        flights.append(FlightInfo(ids[j], f.icao24, f.callsign, round(float(start[4]), 1), reason,
                                  round(float(end[0]), 4)))
    speeds = np.concatenate(all_speeds)
    d_lo, d_hi = DEFAULT_SPEED_LIMITS_KT
    limits = (min(d_lo, math.floor(speeds.min())), max(d_hi, math.ceil(speeds.max())))
    scenario = Scenario(label, sector.radius_nm, tuple(aircraft), speed_limits_kt=limits)
    return Snapshot(scenario, at, sector, recorded, tuple(flights), tuple(dropped),
                    limits != DEFAULT_SPEED_LIMITS_KT, vectors.source)
