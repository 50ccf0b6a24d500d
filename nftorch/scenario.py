"""Scenarios: aircraft, their destinations and the circular workspace they fly in.

Interface units only (see :mod:`nftorch.units`): nm, kt, headings in degrees, mathematical
convention (counter-clockwise from +x = east). The workspace is the disc of radius
``workspace_radius_nm`` centred on the origin.

JSON format (``load_scenario`` / ``Scenario.save``), exactly these keys::

    {"name": "paper3", "workspace_radius_nm": 300.0, "speed_limits_kt": [366.0, 540.0],
     "aircraft": [{"id": "AC1", "x_nm": 0.0, "y_nm": 200.0, "heading_deg": 270.0,
                   "speed_kt": 454.0, "dest_x_nm": 0.0, "dest_y_nm": -200.0,
                   "dest_heading_deg": 270.0, "radius_nm": 2.5}]}

``speed_limits_kt`` defaults to ``[366, 540]``; per aircraft, ``dest_heading_deg`` defaults to the
bearing from start to destination (or the initial heading if they coincide) and ``radius_nm`` (the
protected radius r_i; aircraft i and j must stay ``r_i + r_j`` apart) to 2.5. Optional, at the top
level or per aircraft (which wins): ``accel_limit_kt_s``, the vehicle's longitudinal acceleration
limit in kt per second (default: the model's, :attr:`~nftorch.simulation.ModelConfig.accel_limit_kt_s`). Headings are kept as
given (any finite number). A scenario is refused with :class:`ScenarioError` if a protected disc
at a start or destination is not strictly inside the workspace, or protected discs overlap at the
start. Destinations may coincide; start may equal destination. Optional per aircraft: ``type``, its
ICAO aircraft type for the fuel model (:mod:`nftorch.fuel`), a non-empty string; absent means
:data:`DEFAULT_AIRCRAFT_TYPE` (A320).

Entries over time (optional per aircraft): ``enter_min``, the time in minutes at which the aircraft
enters the air at its start state (a finite number >= 0, default 0: in the air from the start), and
``cooperative`` (a JSON boolean, default true: it flies the ground's plans; false: it flies its own
route whatever the others do). Before its entry an aircraft is not in the air: not simulated, not
sensed, not counted (docs/model.md, "Entries over time"). Since aircraft entering at different times
are never in the air together at their starts, protected discs at the start are checked for overlap
only between aircraft with the same ``enter_min``. ``Scenario.to_dict`` writes the two keys only when
they differ from their defaults, so a closed encounter (everyone at 0, all cooperative) is written,
and digested, as before.

Recorded tracks (optional per aircraft, only with ``"cooperative": false``): ``track``, a list of
samples ``[t_min, x_nm, y_nm]`` or, with the recorded velocity, ``[t_min, x_nm, y_nm, heading_deg,
speed_kt]`` (all samples of a track alike; times on the scenario's clock, strictly increasing, the
first at or after ``enter_min``, at the start if at ``enter_min``; the last at the destination, within
:data:`TRACK_TOLERANCE_NM`; every sample strictly inside the workspace). The aircraft then flies that
track whatever the others do: from its start at ``enter_min`` through the samples, at the linear
interpolation of the time (heading and speed interpolated too, or, without them, each segment's
direction and length over duration), and arrives at the destination at the end of the track
(docs/model.md, "Non-cooperative aircraft"). ``nftorch import-adsb --from --to --non-cooperative F``
writes one per non-cooperative aircraft (its recorded samples of its stay, with their velocity).
``Scenario.save`` writes each sample on one line.

Built-ins (usable by name in :func:`resolve_scenario`): ``paper3``, ``paper6``, ``ring-N``
(:func:`ring`), ``random-N-sSEED`` (:func:`random_encounter`), ``traffic-N-sSEED``
(:func:`traffic_encounter`), ``super-N`` (BlueSky's ``SYN SUPER``, :mod:`nftorch.bsky.super`) and
``flow-D-sSEED[-ncP]`` (the steady flow with entries over time, :mod:`nftorch.flow`).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import numbers
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from .errors import ScenarioError
from .flow import FLOW_NAME
from .units import NOMINAL_SPEED_KT, deg_to_rad

MAX_WORKSPACE_NM = 1e5
MAX_SPEED_KT = 5000.0
MAX_AIRCRAFT = 1000
MAX_FILE_BYTES = 10 * 1024 * 1024
DEFAULT_SPEED_LIMITS_KT = (366.0, 540.0)
DEFAULT_RADIUS_NM = 2.5

_AC_REQUIRED = ("id", "x_nm", "y_nm", "heading_deg", "speed_kt", "dest_x_nm", "dest_y_nm")
_AC_KEYS = _AC_REQUIRED + ("dest_heading_deg", "radius_nm", "accel_limit_kt_s", "type", "enter_min",
                           "cooperative", "track", "exit_gate_nm")
#: keys of an aircraft that are not numbers (validated by ``Aircraft`` itself)
_AC_NON_REAL = ("accel_limit_kt_s", "type", "cooperative", "track", "exit_gate_nm")
#: optional keys of an aircraft and the defaults at which ``Aircraft.to_dict`` leaves them out
_AC_DEFAULTS = {"accel_limit_kt_s": None, "type": None, "enter_min": 0.0, "cooperative": True, "track": None,
                "exit_gate_nm": None}
#: how far (nm) a track's sample at ``enter_min`` may be from the start, and its last from the destination
TRACK_TOLERANCE_NM = 1e-5
#: the most samples one aircraft's track may have
MAX_TRACK_SAMPLES = 100000
_TOP_REQUIRED = ("name", "workspace_radius_nm", "aircraft")
_TOP_KEYS = ("name", "workspace_radius_nm", "speed_limits_kt", "accel_limit_kt_s", "aircraft")
#: the largest longitudinal acceleration limit a scenario may set (kt/s)
MAX_ACCEL_KT_S = 100.0
#: the aircraft type of an aircraft whose ``type`` is None (the fuel model's, :mod:`nftorch.fuel`)
DEFAULT_AIRCRAFT_TYPE = "A320"


def _exit_gate(value: Any, where: str) -> float | None:
    """An exit gate's half-width: None, or a positive finite number of nm up to the workspace limit."""
    if value is None:
        return None
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not 0.0 < value <= MAX_WORKSPACE_NM:
        raise ScenarioError(f"{where}: exit_gate_nm must be null or a number of nm in (0, {MAX_WORKSPACE_NM:g}], "
                            f"got {value!r:.60}")
    return float(value)


