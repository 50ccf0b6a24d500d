"""Conflict-detection-and-resolution metrics of one executed trajectory (interface units).

Every metric counts an aircraft only while it is in the air: from its entry (``enter_min``; the
sample it enters at, ``entry_step``) to its arrival. Times stay on the run's clock; what is measured
per flight (delay, time ratio) is measured from the aircraft's entry (``entry_time_min``).

* ``min_separation_nm``: smallest centre-to-centre distance between two aircraft that are both
  still flying (an aircraft that has arrived has left the sector).
* ``los_count``: number of aircraft pairs that lost separation (closer than ``r_i + r_j``) at
  least once; ``los_events`` lists them with the time and distance of the closest approach.
* ``max_speed_kt`` / ``min_speed_kt`` / ``speed_violation_fraction``: over the samples at which an
  aircraft is flying (before it arrives); the fraction counts aircraft-samples outside the envelope.
  Like the flyability maxima below, they are the vehicle's: over the aircraft whose motion the
  vehicle produces, not the replayed ones (``replayed``).
* Flyability, the quantities :mod:`nftorch.audit` checks (NaN where nothing was flown):
  ``max_envelope_excess_kt``, how far a flown speed lies outside the envelope (0 inside), over the
  same samples as ``min_speed_kt``; ``max_accel_kt_s``, ``max_turn_rate_deg_min`` and
  ``max_bank_ratio`` over the substeps an aircraft starts flying (the one onto its arrival sample
  included), from consecutive samples of the trajectory's states (speed and heading differences
  over ``dt``: what a trajectory CSV shows, and measurable on any trajectory, a BlueSky one with
  no recorded inputs included; on nftorch's own they equal the applied ``inputs`` to rounding).
  The bank ratio is :func:`nftorch.audit.bank_ratio` at :data:`BANK_LIMIT_DEG`: ``|omega| V / (g
  tan 30 deg)``, ``V`` the faster of the substep's two speeds (so the turn is judged at every speed
  it is flown at), i.e. the tangent of the bank the turn needs over ``tan 30 deg``; above 1, beyond
  the 30 deg bank limit.
* ``replayed``: the aircraft that fly a recorded track (a non-cooperative aircraft's ``track``,
  :func:`nftorch.physics.substep.replay_states`), whose speed changes and turns are the recording's,
  not the vehicle's: left out of the speeds, the envelope figures and the flyability maxima, counted
  in everything else (separation, arrivals, paths). A non-cooperative aircraft without a track flies
  its route on the vehicle and is counted. None when no aircraft is replayed (then left out of
  ``to_dict``).
* ``arrival_time_min``: first time an aircraft is within ``Delta`` of its destination (after its
  entry), else None; ``entry_time_min``: when each aircraft entered, None for a closed encounter
  (everyone from the start; then left out of ``to_dict``).
* ``path_length_nm`` and ``extra_path_fraction``: flown distance against the direct route (with
  ``destinations_nm``, an arrived aircraft's remaining distance to its destination, at most
  ``Delta``, counts as flown).
* Fuel (:func:`fuel_summary`, needs the ``openap`` extra; not part of ``Metrics``): the fuel each
  aircraft burns level at a cruise altitude (:mod:`nftorch.fuel`) against the direct route flown at
  its filed (initial) speed, in kg and as a fraction.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Sequence

import torch

from .audit import bank_ratio, envelope_excess_kt, interval_speed_kt, speed_rate_kt_s, turn_rate_rad_min
from .fuel import DEFAULT_ALTITUDE_FT, direct_fuel_kg, fuel_burnt_kg, fuel_conditions
from .physics.geometry import masked_pairwise_distances, step_lengths
from .rollout import Trajectory, entry_samples
from .units import G_NM_PER_MIN2, kt_to_nm_per_min, rad_to_deg

if TYPE_CHECKING:
    from .scenario import Scenario

#: the bank angle ``Metrics.max_bank_ratio`` is relative to (deg)
BANK_LIMIT_DEG = 30.0


def _max(values: torch.Tensor) -> float:
    return float(values.max()) if values.numel() else math.nan


@dataclass
class Metrics:
    min_separation_nm: float
    los_count: int
    max_speed_kt: float
    min_speed_kt: float
    speed_violation_fraction: float
    arrival_time_min: dict[str, float | None]
    all_arrived: bool
    path_length_nm: dict[str, float]
    direct_distance_nm: dict[str, float]
    extra_path_fraction: dict[str, float | None]
    los_events: list[dict] = field(default_factory=list)
    wall_time_s: float = 0.0
    max_envelope_excess_kt: float = math.nan
    max_accel_kt_s: float = math.nan
    max_turn_rate_deg_min: float = math.nan
    max_bank_ratio: float = math.nan
    entry_time_min: dict[str, float] | None = None
    replayed: list[str] | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        for key in ("entry_time_min", "replayed"):  # a closed encounter of the vehicle alone: as before
            if d[key] is None:
                del d[key]
        return d

    def flight_time_min(self, name: str) -> float | None:
        """Aircraft ``name``'s time in the air from its entry to its arrival (None if it did not arrive)."""
        t = self.arrival_time_min[name]
        if t is None:
            return None
        return t - (0.0 if self.entry_time_min is None else self.entry_time_min[name])


