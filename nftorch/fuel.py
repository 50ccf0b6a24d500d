"""Fuel burn of level cruise flight, from OpenAP's performance model (the optional extra ``openap``).

The model is planar, so every aircraft flies level at one cruise altitude (default
:data:`DEFAULT_ALTITUDE_FT`, FL350) at a constant mass (default :data:`DEFAULT_MASS_FRACTION` of its
type's MTOW). At each substep OpenAP's ``FuelFlow.enroute`` gives the fuel flow (kg/s) at the flown
true airspeed with the substep's longitudinal acceleration: thrust = clean drag (wave drag included,
:data:`WAVE_DRAG`) + mass x acceleration,
so a speed change is paid for (and a deceleration burns down to OpenAP's idle floor). Turns are not
(the load factor of a bank is not in the model). Interface units: speeds in kt (taken as true
airspeed, no wind), times in minutes, distances in nm, altitudes in ft, masses and fuel in kg.

* :func:`fuel_burnt_kg`: the fuel each aircraft burns over sampled speeds (a trajectory).
* :func:`direct_fuel_kg`: the reference, a distance flown level at one speed (the direct route at the
  filed speed); extra fuel is the one minus the other (:func:`nftorch.metrics.fuel_summary`).
* :func:`fuel_flow_kg_s`: the fuel flow of one type at given speeds and accelerations.

Aircraft types are ICAO codes OpenAP has a full model for (:func:`fuel_types`); None is
:data:`~nftorch.scenario.DEFAULT_AIRCRAFT_TYPE` (A320). OpenAP is imported on first use; without it
every function raises :class:`~nftorch.errors.ConfigError` naming ``pip install -e ".[openap]"``.
See docs/fuel.md for the assumptions and limits.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any, Sequence

import numpy as np

from .errors import ConfigError, ScenarioError
from .scenario import DEFAULT_AIRCRAFT_TYPE
from .units import M_PER_NM, MIN_PER_HOUR, S_PER_MIN

#: cruise altitude of every aircraft unless given (ft): FL350
DEFAULT_ALTITUDE_FT = 35000.0
#: mass of an aircraft unless given, as a fraction of its type's MTOW: 0.8, the default mass factor
#: (``m0``) of OpenAP's trajectory optimiser openap-top
DEFAULT_MASS_FRACTION = 0.8
#: OpenAP's wave drag (compressibility above the critical Mach number; "experimental" in OpenAP, on in
#: openap-top's models too): without it the drag polar makes every speed up to the envelope's 540 kt
#: (M 0.94 at FL350) cheaper per nm than the last; with it an A320's fuel per nm is least near M 0.79
WAVE_DRAG = True
#: the install command named by the "missing OpenAP" error
INSTALL = 'pip install -e ".[openap]"'
#: metres per second in one knot
M_S_PER_KT = M_PER_NM / (MIN_PER_HOUR * S_PER_MIN)
#: the highest cruise altitude accepted (ft): above every OpenAP type's ceiling
MAX_ALTITUDE_FT = 60000.0


def _openap():
    try:
        import openap
    except ImportError:
        raise ConfigError(f"fuel burn needs OpenAP: install the extra with {INSTALL} "
                          '(or pip install "nftorch[openap]")') from None
    return openap


@functools.lru_cache(maxsize=None)
def _openap_fuel_flow(ac_type: str):
    """``(FuelFlow, None)`` of an upper-case type, built once per type, or ``(None, OpenAP's reason)``."""
    openap = _openap()
    try:
        with warnings.catch_warnings():  # OpenAP warns that its wave drag is experimental
            warnings.simplefilter("ignore", UserWarning)
            return openap.FuelFlow(ac_type, wave_drag=WAVE_DRAG), None
    except ValueError as e:  # OpenAP: no aircraft file, or no drag polar for the type
        return None, str(e)


def _fuel_flow_model(ac_type: str):
    """OpenAP's ``FuelFlow`` of an upper-case type, or ScenarioError naming the types it has."""
    model, why = _openap_fuel_flow(ac_type)
    if model is None:
        what = "drag polar" if why.startswith("Drag polar") else "aircraft data"
        raise ScenarioError(f"aircraft type {ac_type!r}: OpenAP has no {what} for it, so no fuel model; "
                            f"known types: {', '.join(fuel_types())}")
    return model


def fuel_types() -> tuple[str, ...]:
    """The ICAO types (upper case) OpenAP has a full fuel model for: aircraft data and drag polar."""
    names = (t.upper() for t in _openap().prop.available_aircraft())
    return tuple(t for t in names if _openap_fuel_flow(t)[0] is not None)


def _type_name(ac_type: Any) -> str:
    if ac_type is None:
        return DEFAULT_AIRCRAFT_TYPE
    if not isinstance(ac_type, str) or not ac_type.strip():
        raise ScenarioError(f"aircraft type must be a non-empty string, got {ac_type!r:.60}")
    if not ac_type.strip().isalnum():
        raise ScenarioError(f"aircraft type {ac_type!r:.60}: must be an ICAO type code (letters and digits)")
    return ac_type.strip().upper()


def _types(types: Sequence[str | None] | str | None, n: int) -> tuple[str, ...]:
    """``n`` upper-case type names: one per aircraft, None entries (or None) the default."""
    if types is None or isinstance(types, str):
        return (_type_name(types),) * n
    types = tuple(types)
    if len(types) != n:
        raise ConfigError(f"types: {len(types)} given for {n} aircraft")
    return tuple(_type_name(t) for t in types)


def _per_aircraft(value: Any, n: int, name: str) -> np.ndarray:
    """``(n,)`` float64 from a number or a length-``n`` sequence; finite, else ConfigError."""
    arr = np.asarray(_numpy(value), dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(f"{name}: expected a number or {n} values, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ConfigError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _numpy(x: Any) -> Any:
    if hasattr(x, "detach"):  # a torch tensor
        return x.detach().cpu().double().numpy()
    return x


def reference_mass_kg(ac_type: str | None = None) -> float:
    """The mass assumed for ``ac_type`` (None: the default type): :data:`DEFAULT_MASS_FRACTION` of its MTOW, kg."""
    return DEFAULT_MASS_FRACTION * float(_fuel_flow_model(_type_name(ac_type)).aircraft["mtow"])


def fuel_conditions(types: Sequence[str | None] | str | None, n: int, altitude_ft: Any = DEFAULT_ALTITUDE_FT,
                    mass_kg: Any = None) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """The conditions of ``n`` aircraft, checked: upper-case types (None: the default), ``(n,)``
    altitudes (ft) and ``(n,)`` masses (kg; None: each type's :func:`reference_mass_kg`)."""
    names = _types(types, n)
    alt = _per_aircraft(altitude_ft, n, "altitude_ft")
    if ((alt < 0.0) | (alt > MAX_ALTITUDE_FT)).any():
        raise ConfigError(f"altitude_ft must be in [0, {MAX_ALTITUDE_FT:g}] ft, got {alt.tolist()}")
    if mass_kg is None:
        mass = np.array([reference_mass_kg(t) for t in names])
    else:
        mass = _per_aircraft(mass_kg, n, "mass_kg")
        if (mass <= 0.0).any():
            raise ConfigError(f"mass_kg must be > 0 kg, got {mass.tolist()}")
    return names, alt, mass


def fuel_flow_kg_s(ac_type: str | None, tas_kt: Any, accel_kt_s: Any = 0.0, *,
                   altitude_ft: Any = DEFAULT_ALTITUDE_FT, mass_kg: Any = None) -> np.ndarray:
    """Fuel flow (kg/s) of type ``ac_type`` (None: the default) flying level at ``tas_kt`` with the
    longitudinal acceleration ``accel_kt_s`` (kt/s), at ``altitude_ft`` and ``mass_kg`` (None: the
    reference mass); all broadcast together. OpenAP's ``FuelFlow.enroute`` with ``vs = 0``; NaN where
    its drag model overflows (an A320 at FL350 below about 80 kt)."""
    model = _fuel_flow_model(_type_name(ac_type))
    mass = reference_mass_kg(ac_type) if mass_kg is None else mass_kg
    tas, acc, alt, m = np.broadcast_arrays(*(np.asarray(_numpy(v), dtype=np.float64)
                                             for v in (tas_kt, accel_kt_s, altitude_ft, mass)))
    if tas.size == 0:
        return np.zeros(tas.shape)
    with np.errstate(all="ignore"):
        ff = model.enroute(mass=m.ravel(), tas=tas.ravel(), alt=alt.ravel(), vs=0.0,
                           acc=acc.ravel() * M_S_PER_KT)
    ff = np.asarray(ff, dtype=np.float64).reshape(tas.shape)
    return np.where(np.isfinite(ff), ff, np.nan)


def fuel_burnt_kg(speeds_kt: Any, flying: Any, dt_min: float, types: Sequence[str | None] | str | None = None, *,
                  altitude_ft: Any = DEFAULT_ALTITUDE_FT, mass_kg: Any = None) -> np.ndarray:
    """``(A,)`` fuel (kg) each aircraft burns over ``(A, K + 1)`` speed samples (kt, true airspeed) at
    uniform times ``dt_min`` apart, level at ``altitude_ft`` (a number or one per aircraft).

    Substep ``k -> k + 1`` counts while ``flying[:, k]`` (``(A, K + 1)`` bool, a trajectory's
    ``active``: the substep onto the arrival sample counts, as in :mod:`nftorch.metrics`); it is flown
    at the speed it ends with, ``speeds_kt[:, k + 1]`` (the vehicle's position advances at it), with the
    acceleration ``(v[k + 1] - v[k]) / dt``, and burns ``fuel_flow x dt``. ``types``: one per aircraft
    (None entries, or None, the default A320); ``mass_kg``: a number or one per aircraft, None the
    reference mass of each type (:func:`reference_mass_kg`), held constant. NaN for an aircraft whose
    fuel flow overflows at some flown sample (:func:`fuel_flow_kg_s`)."""
    v = np.asarray(_numpy(speeds_kt), dtype=np.float64)
    fly = np.asarray(_numpy(flying)).astype(bool)
    if v.ndim != 2 or fly.shape != v.shape:
        raise ConfigError(f"speeds_kt and flying must both be (A, K + 1), got {v.shape} and {fly.shape}")
    if isinstance(dt_min, bool) or not isinstance(dt_min, (int, float)) or not (math.isfinite(dt_min) and dt_min > 0):
        raise ConfigError(f"dt_min must be a positive number of minutes, got {dt_min!r}")
    n = v.shape[0]
    names, alt, mass = fuel_conditions(types, n, altitude_ft, mass_kg)
    dt_s = dt_min * S_PER_MIN
    tas = v[:, 1:]  # (A, K) the speed each substep is flown at
    accel = np.diff(v, axis=-1) / dt_s  # (A, K) kt/s
    stepping = fly[:, :-1]  # (A, K)
    if not np.isfinite(tas[stepping]).all():
        raise ConfigError("speeds_kt must be finite where the aircraft fly")
    ff = np.zeros_like(tas)  # (A, K) kg/s
    for name in dict.fromkeys(names):  # one batched OpenAP call per type
        rows = np.array([t == name for t in names])[:, None] & stepping
        idx = np.nonzero(rows)[0]
        ff[rows] = fuel_flow_kg_s(name, tas[rows], accel[rows], altitude_ft=alt[idx], mass_kg=mass[idx])
    return (ff * dt_s).sum(-1)


def direct_fuel_kg(distance_nm: Any, speed_kt: Any, types: Sequence[str | None] | str | None = None, *,
                   altitude_ft: Any = DEFAULT_ALTITUDE_FT, mass_kg: Any = None) -> np.ndarray:
    """``(A,)`` fuel (kg) of flying ``distance_nm`` level at the constant ``speed_kt`` (each a number or
    one per aircraft; with the same ``types``, ``altitude_ft`` and ``mass_kg`` as :func:`fuel_burnt_kg`):
    fuel flow at that speed times ``distance / speed``. With the direct distance and the filed speed,
    the reference extra fuel is measured against."""
    d, v = (np.atleast_1d(np.asarray(_numpy(x), dtype=np.float64)) for x in (distance_nm, speed_kt))
    if d.ndim != 1 or v.ndim != 1 or (len(d) != len(v) and 1 not in (len(d), len(v))):
        raise ConfigError(f"distance_nm and speed_kt: expected numbers or one per aircraft, "
                          f"got shapes {d.shape}, {v.shape}")
    d, v = np.broadcast_arrays(d, v)
    if not (np.isfinite(d).all() and np.isfinite(v).all()) or (d < 0.0).any() or (v <= 0.0).any():
        raise ConfigError(f"distance_nm must be finite and >= 0, speed_kt finite and > 0, "
                          f"got {d.tolist()} nm, {v.tolist()} kt")
    names, alt, mass = fuel_conditions(types, len(d), altitude_ft, mass_kg)
    ff = np.array([float(fuel_flow_kg_s(t, v[i], altitude_ft=alt[i], mass_kg=mass[i]))
                   for i, t in enumerate(names)])  # (A,) kg/s
    return ff * (d * M_PER_NM) / (v * M_S_PER_KT)