def _real(value: Any, where: str, key: str) -> float:
    """``value`` as a finite float, or ScenarioError naming ``where`` and ``key``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ScenarioError(f"{where}: {key} must be a number, got {type(value).__name__} {value!r:.60}")
    try:
        result = float(value)
    except (OverflowError, ValueError, TypeError):
        raise ScenarioError(f"{where}: {key} is not representable as a float") from None
    if not math.isfinite(result):
        raise ScenarioError(f"{where}: {key} must be finite, got {result}")
    return result


def _accel_limit(value: Any, where: str) -> float | None:
    """An acceleration limit (kt/s) in (0, MAX_ACCEL_KT_S], or None."""
    if value is None:
        return None
    v = _real(value, where, "accel_limit_kt_s")
    if not 0.0 < v <= MAX_ACCEL_KT_S:
        raise ScenarioError(f"{where}: accel_limit_kt_s must be in (0, {MAX_ACCEL_KT_S:g}] kt/s, got {v}")
    return v


def _aircraft_type(value: Any, where: str) -> str | None:
    """An aircraft type: a non-empty string (surrounding blanks dropped), or None."""
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip():
        raise ScenarioError(f"{where}: type must be a non-empty string (an ICAO type such as "
                            f"{DEFAULT_AIRCRAFT_TYPE!r}), got {value!r:.60}")
    return value.strip()


def _enter_min(value: float, where: str) -> float:
    """An entry time (minutes, already a finite float): >= 0, -0.0 read as 0."""
    if not value >= 0.0:
        raise ScenarioError(f"{where}: enter_min must be >= 0 minutes, got {value}")
    return value + 0.0


def _cooperative(value: Any, where: str) -> bool:
    """A cooperative flag: a boolean (JSON true / false)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ScenarioError(f"{where}: cooperative must be a boolean (true or false), got "
                            f"{type(value).__name__} {value!r:.60}")
    return bool(value)


def _track(value: Any, where: str, ac: "Aircraft") -> tuple[tuple[float, ...], ...] | None:
    """A recorded track: ``[[t_min, x_nm, y_nm(, heading_deg, speed_kt)], ...]`` as a tuple of float
    tuples, or None (module docstring); ScenarioError on one line naming the first bad sample otherwise."""
    if value is None:
        return None
    if ac.cooperative:
        raise ScenarioError(f"{where}: track needs cooperative: false (a cooperative aircraft flies the ground's "
                            f"plans, not a recorded track)")
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)) or not value:
        raise ScenarioError(f"{where}: track must be a non-empty list of [t_min, x_nm, y_nm] or [t_min, x_nm, y_nm, "
                            f"heading_deg, speed_kt] samples, got {type(value).__name__} {value!r:.60}")
    if len(value) > MAX_TRACK_SAMPLES:
        raise ScenarioError(f"{where}: track has {len(value)} samples, at most {MAX_TRACK_SAMPLES} supported")
    rows: list[tuple[float, ...]] = []
    for i, sample in enumerate(value):
        width = len(rows[0]) if rows else None
        if (isinstance(sample, (str, bytes)) or not isinstance(sample, (list, tuple))
                or len(sample) not in ((3, 5) if width is None else (width,))):
            form = ("[t_min, x_nm, y_nm] or [t_min, x_nm, y_nm, heading_deg, speed_kt]" if width is None
                    else f"{width} numbers, as track[0]")
            raise ScenarioError(f"{where}: track[{i}] must be {form}, got {sample!r:.60}")
        row = tuple(_real(v, where, f"track[{i}][{k}]") for k, v in enumerate(sample))
        if rows and not row[0] > rows[-1][0]:
            raise ScenarioError(f"{where}: track times must increase: track[{i}] at {row[0]} min is not after "
                                f"track[{i - 1}] at {rows[-1][0]} min")
        if len(row) == 5 and not 0.0 <= row[4] <= MAX_SPEED_KT:
            raise ScenarioError(f"{where}: track[{i}] speed_kt must be in [0, {MAX_SPEED_KT:g}] kt, got {row[4]}")
        rows.append(row)
    t0, x0, y0 = rows[0][:3]
    if not t0 >= ac.enter_min:
        raise ScenarioError(f"{where}: track starts at {t0} min, before enter_min {ac.enter_min} min")
    if t0 == ac.enter_min and not math.hypot(x0 - ac.x_nm, y0 - ac.y_nm) <= TRACK_TOLERANCE_NM:
        raise ScenarioError(f"{where}: track[0] at enter_min is at ({x0}, {y0}) nm, not at the start "
                            f"({ac.x_nm}, {ac.y_nm}) nm")
    x1, y1 = rows[-1][1:3]
    if not math.hypot(x1 - ac.dest_x_nm, y1 - ac.dest_y_nm) <= TRACK_TOLERANCE_NM:
        raise ScenarioError(f"{where}: the track's last sample ({x1}, {y1}) nm is not the destination "
                            f"({ac.dest_x_nm}, {ac.dest_y_nm}) nm (a track ends where the aircraft leaves)")
    return tuple(rows)