#: pair-samples of :func:`closest_approaches` evaluated at once (each of its float64 temporaries is 8x this in bytes)
PAIR_SAMPLES_PER_CHUNK = 1 << 22
#: samples per chunk of :func:`closest_approaches` at most
SAMPLES_PER_CHUNK = 256


def closest_approaches(pos: torch.Tensor, flying: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each pair's closest approach while both fly: ``pos`` ``(A, K, 2)``, ``flying`` ``(A, K)`` bool.
    Returns ``(A, A)`` distances (``inf`` for a pair never flying together and on the diagonal) and the
    ``(A, A)`` sample of each (the first at that distance). Evaluated in chunks of samples, each on the
    aircraft flying anywhere in it, so memory stays bounded however long the trajectory is and however
    many aircraft enter over it (a day of traffic); the same values as the dense
    :func:`~nftorch.physics.geometry.masked_pairwise_distances` minimum."""
    n, k_total = flying.shape
    best = torch.full((n, n), math.inf, dtype=pos.dtype)
    best_k = torch.zeros(n, n, dtype=torch.long)
    k0 = 0
    while k0 < k_total:
        idx = flying[:, k0:k0 + SAMPLES_PER_CHUNK].any(1).nonzero().squeeze(1)
        step = max(1, min(SAMPLES_PER_CHUNK, PAIR_SAMPLES_PER_CHUNK // max(1, idx.numel() ** 2)))
        if idx.numel() > 1:
            sl = slice(k0, k0 + step)
            d = masked_pairwise_distances(pos[idx, sl, 0], pos[idx, sl, 1], flying[idx, sl])  # (a, a, t)
            m, k = d.min(-1)  # the first sample at the minimum
            rows, cols = idx.unsqueeze(1), idx.unsqueeze(0)
            better = m < best[rows, cols]  # strictly: an earlier chunk's sample wins a tie
            best[rows, cols] = torch.where(better, m, best[rows, cols])
            best_k[rows, cols] = torch.where(better, k + k0, best_k[rows, cols])
        k0 += step
    return best, best_k


def compute_metrics(
    traj: Trajectory,
    ids: tuple[str, ...],
    radii_nm: torch.Tensor,
    speed_limits_kt: tuple[float, float],
    direct_distance_nm: tuple[float, ...],
    start_time_min: float = 0.0,
    destinations_nm: torch.Tensor | None = None,
    entry_step: torch.Tensor | None = None,
    replayed: torch.Tensor | None = None,
) -> Metrics:
    """Metrics of candidate 0 of ``traj`` (the executed trajectory); ``entry_step`` ``(A,)``, the sample
    each aircraft entered at (:func:`~nftorch.rollout.entry_samples`; None: everyone from the start);
    ``replayed`` ``(A,)`` bool, the aircraft flying a recorded track (:func:`replayed_mask`; None or all
    False: none), left out of the speed and flyability figures."""
    pos = traj.positions_nm[0].double()  # (A, K+1, 2)
    speed = traj.speeds_kt[0].double()  # (A, K+1)
    active = traj.active[0]  # (A, K+1)
    n = len(ids)
    replayed = torch.zeros(n, dtype=torch.bool) if replayed is None else replayed.to(torch.bool).cpu()
    vehicle = active & ~replayed[:, None]  # (A, K+1): the samples the vehicle flies
    times = traj.times_min.double() + start_time_min

    # separation between aircraft both flying; an aircraft's arrival sample still counts
    flying = active.clone()
    flying[:, 1:] |= active[:, :-1]
    closest, when = closest_approaches(pos, flying)  # (A, A) each
    min_sep = float(closest.min()) if n > 1 else float("inf")
    limit = radii_nm.double().unsqueeze(1) + radii_nm.double().unsqueeze(0)
    pi, pj = (closest < limit).triu(1).nonzero().t()  # by (i, j)
    events = [{"pair": [ids[i], ids[j]], "t_min": float(times[when[i, j]]), "distance_nm": float(closest[i, j])}
              for i, j in zip(pi.tolist(), pj.tolist())]

    lo, hi = speed_limits_kt
    flown_speed = speed[vehicle]
    if flown_speed.numel():
        max_speed, min_speed = float(flown_speed.max()), float(flown_speed.min())
        outside = ((flown_speed < lo) | (flown_speed > hi)).double().mean()
        violation = float(outside)
    else:
        max_speed = min_speed = float("nan")
        violation = 0.0

    # flyability: each substep k -> k+1 an aircraft starts flying, at the speed it ends with
    stepping = vehicle[:, :-1]  # (A, K)
    t = times.expand_as(speed)  # (A, K+1)
    accel = speed_rate_kt_s(speed, t).abs()[stepping]
    omega = turn_rate_rad_min(traj.states[0, ..., 2].double(), t).abs()  # (A, K) rad/min
    ratio = bank_ratio(omega, interval_speed_kt(speed), BANK_LIMIT_DEG)[stepping]

    arrival = traj.arrival_step(entry_step)[0]
    k_total = active.shape[-1]
    arrival_time = {ids[i]: (float(times[int(arrival[i])]) if int(arrival[i]) < k_total else None) for i in range(n)}

    step_len = step_lengths(pos[..., 0], pos[..., 1])  # (A, K)
    path = step_len.sum(-1)
    path_length = {ids[i]: float(path[i]) for i in range(n)}
    direct = {ids[i]: float(direct_distance_nm[i]) for i in range(n)}
    # an arrived aircraft's path ends within Delta of its destination: the rest is counted as flown
    # straight, so a direct flight has extra path 0 whatever Delta is
    left = [0.0 if destinations_nm is None else float(torch.linalg.vector_norm(
        pos[i, min(int(arrival[i]), k_total - 1)] - destinations_nm[i].double())) for i in range(n)]
    extra = {
        ids[i]: ((path_length[ids[i]] + left[i]) / direct[ids[i]] - 1.0
                 if arrival_time[ids[i]] is not None and direct[ids[i]] > 0 else None)
        for i in range(n)
    }
    return Metrics(
        min_separation_nm=min_sep,
        los_count=len(events),
        max_speed_kt=max_speed,
        min_speed_kt=min_speed,
        speed_violation_fraction=violation,
        arrival_time_min=arrival_time,
        all_arrived=all(v is not None for v in arrival_time.values()),
        path_length_nm=path_length,
        direct_distance_nm=direct,
        extra_path_fraction=extra,
        los_events=events,
        max_envelope_excess_kt=_max(envelope_excess_kt(flown_speed, lo, hi)),
        max_accel_kt_s=_max(accel),
        max_turn_rate_deg_min=_max(rad_to_deg(omega[stepping])),
        max_bank_ratio=_max(ratio),
        entry_time_min=None if entry_step is None else {
            ids[i]: start_time_min + int(entry_step[i]) * traj.dt for i in range(n)},
        replayed=[ids[i] for i in replayed.nonzero().flatten().tolist()] or None,
    )


def replayed_mask(scenario: Scenario) -> torch.Tensor | None:
    """``(A,)`` bool: the aircraft of ``scenario`` that fly a recorded track (``Aircraft.track``), as
    ``simulate`` and the MPC plant replay it; None if none has one."""
    mask = torch.tensor([a.track is not None for a in scenario.aircraft], dtype=torch.bool)
    return mask if bool(mask.any()) else None


def scenario_entry_samples(traj: Trajectory, scenario: Scenario, start_time_min: float = 0.0) -> torch.Tensor | None:
    """``(A,)`` the sample of ``traj`` (starting at ``start_time_min``) each aircraft of ``scenario``
    enters at, or None for a closed encounter (everyone in the air from t = 0)."""
    if not scenario.has_entries:
        return None
    return entry_samples([a.enter_min for a in scenario.aircraft], traj.dt, start_time_min)


def scenario_metrics(traj: Trajectory, scenario: Scenario, start_time_min: float = 0.0) -> Metrics:
    """:func:`compute_metrics` of ``traj`` flown from ``scenario``: its aircraft's radii, speed limits,
    direct distances, destinations (arrival read at the destination), entries and replayed tracks."""
    return compute_metrics(traj, scenario.ids, scenario.radii(dtype=torch.float64), scenario.speed_limits_kt,
                           scenario.direct_distance_nm(), start_time_min=start_time_min,
                           destinations_nm=scenario.destinations(dtype=torch.float64)[:, :2],
                           entry_step=scenario_entry_samples(traj, scenario, start_time_min),
                           replayed=replayed_mask(scenario))


@dataclass
class EncounterSummary:
    """One encounter flown by one resolver, as the traffic benchmark and campaigns report it.

    ``delay``: :func:`delays_min`, arrival time minus the direct time ``(direct - Delta) / initial
    speed`` (0 for the unresolved straight-line flight), in minutes, over arrived aircraft;
    ``extra_path``: fraction of the direct route, over arrived aircraft; ``envelope_violation``:
    fraction of flying aircraft-samples outside the speed envelope; ``max_turn_rate_deg_min``: the
    largest executed turn rate, and ``max_bank_deg`` the bank angle a coordinated turn at that rate
    and the flown speed needs, ``atan(omega V / g)``, over all flying samples of the aircraft the
    vehicle flies (not those of ``Metrics.replayed``); ``max_time_ratio``: the largest
    arrival time over direct time (same direct time as the delay), over arrived aircraft whose direct
    time is at least :data:`MIN_RATIO_DIRECT_MIN` (an arrival time is resolved to one sample, so below
    that the ratio measures the sampling: a straight flight 0.2 nm outside its arrival disc gives 4.3).
    """

    n_aircraft: int
    los_pairs: int
    closest_approach_nm: float
    all_arrived: bool
    n_arrived: int
    mean_delay_min: float | None
    max_delay_min: float | None
    mean_extra_path: float | None
    max_extra_path: float | None
    envelope_violation: float
    max_turn_rate_deg_min: float
    max_bank_deg: float
    max_time_ratio: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


#: time ratios are taken over aircraft whose direct time is at least this (min)
MIN_RATIO_DIRECT_MIN = 1.0


def direct_time_min(direct_nm: float, arrival_radius_nm: float, speed_kt: float) -> float:
    """The direct time delays and time ratios are measured against: ``(direct - Delta)`` at ``speed_kt``."""
    return max(0.0, direct_nm - arrival_radius_nm) / kt_to_nm_per_min(speed_kt)


def delays_min(metrics: Metrics, initial_speeds_kt: Sequence[float],
               arrival_radius_nm: float) -> dict[str, float | None]:
    """Per aircraft (in the order of ``metrics.arrival_time_min``, the scenario's, as
    ``initial_speeds_kt``): its time in the air from entry to arrival (:meth:`Metrics.flight_time_min`)
    minus its direct time (:func:`direct_time_min`), in minutes, so a straight flight at its initial
    speed has delay 0 (to within a sample); None if it did not arrive. The delay of the traffic
    benchmark and of campaigns."""
    out: dict[str, float | None] = {}
    for i, name in enumerate(metrics.arrival_time_min):
        t = metrics.flight_time_min(name)
        direct_time = direct_time_min(metrics.direct_distance_nm[name], arrival_radius_nm, initial_speeds_kt[i])
        out[name] = None if t is None else t - direct_time
    return out


def time_ratio(arrival_time_min: float | None, direct_time: float) -> float | None:
    """Arrival time (the time in the air from entry, for an aircraft entering late) over direct time
    (:func:`direct_time_min`); None if the aircraft did not arrive or its direct time is under
    :data:`MIN_RATIO_DIRECT_MIN`."""
    if arrival_time_min is None or direct_time < MIN_RATIO_DIRECT_MIN:
        return None
    return arrival_time_min / direct_time


def encounter_summary(traj: Trajectory, metrics: Metrics, initial_speeds_kt: tuple[float, ...],
                      arrival_radius_nm: float) -> EncounterSummary:
    """The :class:`EncounterSummary` of an executed trajectory (candidate 0) and its metrics."""
    ids = list(metrics.arrival_time_min)
    delay = delays_min(metrics, initial_speeds_kt, arrival_radius_nm)
    delays, extras, ratios = [], [], []
    for i, name in enumerate(ids):
        t = metrics.flight_time_min(name)
        if t is None:
            continue
        delays.append(delay[name])
        direct_time = direct_time_min(metrics.direct_distance_nm[name], arrival_radius_nm, initial_speeds_kt[i])
        if (ratio := time_ratio(t, direct_time)) is not None:
            ratios.append(ratio)
        if metrics.extra_path_fraction[name] is not None:
            extras.append(metrics.extra_path_fraction[name])
    flying = traj.active[0, :, :-1].clone()
    if metrics.replayed:  # a recorded track's turns are the recording's, not the vehicle's
        flying[[ids.index(name) for name in metrics.replayed]] = False
    omega = traj.inputs[0, :, :, 1].abs().double()  # rad/min
    speed = kt_to_nm_per_min(traj.speeds_kt[0, :, 1:].double())  # nm/min after each substep
    omega = torch.where(flying, omega, torch.zeros_like(omega))
    bank = torch.rad2deg(torch.atan(omega * speed / G_NM_PER_MIN2))
    return EncounterSummary(
        n_aircraft=len(ids),
        los_pairs=metrics.los_count,
        closest_approach_nm=metrics.min_separation_nm,
        all_arrived=metrics.all_arrived,
        n_arrived=len(delays),
        mean_delay_min=sum(delays) / len(delays) if delays else None,
        max_delay_min=max(delays) if delays else None,
        mean_extra_path=sum(extras) / len(extras) if extras else None,
        max_extra_path=max(extras) if extras else None,
        envelope_violation=metrics.speed_violation_fraction,
        max_turn_rate_deg_min=float(torch.rad2deg(omega.max())) if omega.numel() else 0.0,
        max_bank_deg=float(bank.max()) if bank.numel() else 0.0,
        max_time_ratio=max(ratios) if ratios else None,
    )


@dataclass
class FuelSummary:
    """Fuel of one executed trajectory (candidate 0), per aircraft id, against the direct route.

    ``fuel_kg``: burnt flying (:func:`nftorch.fuel.fuel_burnt_kg`), up to arrival or the end of the
    trajectory; an arrived aircraft's remaining distance to its destination (at most ``Delta``) counts
    as flown straight at its arrival speed, as for the extra path, so a direct flight at the filed speed
    has extra fuel 0; None where OpenAP's model overflows (speeds far below the envelope).
    ``direct_fuel_kg``: the direct distance flown level at the filed (initial) speed
    (:func:`nftorch.fuel.direct_fuel_kg`; None where the model overflows). ``extra_fuel_kg`` =
    ``fuel_kg - direct_fuel_kg`` and ``extra_fuel_fraction`` = ``fuel_kg / direct_fuel_kg - 1``, over
    arrived aircraft (None otherwise, and for a zero direct distance); the mean, maximum and total
    over those. ``types``, ``altitude_ft`` and ``mass_kg``: the conditions assumed for each aircraft.
    """

    types: dict[str, str]
    altitude_ft: dict[str, float]
    mass_kg: dict[str, float]
    fuel_kg: dict[str, float | None]
    direct_fuel_kg: dict[str, float | None]
    extra_fuel_kg: dict[str, float | None]
    extra_fuel_fraction: dict[str, float | None]
    mean_extra_fuel_fraction: float | None
    max_extra_fuel_fraction: float | None
    total_extra_fuel_kg: float | None

    def to_dict(self) -> dict:
        return asdict(self)


def fuel_summary(traj: Trajectory, scenario: Scenario, *, altitude_ft: float | Sequence[float] = DEFAULT_ALTITUDE_FT,
                 mass_kg: float | Sequence[float] | None = None) -> FuelSummary:
    """The :class:`FuelSummary` of ``traj`` (candidate 0, nftorch's or BlueSky's) flown from ``scenario``:
    each aircraft's type (:meth:`~nftorch.scenario.Scenario.aircraft_types`, default A320) level at
    ``altitude_ft`` (default FL350; a number or one per aircraft) with ``mass_kg`` (None: each type's
    reference mass, :func:`nftorch.fuel.reference_mass_kg`). Needs OpenAP (``pip install -e ".[openap]"``)."""
    ids = scenario.ids
    n = len(ids)
    types, alt, mass = fuel_conditions(scenario.aircraft_types(), n, altitude_ft, mass_kg)
    speed = traj.speeds_kt[0].double()  # (A, K + 1)
    active = traj.active[0]  # (A, K + 1)
    flown = fuel_burnt_kg(speed, active, traj.dt, types, altitude_ft=alt, mass_kg=mass)  # (A,)
    filed = [ac.speed_kt for ac in scenario.aircraft]
    direct = direct_fuel_kg(scenario.direct_distance_nm(), filed, types, altitude_ft=alt, mass_kg=mass)
    # an arrived aircraft's rest of the way (within Delta of its destination), straight at its arrival speed
    arrival = traj.arrival_step(scenario_entry_samples(traj, scenario))[0]
    k_total = active.shape[-1]
    pos = traj.positions_nm[0].double()
    dest = scenario.destinations(dtype=torch.float64)[:, :2]
    fuel: dict[str, float | None] = {}
    extra_kg: dict[str, float | None] = {}
    extra_frac: dict[str, float | None] = {}
    for i, name in enumerate(ids):
        arrived = int(arrival[i]) < k_total
        total = float(flown[i])
        if arrived:
            k = int(arrival[i])
            left = float(torch.linalg.vector_norm(pos[i, k] - dest[i]))
            v = float(speed[i, k])
            if left > 0.0 and v > 0.0:
                total += float(direct_fuel_kg(left, v, types[i], altitude_ft=alt[i], mass_kg=mass[i])[0])
        fuel[name] = total if math.isfinite(total) else None
        usable = arrived and fuel[name] is not None and math.isfinite(direct[i])
        extra_kg[name] = total - float(direct[i]) if usable else None
        extra_frac[name] = total / float(direct[i]) - 1.0 if usable and direct[i] > 0 else None
    fracs = [v for v in extra_frac.values() if v is not None]
    kgs = [v for v in extra_kg.values() if v is not None]
    return FuelSummary(
        types=dict(zip(ids, types)),
        altitude_ft={name: float(alt[i]) for i, name in enumerate(ids)},
        mass_kg={name: float(mass[i]) for i, name in enumerate(ids)},
        fuel_kg=fuel,
        direct_fuel_kg={name: float(d) if math.isfinite(d) else None for name, d in zip(ids, direct)},
        extra_fuel_kg=extra_kg,
        extra_fuel_fraction=extra_frac,
        mean_extra_fuel_fraction=sum(fracs) / len(fracs) if fracs else None,
        max_extra_fuel_fraction=max(fracs) if fracs else None,
        total_extra_fuel_kg=sum(kgs) if kgs else None,
    )


def eq8_cross_terms(traj: Trajectory, loop, candidate: int = 0) -> torch.Tensor:
    """``(A, K + 1)`` the cross terms of eq. (8), ``|sum_{j != i} grad_i Phi_j . J_i|``, along ``traj``.

    ``grad_i Phi_j`` is the derivative of aircraft ``j``'s navigation function (eq. (3), with the goal
    ``j`` flew at that sample) with respect to aircraft ``i``'s position, ``J_i`` aircraft ``i``'s unit
    heading; ``j`` runs over the aircraft flying at the sample. Internal units (1/min per unit speed,
    like ``M``). NaN where aircraft ``i`` is not flying. ``loop`` is the
    :class:`~nftorch.rollout.ClosedLoop` that flew ``traj`` (its radii and field parameters).
    Eq. (8) asks ``M_i`` to exceed this bound for the convergence argument of the paper's law.
    """
    from .physics.field import navigation_field

    states = traj.states[candidate].double()  # (A, K + 1, 4)
    active = traj.active[candidate].t()  # (K + 1, A)
    n_samples = states.shape[1]
    seg = (torch.arange(n_samples) // traj.steps_per_segment).clamp_max(traj.goals.shape[2] - 1)
    goal = traj.goals[candidate].double()[:, seg].transpose(0, 1)  # (K + 1, A, 3)
    with torch.enable_grad():
        q = states[..., :2].transpose(0, 1).detach().clone().requires_grad_(True)  # (K + 1, A, 2)
        phi = navigation_field(q, goal[..., :2], goal[..., 2], loop.radii.double(), loop.field, active).phi
        heading = states[..., 2].t()
        unit = torch.stack((torch.cos(heading), torch.sin(heading)), -1)  # J_i, (K + 1, A, 2)
        cross = torch.zeros_like(heading)
        n = phi.shape[-1]
        for j in range(n):
            (g,) = torch.autograd.grad(torch.where(active[:, j], phi[:, j], 0.0).sum(), q, retain_graph=j < n - 1)
            term = (g * unit).sum(-1)  # grad_i Phi_j . J_i for every i
            term[:, j] = 0.0
            cross = cross + term
    cross = torch.where(active, cross.abs(), torch.full_like(cross, float("nan")))
    return cross.t().detach()


def eq8_margin(traj: Trajectory, loop, candidate: int = 0) -> dict:
    """Eq. (8)'s premise along ``traj``: the largest cross term (:func:`eq8_cross_terms`) against the
    law's ``M``, where and when it occurs, the aircraft's closest other aircraft then (nm) and the
    fraction of flying aircraft-samples at which the cross terms exceed ``M``."""
    cross = eq8_cross_terms(traj, loop, candidate)
    m = float(loop.law.gains.m)
    flying = ~torch.isnan(cross)
    values = torch.where(flying, cross, torch.full_like(cross, -1.0))
    flat = int(values.argmax())
    i, k = divmod(flat, cross.shape[1])
    pos = traj.positions_nm[candidate, :, k].double()
    d = torch.linalg.vector_norm(pos - pos[i], dim=-1)
    d[i] = float("inf")
    d = torch.where(traj.active[candidate, :, k], d, torch.full_like(d, float("inf")))
    return {
        "m": m,
        "max_cross_term": float(values[i, k]),
        "aircraft": i,
        "time_min": k * traj.dt,
        "closest_other_nm": float(d.min()),
        "fraction_above_m": float((cross[flying] > m).double().mean()) if bool(flying.any()) else 0.0,
        "holds": bool(float(values[i, k]) < m),
    }
