"""The flyability audit: what a run flew, checked against the vehicle's limits (docs/model.md,
"Flyability audit").

The audit reads a run directory's ``trajectory.csv`` and the scenario of its ``result.json``
(:func:`audit_run`), so it judges any run written in that format, nftorch's or another resolver's,
from the flown samples alone. Four checks, each over every aircraft's consecutive rows:

* ``separation``: the distance of two aircraft flying at the same time against ``r_i + r_j``;
* ``envelope``: how far a flown speed lies outside the scenario's ``speed_limits_kt``
  ``[lo, hi]`` (0 inside), against a tolerance (default 0.5 kt);
* ``heading_rate``: ``|omega|``, the wrapped heading change over the time between two rows,
  against the bank-limited rate ``g tan(phi) / V`` at the faster of the interval's two speeds (the
  speed moves monotonically between them, so the turn is judged at every speed it was flown at);
  ``phi`` defaults to 30 deg;
* ``acceleration``: ``|dV/dt|`` from consecutive speeds, in kt/s, against a limit (default 1 kt/s).

The last three judge the vehicle: an aircraft flying a recorded track (a non-cooperative aircraft's
``track``, replayed by ``simulate`` and the MPC plant) is judged on separation alone, its speeds and
turns being the recording's (``replayed``; :func:`audit_run` takes them from the scenario). A
non-cooperative aircraft without a track flies its route on the vehicle and is judged on all four.

A rate belongs to the interval between two rows and is reported at the later row's time. The CSV
holds every number to :data:`~nftorch.io.CSV_DECIMALS` decimals, so a check fails only when the
rounding cannot explain it: a rate is judged by its smallest value consistent with the rounded
numbers (difference less one quantum, time step plus one), a speed is judged at the end of its
rounding interval that favours it, and a distance is allowed two quanta.

The rates are batched pure functions over tensors (:func:`speed_rate_kt_s`, :func:`turn_rate_rad_min`,
:func:`bank_ratio`, :func:`interval_speed_kt`, :func:`envelope_excess_kt`); :func:`nftorch.metrics.compute_metrics` measures
an executed trajectory with the same functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Collection, Mapping, Sequence

import numpy as np
import torch

from .errors import ConfigError
from .io import CSV_DECIMALS
from .physics.geometry import masked_pairwise_distances
from .units import G_NM_PER_MIN2, S_PER_MIN, deg_to_rad, kt_to_nm_per_min, rad_to_deg, wrap_angle

#: the checks, in the order they are reported
CHECKS = ("separation", "envelope", "heading_rate", "acceleration")
#: separation pairs are measured over this many samples at a time (bounds the (A, A, T) memory)
_TIME_CHUNK = 512


# ------------------------------------------------------------------ rates (pure, batched)
def speed_rate_kt_s(speed_kt: torch.Tensor, t_min: torch.Tensor) -> torch.Tensor:
    """``(..., T - 1)`` signed speed change per second between consecutive samples of ``(..., T)``
    speeds (kt) at times ``t_min`` (broadcastable to them)."""
    return torch.diff(speed_kt, dim=-1) / (torch.diff(t_min, dim=-1) * S_PER_MIN)


def turn_rate_rad_min(heading_rad: torch.Tensor, t_min: torch.Tensor) -> torch.Tensor:
    """``(..., T - 1)`` signed turn rate (rad/min): the heading change between consecutive samples of
    ``(..., T)`` headings, wrapped to [-pi, pi), over the time between them."""
    return wrap_angle(torch.diff(heading_rad, dim=-1)) / torch.diff(t_min, dim=-1)


def bank_ratio(turn_rate: torch.Tensor, speed_kt: torch.Tensor, bank_deg: float = 30.0) -> torch.Tensor:
    """``|omega| V / (g tan(phi))``: the tangent of the bank a coordinated turn at rate ``omega``
    (rad/min) and speed ``V`` (kt) needs, over ``tan(phi)``; equivalently ``|omega|`` over the
    bank-limited rate ``g tan(phi) / V`` (:func:`nftorch.units.bank_limited_turn_rate`). Above 1: a
    turn beyond the bank limit ``phi`` at the flown speed."""
    return turn_rate.abs() * kt_to_nm_per_min(speed_kt) / (G_NM_PER_MIN2 * math.tan(deg_to_rad(bank_deg)))


def interval_speed_kt(speed_kt: torch.Tensor) -> torch.Tensor:
    """``(..., T - 1)`` the speed a turn between consecutive samples of ``(..., T)`` speeds is judged at:
    the faster end of its interval. The speed moves monotonically between the two samples (one
    integrator step, :func:`nftorch.physics.dynamics.step_components`, limits the turn the same way),
    so a turn within the bank limit there is within it at every speed the interval is flown at."""
    return torch.maximum(speed_kt[..., :-1], speed_kt[..., 1:])


def envelope_excess_kt(speed_kt: torch.Tensor, lo_kt: float, hi_kt: float) -> torch.Tensor:
    """How far each speed lies outside ``[lo_kt, hi_kt]`` (kt); 0 inside."""
    return torch.maximum(lo_kt - speed_kt, speed_kt - hi_kt).clamp_min(0.0)


# --------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class AuditLimits:
    """What the audit judges a run against.

    Attributes:
        accel_limit_kt_s: the longitudinal acceleration limit (kt per second).
        bank_deg: the bank limit ``phi``; the heading rate may reach ``g tan(phi) / V``.
        envelope_tolerance_kt: how far outside the speed envelope a sample may lie (kt).
        resolution: the quantum the trajectory's numbers are rounded to (nm, deg, kt, min); the
            CSV's, ``10 ** -CSV_DECIMALS``, by default; 0 judges the numbers as exact.
    """

    accel_limit_kt_s: float = 1.0
    bank_deg: float = 30.0
    envelope_tolerance_kt: float = 0.5
    resolution: float = 10.0 ** -CSV_DECIMALS

    def __post_init__(self) -> None:
        checks = (("accel_limit_kt_s", self.accel_limit_kt_s, lambda v: v > 0, "> 0"),
                  ("bank_deg", self.bank_deg, lambda v: 0 < v < 90, "in (0, 90) degrees"),
                  ("envelope_tolerance_kt", self.envelope_tolerance_kt, lambda v: v >= 0, ">= 0"),
                  ("resolution", self.resolution, lambda v: v >= 0, ">= 0"))
        for name, value, ok, what in checks:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not ok(value):
                raise ConfigError(f"audit: {name} must be a finite number {what}, got {value!r}")


@dataclass(frozen=True)
class Check:
    """One check's verdict and its worst sample.

    Attributes:
        name: one of :data:`CHECKS`.
        value: the worst measured value, in ``unit`` (separation: the smallest distance relative to
            its pair's ``r_i + r_j``; the others: the largest relative to the limit there); None
            without any sample (a single aircraft's separation).
        limit: what ``value`` is judged against at that sample, in ``unit`` (separation: that pair's
            ``r_i + r_j``; heading rate: ``g tan(phi) / V`` at the speed flown there).
        unit: ``"nm"``, ``"kt"``, ``"deg/min"`` or ``"kt/s"``.
        passed: no sample fails, once the CSV's rounding is allowed for.
        aircraft: where: the aircraft (two for separation), ``()`` without any sample.
        t_min: when (a rate: the later sample of its interval), or None.
        violations: how many samples fail (rates: intervals; separation: pair-samples).
        speed_kt: the flown speed at the worst sample (envelope, heading rate, acceleration), else None.
    """

    name: str
    value: float | None
    limit: float
    unit: str
    passed: bool
    aircraft: tuple[str, ...] = ()
    t_min: float | None = None
    violations: int = 0
    speed_kt: float | None = None

    @property
    def ratio(self) -> float | None:
        """``value / limit`` (heading rate: the bank ratio, :func:`bank_ratio`); None without a value."""
        if self.value is None or self.limit == 0:
            return None
        return self.value / self.limit


@dataclass(frozen=True)
class Extreme:
    """An extreme flown value (a speed in kt, a heading rate in deg/min), where and when, and the
    speed flown there."""

    value: float
    aircraft: str
    t_min: float
    speed_kt: float


@dataclass(frozen=True)
class Audit:
    """The flyability audit of one run (:func:`audit_run`, :func:`audit_tracks`).

    Attributes:
        scenario: the scenario's name; n_aircraft, n_samples: aircraft and CSV rows audited;
        t_range_min: the first and last sample time.
        speed_limits_kt: the scenario's envelope ``(lo, hi)``; limits: the :class:`AuditLimits`.
        checks: the four :class:`Check` of the run, in the order of :data:`CHECKS`.
        aircraft: per aircraft id, its four checks (separation: its closest approach to any other).
        slowest, fastest: the extreme flown speeds (kt); sharpest_turn: the largest heading rate
            (deg/min), at whatever speed (the heading-rate check ranks turns by bank ratio instead).
        replayed: the aircraft flying a recorded track, judged on separation only (their envelope,
            heading-rate and acceleration checks have no sample; the extremes leave them out).
    """

    scenario: str
    n_aircraft: int
    n_samples: int
    t_range_min: tuple[float, float]
    speed_limits_kt: tuple[float, float]
    limits: AuditLimits
    checks: tuple[Check, ...]
    aircraft: dict[str, tuple[Check, ...]] = field(default_factory=dict)
    slowest: Extreme | None = None
    fastest: Extreme | None = None
    sharpest_turn: Extreme | None = None
    replayed: tuple[str, ...] = ()

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def check(self, name: str) -> Check:
        """The run's check called ``name`` (one of :data:`CHECKS`)."""
        return self.checks[CHECKS.index(name)]

    def failing_aircraft(self, name: str) -> tuple[str, ...]:
        """The aircraft whose check ``name`` fails, in the CSV's order."""
        i = CHECKS.index(name)
        return tuple(a for a, checks in self.aircraft.items() if not checks[i].passed)

    def to_dict(self) -> dict:
        from .io import to_jsonable

        out = to_jsonable(self)
        out["passed"] = self.passed
        for check, d in zip(self.checks, out["checks"]):
            d["ratio"] = to_jsonable(check.ratio)
        return out


# ---------------------------------------------------------------------------------- audit
def _padded(tracks: Mapping[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A, L, 5)`` the tracks' rows padded with NaN to the longest, and ``(A, L)`` which are rows."""
    length = max(len(v) for v in tracks.values())
    rows = np.full((len(tracks), length, 5), np.nan)
    valid = np.zeros((len(tracks), length), dtype=bool)
    for a, (name, v) in enumerate(tracks.items()):
        v = np.asarray(v, dtype=np.float64).reshape(-1, 5)
        if not np.isfinite(v).all():
            raise ConfigError(f"trajectory of {name!r}: a non-finite value")
        if len(v) > 1 and not (np.diff(v[:, 0]) > 0).all():
            k = int(np.flatnonzero(np.diff(v[:, 0]) <= 0)[0])
            raise ConfigError(f"trajectory of {name!r}: times not increasing at t = {v[k + 1, 0]:g} min")
        rows[a, :len(v)], valid[a, :len(v)] = v, True
    return torch.from_numpy(rows), torch.from_numpy(valid)


def _worst(ids: Sequence[str], name: str, unit: str, value: torch.Tensor, limit: torch.Tensor,
           score: torch.Tensor, fails: torch.Tensor, mask: torch.Tensor, t_min: torch.Tensor,
           speed_kt: torch.Tensor) -> tuple[Check, list[Check]]:
    """The run's and each aircraft's :class:`Check` from ``(A, N)`` measured values, their limits,
    the score that ranks them (the worst sample has the largest), the failing samples, which samples
    exist, their times and speeds."""
    score = torch.where(mask, score, torch.full_like(score, -math.inf))

    def at(a: int, k: int, passed: bool, violations: int) -> Check:
        return Check(name, float(value[a, k]), float(limit[a, k]), unit, passed, (ids[a],), float(t_min[a, k]),
                     violations, float(speed_kt[a, k]))

    fails = fails & mask
    per = []
    for a in range(len(ids)):
        if bool(mask[a].any()):
            per.append(at(a, int(score[a].argmax()), not bool(fails[a].any()), int(fails[a].sum())))
        else:
            per.append(Check(name, None, float("nan"), unit, True))
    if not bool(mask.any()):
        return Check(name, None, float("nan"), unit, True), per
    a, k = divmod(int(score.argmax()), score.shape[1])
    return at(a, k, not bool(fails.any()), int(fails.sum())), per


def _separation(ids: Sequence[str], rows: torch.Tensor, valid: torch.Tensor, radii_nm: torch.Tensor,
                quantum: float) -> tuple[Check, list[Check]]:
    """Separation on the union of the sample times: ``(A, T)`` positions of the aircraft present."""
    n = len(ids)
    times = torch.unique(rows[..., 0][valid])  # (T,) sorted
    x = torch.full((n, times.numel()), math.nan, dtype=torch.float64)
    y, present = x.clone(), torch.zeros(n, times.numel(), dtype=torch.bool)
    for a in range(n):
        k = torch.searchsorted(times, rows[a, valid[a], 0])
        x[a, k], y[a, k], present[a, k] = rows[a, valid[a], 1], rows[a, valid[a], 2], True
    limit = radii_nm[:, None] + radii_nm[None, :]  # (A, A)
    margin = torch.full((n,), math.inf, dtype=torch.float64)  # per aircraft: smallest d - (r_i + r_j)
    closest = torch.full((n,), math.inf, dtype=torch.float64)  # the distance d there
    where = torch.zeros(n, 2, dtype=torch.long)  # the other aircraft, the sample
    violations = torch.zeros(n, n, dtype=torch.long)
    for start in range(0, times.numel(), _TIME_CHUNK):
        sl = slice(start, start + _TIME_CHUNK)
        d = masked_pairwise_distances(x[:, sl], y[:, sl], present[:, sl])  # (A, A, t), inf unless both fly
        violations += (d + 2.0 * quantum < limit[..., None]).sum(-1)
        m, flat = (d - limit[..., None]).reshape(n, -1).min(-1)
        better = m < margin
        other, k = flat // d.shape[-1], flat % d.shape[-1]
        margin = torch.where(better, m, margin)
        closest = torch.where(better, d.reshape(n, -1).gather(1, flat[:, None])[:, 0], closest)
        where[better] = torch.stack((other, k + start), -1)[better]
    per = []
    for a in range(n):
        if not math.isfinite(float(margin[a])):
            per.append(Check("separation", None, float("nan"), "nm", True))
            continue
        j, k = (int(v) for v in where[a])
        per.append(Check("separation", float(closest[a]), float(limit[a, j]), "nm", not bool(violations[a].any()),
                         (ids[a], ids[j]), float(times[k]), int(violations[a].sum())))
    if not math.isfinite(float(margin.min())):
        return Check("separation", None, float("nan"), "nm", True), per
    worst = per[int(margin.argmin())]
    return replace(worst, aircraft=tuple(sorted(worst.aircraft, key=ids.index)), passed=not bool(violations.any()),
                   violations=int(violations.triu(1).sum())), per


def audit_tracks(tracks: Mapping[str, np.ndarray], radii_nm: Mapping[str, float],
                 speed_limits_kt: tuple[float, float], limits: AuditLimits = AuditLimits(),
                 scenario: str = "", accel_limits_kt_s: Mapping[str, float | None] | None = None,
                 replayed: Collection[str] = ()) -> Audit:
    """The audit of ``tracks`` (``{id: (n, 5) [t_min, x_nm, y_nm, heading_deg, speed_kt]}``, as
    :func:`nftorch.io.read_trajectory_csv` returns them) with each aircraft's protected radius
    ``radii_nm`` and the envelope ``speed_limits_kt``; see the module docstring. An aircraft's own
    acceleration limit in ``accel_limits_kt_s`` (kt/s; None or absent: ``limits``') replaces
    ``limits.accel_limit_kt_s`` for it. The aircraft ``replayed`` (flying recorded tracks) are judged
    on separation only."""
    if not tracks or any(len(v) == 0 for v in tracks.values()):
        raise ConfigError("audit: no trajectory rows" if not tracks else
                          f"audit: aircraft {next(k for k, v in tracks.items() if len(v) == 0)!r} has no rows")
    ids = list(tracks)
    missing = [a for a in ids if a not in radii_nm]
    if missing:
        raise ConfigError(f"audit: aircraft {missing[:5]} of the trajectory are not in the scenario")
    lo, hi = (float(v) for v in speed_limits_kt)
    q = limits.resolution
    rows, valid = _padded(tracks)  # (A, L, 5), (A, L)
    t, hdg, spd = rows[..., 0], deg_to_rad(rows[..., 3]), rows[..., 4]
    replayed = tuple(a for a in ids if a in set(replayed))
    vehicle = valid & torch.tensor([a not in replayed for a in ids])[:, None]  # the rows the vehicle flew

    # envelope, per sample
    excess = envelope_excess_kt(spd, lo, hi)
    tol = torch.full_like(excess, limits.envelope_tolerance_kt)
    envelope = _worst(ids, "envelope", "kt", excess, tol, excess, excess - q / 2 > tol, vehicle, t, spd)

    # rates, per interval between consecutive rows; reported at the later row, the turn judged at
    # the interval's faster end
    interval = vehicle[:, 1:] & vehicle[:, :-1]  # (A, L - 1)
    dt = torch.diff(t, dim=-1)
    t_end, v_end = t[:, 1:], spd[:, 1:]
    v_fast = interval_speed_kt(spd)
    accel = speed_rate_kt_s(spd, t).abs()
    accel_lo = (torch.diff(spd, dim=-1).abs() - q).clamp_min(0.0) / ((dt + q) * S_PER_MIN)
    own = accel_limits_kt_s or {}
    a_lim = torch.tensor([limits.accel_limit_kt_s if own.get(a) is None else float(own[a]) for a in ids],
                         dtype=accel.dtype).unsqueeze(-1).expand_as(accel)
    acceleration = _worst(ids, "acceleration", "kt/s", accel, a_lim, accel, accel_lo > a_lim, interval, t_end, v_end)

    omega = turn_rate_rad_min(hdg, t).abs()  # rad/min
    omega_lo = (wrap_angle(torch.diff(hdg, dim=-1)).abs() - deg_to_rad(q)).clamp_min(0.0) / (dt + q)
    allowed = G_NM_PER_MIN2 * math.tan(deg_to_rad(limits.bank_deg)) / kt_to_nm_per_min(v_fast.clamp_min(1e-9))
    fails = bank_ratio(omega_lo, (v_fast - q / 2).clamp_min(0.0), limits.bank_deg) > 1.0
    heading = _worst(ids, "heading_rate", "deg/min", rad_to_deg(omega), rad_to_deg(allowed),
                     bank_ratio(omega, v_fast, limits.bank_deg), fails, interval, t_end, v_fast)

    separation = _separation(ids, rows, valid, torch.tensor([float(radii_nm[a]) for a in ids],
                                                            dtype=torch.float64), q)
    results = (separation, envelope, heading, acceleration)

    def extreme(value: torch.Tensor, mask: torch.Tensor, times: torch.Tensor, speeds: torch.Tensor,
                largest: bool = True) -> Extreme | None:
        if not bool(mask.any()):
            return None
        sign = 1.0 if largest else -1.0
        a, k = divmod(int(torch.where(mask, sign * value, -math.inf).argmax()), value.shape[1])
        return Extreme(float(value[a, k]), ids[a], float(times[a, k]), float(speeds[a, k]))

    return Audit(
        scenario=scenario, n_aircraft=len(ids), n_samples=int(valid.sum()),
        t_range_min=(float(t[valid].min()), float(t[valid].max())), speed_limits_kt=(lo, hi), limits=limits,
        checks=tuple(r[0] for r in results),
        aircraft={a: tuple(r[1][i] for r in results) for i, a in enumerate(ids)},
        slowest=extreme(spd, vehicle, t, spd, largest=False), fastest=extreme(spd, vehicle, t, spd),
        sharpest_turn=extreme(rad_to_deg(omega), interval, t_end, v_end), replayed=replayed)


def audit_run(run_dir: str | Path, limits: AuditLimits = AuditLimits()) -> Audit:
    """The audit of a run directory (``trajectory.csv`` and ``result.json``, as ``nftorch run`` and
    ``simulate`` write them: :func:`nftorch.run_dir.read_run_dir`); ConfigError naming a missing or
    malformed file."""
    from .run_dir import read_run_dir

    run_dir = Path(run_dir)
    _, scenario, tracks = read_run_dir(run_dir)
    radii = {a.id: a.radius_nm for a in scenario.aircraft}
    own = dict(zip(scenario.ids, scenario.accel_limits_kt_s(None)))  # the scenario's or aircraft's own
    replayed = [a.id for a in scenario.aircraft if a.track is not None]
    try:
        return audit_tracks(tracks, radii, scenario.speed_limits_kt, limits, scenario.name, own, replayed)
    except ConfigError as e:
        raise ConfigError(f"{run_dir}: {e}") from None