def _bearing_deg(dx: float, dy: float) -> float:
    """Bearing of ``(dx, dy)`` in degrees in [0, 360), mathematical convention."""
    b = math.degrees(math.atan2(dy, dx)) % 360.0
    return 0.0 if b >= 360.0 else b


def _label(ac_id: Any, index: int | None = None) -> str:
    if isinstance(ac_id, str) and ac_id.strip():
        return f"aircraft {ac_id!r:.80}"
    return f"aircraft[{index}]" if index is not None else "aircraft (invalid id)"


def _check_keys(d: Mapping, required: tuple, allowed: tuple, where: str) -> None:
    for key in d:
        if key not in allowed:
            raise ScenarioError(f"{where}: unknown key {key!r:.60} (allowed: {', '.join(allowed)})")
    for key in required:
        if key not in d:
            raise ScenarioError(f"{where}: missing key {key!r}")


@dataclass(frozen=True)
class Aircraft:
    """One aircraft: start state, destination pose and protected radius (interface units); ``type``, its
    ICAO aircraft type for the fuel model (None: :data:`DEFAULT_AIRCRAFT_TYPE`); ``enter_min``, when it
    enters the air at its start state (minutes, >= 0); ``cooperative``, whether it flies the ground's
    plans (False: it flies its own route whatever the others do); ``track``, a non-cooperative aircraft's
    recorded track, ``((t_min, x_nm, y_nm[, heading_deg, speed_kt]), ...)`` (None: it flies straight at
    its destination); ``exit_gate_nm``, the half-width of its exit gate: it has also arrived when it
    passes abeam its destination (the line through it across the destination heading) within this
    distance of it, as an aircraft leaving a sector is handed over at its boundary (None: only within
    the arrival radius of the destination point)."""

    id: str
    x_nm: float
    y_nm: float
    heading_deg: float
    speed_kt: float
    dest_x_nm: float
    dest_y_nm: float
    dest_heading_deg: float
    radius_nm: float = DEFAULT_RADIUS_NM
    accel_limit_kt_s: float | None = None
    type: str | None = None
    enter_min: float = 0.0
    cooperative: bool = True
    track: tuple[tuple[float, ...], ...] | None = None
    exit_gate_nm: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id.strip():
            raise ScenarioError(f"aircraft id must be a non-empty string, got {self.id!r:.60}")
        where = _label(self.id)
        for f in dataclasses.fields(self)[1:]:
            if f.name not in _AC_NON_REAL:
                object.__setattr__(self, f.name, _real(getattr(self, f.name), where, f.name))
        object.__setattr__(self, "accel_limit_kt_s", _accel_limit(self.accel_limit_kt_s, where))
        object.__setattr__(self, "type", _aircraft_type(self.type, where))
        object.__setattr__(self, "enter_min", _enter_min(self.enter_min, where))
        object.__setattr__(self, "cooperative", _cooperative(self.cooperative, where))
        object.__setattr__(self, "track", _track(self.track, where, self))
        object.__setattr__(self, "exit_gate_nm", _exit_gate(self.exit_gate_nm, where))
        if not 0.0 < self.speed_kt <= MAX_SPEED_KT:
            raise ScenarioError(f"{where}: speed_kt must be in (0, {MAX_SPEED_KT:g}] kt, got {self.speed_kt}")
        if not 0.0 < self.radius_nm <= MAX_WORKSPACE_NM:
            raise ScenarioError(f"{where}: radius_nm must be in (0, {MAX_WORKSPACE_NM:g}] nm, got {self.radius_nm}")

    @classmethod
    def from_dict(cls, d: Any, index: int | None = None) -> "Aircraft":
        """Build from a JSON-style dict; ``index`` names the aircraft if its id is unusable."""
        if not isinstance(d, Mapping):
            raise ScenarioError(f"{_label(None, index)}: must be an object, got {type(d).__name__}")
        where = _label(d.get("id"), index)
        _check_keys(d, _AC_REQUIRED, _AC_KEYS, where)
        if not isinstance(d["id"], str) or not d["id"].strip():
            raise ScenarioError(f"{where}: id must be a non-empty string, got {d['id']!r:.60}")
        vals = {k: d[k] if k in _AC_NON_REAL else _real(d[k], where, k) for k in _AC_KEYS[1:] if k in d}
        if "dest_heading_deg" not in vals:
            dx, dy = vals["dest_x_nm"] - vals["x_nm"], vals["dest_y_nm"] - vals["y_nm"]
            vals["dest_heading_deg"] = _bearing_deg(dx, dy) if (dx or dy) else vals["heading_deg"]
        return cls(id=d["id"], **vals)

    def to_dict(self) -> dict[str, Any]:
        """JSON-style dict with every key (``accel_limit_kt_s``, ``type``, ``enter_min``, ``cooperative`` and
        ``track`` only when they differ from their defaults; a track as a list of ``[t, x, y]`` lists)."""
        d = dataclasses.asdict(self)
        for key, default in _AC_DEFAULTS.items():
            if d[key] == default and type(d[key]) is type(default):
                del d[key]
        if "track" in d:
            d["track"] = [list(row) for row in d["track"]]
        return d


@dataclass(frozen=True)
class Scenario:
    """A named set of aircraft in a workspace disc of radius ``workspace_radius_nm`` (validated)."""

    name: str
    workspace_radius_nm: float
    aircraft: tuple[Aircraft, ...]
    speed_limits_kt: tuple[float, float] = DEFAULT_SPEED_LIMITS_KT
    accel_limit_kt_s: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "accel_limit_kt_s", _accel_limit(self.accel_limit_kt_s, "scenario"))
        if not isinstance(self.name, str):
            raise ScenarioError(f"name must be a string, got {type(self.name).__name__}")
        R = _real(self.workspace_radius_nm, "scenario", "workspace_radius_nm")
        if not 0.0 < R <= MAX_WORKSPACE_NM:
            raise ScenarioError(f"workspace_radius_nm must be in (0, {MAX_WORKSPACE_NM:g}] nm, got {R}")
        object.__setattr__(self, "workspace_radius_nm", R)
        lim = self.speed_limits_kt
        if not isinstance(lim, (list, tuple)) or len(lim) != 2:
            raise ScenarioError(f"speed_limits_kt must be a list [lo, hi], got {lim!r:.60}")
        lo, hi = (_real(v, "scenario", "speed_limits_kt") for v in lim)
        if not 0.0 < lo < hi <= MAX_SPEED_KT:
            raise ScenarioError(f"speed_limits_kt must satisfy 0 < lo < hi <= {MAX_SPEED_KT:g}, got [{lo}, {hi}]")
        object.__setattr__(self, "speed_limits_kt", (lo, hi))
        acs = self.aircraft
        if not isinstance(acs, (list, tuple)) or not acs:
            raise ScenarioError("aircraft must be a non-empty list")
        if len(acs) > MAX_AIRCRAFT:
            raise ScenarioError(f"aircraft: {len(acs)} aircraft, at most {MAX_AIRCRAFT} supported")
        object.__setattr__(self, "aircraft", tuple(acs))
        seen: set[str] = set()
        for i, ac in enumerate(acs):
            if not isinstance(ac, Aircraft):
                raise ScenarioError(f"aircraft[{i}] must be an Aircraft, got {type(ac).__name__}")
            if ac.id in seen:
                raise ScenarioError(f"aircraft {ac.id!r}: duplicate id")
            seen.add(ac.id)
            for what, x, y in (("start", ac.x_nm, ac.y_nm), ("destination", ac.dest_x_nm, ac.dest_y_nm)):
                if not math.hypot(x, y) + ac.radius_nm < R:
                    raise ScenarioError(
                        f"aircraft {ac.id!r}: {what} ({x}, {y}) nm with protected radius {ac.radius_nm} nm "
                        f"lies outside the workspace of radius {R} nm")
            if ac.track is not None:
                pts = np.array(ac.track)
                out = np.flatnonzero(~(np.hypot(pts[:, 1], pts[:, 2]) < R))
                if len(out):
                    t, x, y = ac.track[out[0]]
                    raise ScenarioError(f"aircraft {ac.id!r}: track[{out[0]}] ({x}, {y}) nm at {t} min lies outside "
                                        f"the workspace of radius {R} nm")
        q = np.array([[ac.x_nm, ac.y_nm] for ac in acs])
        r = np.array([ac.radius_nm for ac in acs])
        dist = np.hypot(q[:, None, 0] - q[None, :, 0], q[:, None, 1] - q[None, :, 1])
        enter = np.array([ac.enter_min for ac in acs])
        together = enter[:, None] == enter[None, :]  # only aircraft entering at once meet at their starts
        bad = np.argwhere(np.triu((dist <= r[:, None] + r[None, :]) & together, k=1))
        if len(bad):
            i, j = bad[0]
            a, b = acs[i], acs[j]
            raise ScenarioError(
                f"aircraft {a.id!r} and {b.id!r}: protected zones overlap at the start "
                f"(distance {dist[i, j]:.6g} nm <= {a.radius_nm + b.radius_nm:.6g} nm)")

    @classmethod
    def from_dict(cls, d: Any) -> "Scenario":
        """Build and validate from a JSON-style dict (see the module docstring for the format)."""
        if not isinstance(d, Mapping):
            raise ScenarioError(f"scenario must be a JSON object, got {type(d).__name__}")
        _check_keys(d, _TOP_REQUIRED, _TOP_KEYS, "scenario")
        acs = d["aircraft"]
        if not isinstance(acs, (list, tuple)):
            raise ScenarioError(f"aircraft must be a list, got {type(acs).__name__}")
        return cls(
            name=d["name"],
            workspace_radius_nm=d["workspace_radius_nm"],
            aircraft=tuple(Aircraft.from_dict(a, i) for i, a in enumerate(acs)),
            speed_limits_kt=d.get("speed_limits_kt", DEFAULT_SPEED_LIMITS_KT),
            accel_limit_kt_s=d.get("accel_limit_kt_s"),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-style dict with every key (``Scenario.from_dict(s.to_dict()) == s``)."""
        return {"name": self.name, "workspace_radius_nm": self.workspace_radius_nm,
                "speed_limits_kt": list(self.speed_limits_kt),
                **({} if self.accel_limit_kt_s is None else {"accel_limit_kt_s": self.accel_limit_kt_s}),
                "aircraft": [ac.to_dict() for ac in self.aircraft]}

    def save(self, path: str | os.PathLike) -> Path:
        """Write as JSON (indent 2) atomically (see :func:`nftorch.io.atomic_write_text`)."""
        from .io import atomic_write_text

        path = Path(path)
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"
        if any(a.track is not None for a in self.aircraft):  # one line per track sample
            text = _TRACK_ROW_RE.sub(lambda m: "[" + " ".join(m.group(0)[1:-1].split()) + "]", text)
        try:
            return atomic_write_text(path, text)
        except OSError as e:
            raise ScenarioError(f"{path}: cannot write scenario: {e.strerror or e}") from None

    def with_name(self, name: str) -> "Scenario":
        return dataclasses.replace(self, name=name)

    @property
    def n_aircraft(self) -> int:
        return len(self.aircraft)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(ac.id for ac in self.aircraft)

    def initial_state(self, dtype: torch.dtype = torch.float64, device: Any = None) -> torch.Tensor:
        """``(A, 4)`` physical ``[x_nm, y_nm, heading_rad, speed_kt]`` (heading not wrapped)."""
        rows = [[a.x_nm, a.y_nm, deg_to_rad(a.heading_deg), a.speed_kt] for a in self.aircraft]
        return torch.tensor(rows, dtype=dtype, device=device)

    def destinations(self, dtype: torch.dtype = torch.float64, device: Any = None) -> torch.Tensor:
        """``(A, 3)`` physical ``[x_nm, y_nm, heading_rad]`` (heading not wrapped)."""
        rows = [[a.dest_x_nm, a.dest_y_nm, deg_to_rad(a.dest_heading_deg)] for a in self.aircraft]
        return torch.tensor(rows, dtype=dtype, device=device)

    def radii(self, dtype: torch.dtype = torch.float64, device: Any = None) -> torch.Tensor:
        """``(A,)`` protected radii in nm."""
        return torch.tensor([a.radius_nm for a in self.aircraft], dtype=dtype, device=device)

    def accel_limits_kt_s(self, default: float | None) -> tuple[float | None, ...]:
        """Each aircraft's longitudinal acceleration limit (kt/s): its own, else the scenario's,
        else ``default`` (the model's); None is no limit."""
        top = default if self.accel_limit_kt_s is None else self.accel_limit_kt_s
        return tuple(top if a.accel_limit_kt_s is None else a.accel_limit_kt_s for a in self.aircraft)

    def aircraft_types(self, default: str = DEFAULT_AIRCRAFT_TYPE) -> tuple[str, ...]:
        """Each aircraft's type (for the fuel model): its own, else ``default``."""
        return tuple(default if a.type is None else a.type for a in self.aircraft)

    def entry_times_min(self, dtype: torch.dtype = torch.float64, device: Any = None) -> torch.Tensor:
        """``(A,)`` entry times in minutes (0: in the air from the start)."""
        return torch.tensor([a.enter_min for a in self.aircraft], dtype=dtype, device=device)

    def cooperative_mask(self, device: Any = None) -> torch.Tensor:
        """``(A,)`` bool: True for aircraft that fly the ground's plans."""
        return torch.tensor([a.cooperative for a in self.aircraft], dtype=torch.bool, device=device)

    def subset(self, index: Sequence[int] | torch.Tensor) -> "Scenario":
        """The scenario of the aircraft ``index`` (in that order) alone: their own start, destination,
        radius, speed, limits, type, entry, cooperation and track; the name, workspace, envelope and the
        scenario's acceleration limit are this one's."""
        idx = index.tolist() if isinstance(index, torch.Tensor) else list(index)
        return Scenario(self.name, self.workspace_radius_nm, tuple(self.aircraft[k] for k in idx),
                        self.speed_limits_kt, self.accel_limit_kt_s)

    @property
    def has_entries(self) -> bool:
        """True if some aircraft enters after t = 0 (the scenario is not a closed encounter)."""
        return any(a.enter_min > 0.0 for a in self.aircraft)

    @property
    def last_entry_min(self) -> float:
        """The latest entry time, minutes (0 for a closed encounter)."""
        return max(a.enter_min for a in self.aircraft)

    def check_entries_before(self, end_min: float, what: str = "the run") -> None:
        """ScenarioError if an aircraft enters at or after ``end_min`` (it would never be in the air)."""
        for a in self.aircraft:
            if a.enter_min > 0.0 and not a.enter_min < end_min:
                raise ScenarioError(f"aircraft {a.id!r}: enter_min {a.enter_min:g} min is not before the end "
                                    f"of {what} at {end_min:g} min")

    def direct_distance_nm(self) -> tuple[float, ...]:
        """Straight-line start-to-destination distance of each aircraft, nm."""
        return tuple(math.hypot(a.dest_x_nm - a.x_nm, a.dest_y_nm - a.y_nm) for a in self.aircraft)


_NUMBER = r"(-?[0-9][0-9.eE+-]*)"
#: a list of three or five numbers as ``json.dumps(indent=2)`` writes it (only track samples are such lists)
_TRACK_ROW_RE = re.compile(r"\[\s*" + r",\s*".join([_NUMBER] * 3) + r"(?:,\s*" + r",\s*".join([_NUMBER] * 2)
                           + r")?\s*\]")


def _reject_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for k, v in pairs:
        if k in d:
            raise ScenarioError(f"duplicate key {k!r:.60}")
        d[k] = v
    return d


def read_bounded(path: str | os.PathLike, limit: int, kind: str = "scenario file") -> bytes:
    """The bytes of the scenario file ``path``, at most ``limit`` of them; a missing, unreadable or
    larger file is a ScenarioError naming the path (``kind`` names the file in the last)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except FileNotFoundError:
        raise ScenarioError(f"{path}: scenario file not found") from None
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read scenario file: {e.strerror or e}") from None
    if len(data) > limit:
        raise ScenarioError(f"{path}: {kind} larger than {limit} bytes")
    return data


def load_scenario(path: str | os.PathLike) -> Scenario:
    """Read and validate a JSON scenario file; every failure is a ScenarioError naming the path."""
    path = Path(path)
    data = read_bounded(path, MAX_FILE_BYTES)
    try:
        doc = json.loads(data, object_pairs_hook=_reject_duplicate_keys)
        return Scenario.from_dict(doc)
    except ScenarioError as e:
        raise ScenarioError(f"{path}: {e}") from None
    except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError, int digits
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ScenarioError(f"{path}: invalid JSON: {msg}") from None


# --------------------------------------------------------------------- built-in scenarios
def _ring_aircraft(n: int, radius_nm: float, speed_kt: float) -> list[Aircraft]:
    out = []
    for k in range(n):
        b = 90.0 + 360.0 * k / n
        x = round(radius_nm * math.cos(math.radians(b)), 9) + 0.0
        y = round(radius_nm * math.sin(math.radians(b)), 9) + 0.0
        h = (b + 180.0) % 360.0
        out.append(Aircraft(f"AC{k + 1}", x, y, h, speed_kt, -x + 0.0, -y + 0.0, h))
    return out


def ring(n: int, radius_nm: float = 200.0, speed_kt: float = NOMINAL_SPEED_KT,
         workspace_radius_nm: float = 300.0) -> Scenario:
    """``n`` aircraft evenly spaced on a circle (first at bearing 90 deg), each flying through the
    centre to the antipodal point; name ``ring-{n}``."""
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or not 1 <= n <= MAX_AIRCRAFT:
        raise ScenarioError(f"ring: n must be an integer in [1, {MAX_AIRCRAFT}], got {n!r:.60}")
    if not _real(radius_nm, "ring", "radius_nm") > 0.0:
        raise ScenarioError(f"ring: radius_nm must be > 0, got {radius_nm}")
    return Scenario(f"ring-{n}", workspace_radius_nm, tuple(_ring_aircraft(int(n), radius_nm, speed_kt)))


def paper3() -> Scenario:
    """Three A321s at 454 kt at bearings 90, 210, 330 deg on a 200 nm circle, crossing the centre."""
    return ring(3).with_name("paper3")


def paper6() -> Scenario:
    """``paper3`` plus AC4..AC6 flying AC1..AC3's routes in reverse."""
    fwd = paper3().aircraft
    rev = []
    for k, a in enumerate(fwd):
        h = (a.heading_deg + 180.0) % 360.0
        rev.append(Aircraft(f"AC{len(fwd) + k + 1}", a.dest_x_nm, a.dest_y_nm, h, a.speed_kt,
                            a.x_nm, a.y_nm, h, a.radius_nm))
    return Scenario("paper6", 300.0, fwd + tuple(rev))


def _generator_args(where: str, n_aircraft: Any, seed: Any, workspace_radius_nm: Any) -> float:
    """Check a generator's aircraft count, seed and workspace radius (ScenarioError naming ``where``);
    returns the radius as a float."""
    for v, nm in ((n_aircraft, "n_aircraft"), (seed, "seed")):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0:
            raise ScenarioError(f"{where}: {nm} must be a non-negative integer, got {v!r:.60}")
    if not 1 <= n_aircraft <= MAX_AIRCRAFT:
        raise ScenarioError(f"{where}: n_aircraft must be in [1, {MAX_AIRCRAFT}], got {n_aircraft}")
    R = _real(workspace_radius_nm, where, "workspace_radius_nm")
    if not 0.0 < R <= MAX_WORKSPACE_NM:
        raise ScenarioError(f"{where}: workspace_radius_nm must be in (0, {MAX_WORKSPACE_NM:g}], got {R}")
    return R


def _scenario_from_routes(name: str, R: float, routes: list, rng: np.random.Generator,
                          speed_range_kt: tuple[float, float], radius_nm: float) -> Scenario:
    """A generator's scenario: each ``(start, dest)`` route flown at a speed drawn uniformly in
    ``speed_range_kt``, heading = bearing to the destination = destination heading."""
    speeds = rng.uniform(*speed_range_kt, size=len(routes))
    acs = []
    for k, ((sx, sy), (dx, dy)) in enumerate(routes):
        h = _bearing_deg(float(dx - sx), float(dy - sy))
        acs.append(Aircraft(f"AC{k + 1}", float(sx), float(sy), h, float(speeds[k]),
                            float(dx), float(dy), h, radius_nm))
    return Scenario(name, R, tuple(acs))


def random_encounter(n_aircraft: int, seed: int, *, workspace_radius_nm: float = 300.0,
                     speed_range_kt: tuple[float, float] = (420.0, 480.0),
                     min_separation_nm: float = 20.0, radius_nm: float = DEFAULT_RADIUS_NM,
                     max_attempts: int = 10000) -> Scenario:
    """Seeded converging encounter, name ``random-{n}-s{seed}``.

    Starts lie in the annulus ``[R/2, 5R/6]`` (150-250 nm for R = 300); each destination is the
    reflection of the start through a random point within ``2R/15`` (40 nm) of the centre, pulled
    in to keep a margin ``max(R/30, 2 radius_nm)`` from the boundary. Heading = bearing to the
    destination = destination heading; speed uniform in ``speed_range_kt``. Starts are pairwise
    ``>= min_separation_nm`` apart, and so are destinations (rejection sampling, deterministic).
    """
    R = _generator_args("random_encounter", n_aircraft, seed, workspace_radius_nm)
    rng = np.random.default_rng(int(seed))
    reach = R - max(R / 30.0, 2.0 * radius_nm)
    routes: list[tuple[np.ndarray, np.ndarray]] = []
    for attempt in itertools.count():
        if len(routes) == n_aircraft:
            break
        if attempt == max_attempts:
            raise ScenarioError(f"random_encounter: could not place {n_aircraft} aircraft "
                                f"{min_separation_nm} nm apart in {max_attempts} attempts")
        rho, phi, c_rho, c_phi = rng.uniform(size=4) * [R / 3.0, 2 * math.pi, 1.0, 2 * math.pi]
        start = (R / 2.0 + rho) * np.array([math.cos(phi), math.sin(phi)])
        centre = 2.0 * R / 15.0 * math.sqrt(c_rho) * np.array([math.cos(c_phi), math.sin(c_phi)])
        dest = 2.0 * centre - start  # |dest| >= R/2 - 4R/15 > 0
        dest *= min(1.0, reach / float(np.hypot(*dest)))
        if all(np.hypot(*(start - s)) >= min_separation_nm and np.hypot(*(dest - d)) >= min_separation_nm
               for s, d in routes):
            routes.append((start, dest))
    return _scenario_from_routes(f"random-{n_aircraft}-s{seed}", R, routes, rng, speed_range_kt, radius_nm)


def traffic_encounter(n_aircraft: int, seed: int, *, workspace_radius_nm: float = 300.0,
                      speed_range_kt: tuple[float, float] = (400.0, 500.0),
                      min_separation_nm: float = 20.0, radius_nm: float = DEFAULT_RADIUS_NM,
                      max_attempts: int = 100000) -> Scenario:
    """Seeded en-route crossing traffic, name ``traffic-{n}-s{seed}`` (2 <= n <= 40 in the benchmark).

    With ``R`` the workspace radius (300 nm): a common crossing area is centred at a point uniform
    in the disc of radius ``R/5`` (60 nm). Every aircraft enters at a uniform bearing, at a distance
    uniform in the edge region ``[0.65 R, 0.95 R]`` (195-285 nm) from the centre, on a route through
    a point uniform in the disc of radius ``R/8`` (37.5 nm) around the crossing area's centre, and
    leaves at the far side of the workspace where that route is ``[0.7 R, 0.9 R]`` from the centre
    (uniform). Heading = bearing to the destination = destination heading; speed uniform in
    ``speed_range_kt`` (inside the default envelope [366, 540] kt). Starts are pairwise
    ``>= min_separation_nm`` apart, destinations too, and no start lies within it of another
    aircraft's destination (rejection sampling, deterministic in ``seed``).
    """
    R = _generator_args("traffic_encounter", n_aircraft, seed, workspace_radius_nm)
    rng = np.random.default_rng([int(seed), 7])
    centre = _uniform_in_disc(rng, R / 5.0)
    routes: list[tuple[np.ndarray, np.ndarray]] = []

    def apart(a: np.ndarray, pts) -> bool:
        return all(np.hypot(*(a - b)) >= min_separation_nm for b in pts)

    for attempt in itertools.count():
        if len(routes) == n_aircraft:
            break
        if attempt == max_attempts:
            raise ScenarioError(f"traffic_encounter: could not place {n_aircraft} aircraft "
                                f"{min_separation_nm} nm apart in {max_attempts} attempts")
        phi = rng.uniform(0.0, 2.0 * math.pi)
        start = rng.uniform(0.65 * R, 0.95 * R) * np.array([math.cos(phi), math.sin(phi)])
        through = centre + _uniform_in_disc(rng, R / 8.0)
        e = (through - start) / np.hypot(*(through - start))
        r_exit = rng.uniform(0.7 * R, 0.9 * R)
        se = float(start @ e)  # |start + t e| = r_exit, the far root
        dest = start + (-se + math.sqrt(se * se - float(start @ start) + r_exit * r_exit)) * e
        starts = [s for s, _ in routes]
        dests = [d for _, d in routes]
        if apart(start, starts) and apart(dest, dests) and apart(start, dests) and apart(dest, starts):
            routes.append((start, dest))
    return _scenario_from_routes(f"traffic-{n_aircraft}-s{seed}", R, routes, rng, speed_range_kt, radius_nm)


def _uniform_in_disc(rng: np.random.Generator, radius: float) -> np.ndarray:
    r, a = radius * math.sqrt(rng.uniform()), rng.uniform(0.0, 2.0 * math.pi)
    return np.array([r * math.cos(a), r * math.sin(a)])


#: fixed built-in names -> factories; ``ring-N`` and ``random-N-sSEED`` are parsed by pattern
BUILTIN_SCENARIOS: dict[str, Callable[[], Scenario]] = {"paper3": paper3, "paper6": paper6}
_RING_RE = re.compile(r"ring-(\d{1,6})")
_RANDOM_RE = re.compile(r"random-(\d{1,6})-s(\d{1,18})")
_TRAFFIC_RE = re.compile(r"traffic-(\d{1,6})-s(\d{1,18})")
_SUPER_RE = re.compile(r"super-(\d{1,6})")  # BlueSky's SYN SUPER (nftorch.bsky.super)
_FLOW_RE = FLOW_NAME  # nftorch.flow's built-in flows
BUILTIN_NAMES = tuple(BUILTIN_SCENARIOS) + ("ring-N", "random-N-sSEED", "traffic-N-sSEED", "super-N",
                                            "flow-D-sSEED[-ncPERCENT]")


def resolve_scenario(spec: str | os.PathLike | Scenario) -> Scenario:
    """A Scenario passes through; a built-in name (``paper3``, ``paper6``, ``ring-N``,
    ``random-N-sSEED``, ``traffic-N-sSEED``) is built; anything else is read as a JSON file path. Built-in names take
    precedence over files of the same name."""
    if isinstance(spec, Scenario):
        return spec
    if isinstance(spec, os.PathLike):
        return load_scenario(spec)
    if not isinstance(spec, str):
        raise ScenarioError(f"scenario must be a name, path or Scenario, got {type(spec).__name__}")
    if spec in BUILTIN_SCENARIOS:
        return BUILTIN_SCENARIOS[spec]()
    if m := _RING_RE.fullmatch(spec):
        return ring(int(m.group(1)))
    if m := _RANDOM_RE.fullmatch(spec):
        return random_encounter(int(m.group(1)), int(m.group(2)))
    if m := _TRAFFIC_RE.fullmatch(spec):
        return traffic_encounter(int(m.group(1)), int(m.group(2)))
    if m := _SUPER_RE.fullmatch(spec):
        from .bsky.super import super_conflict_dict

        return Scenario.from_dict(super_conflict_dict(int(m.group(1))))
    if m := _FLOW_RE.fullmatch(spec):
        from .flow import flow_scenario_dict

        return Scenario.from_dict(flow_scenario_dict(float(m.group(1)), int(m.group(2)), max_aircraft=MAX_AIRCRAFT,
                                                     non_cooperative=int(m.group(3) or 0) / 100.0))
    if spec and os.path.exists(spec):
        return load_scenario(spec)
    raise ScenarioError(f"unknown scenario {spec!r:.200}: not a built-in ({', '.join(BUILTIN_NAMES)}) "
                        f"and no such file")
