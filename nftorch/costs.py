"""MPC costs, paper eq. (12)-(14), on batched trajectories (interface units: nm, kt, rad).

Every cost sees the constraint check of :func:`constraint_violation`: a candidate is *feasible* when
every aircraft, at every substep while it is flying (substeps 1..K; the initial state is given),
keeps its speed inside the envelope, never loses separation, and (if a turn-rate limit is set)
turns no faster than it. ``D(i)`` is the distance of aircraft ``i`` from its final destination at
the end of the horizon, 0 once it has arrived (it has left the sector).

    "feasibility"        (12)  1 if feasible else 100
    "distance"           (13)  sum_i D(i) if feasible else inf
    "straightness"       (14)  sum_i D(i) (prod_j |dtheta_ij|)^(1/N) if feasible else inf
    "straightness-reg"         sum_i D(i) (prod_j (|dtheta_ij| + eps_theta))^(1/N) if feasible else inf
    "detour"                   sum_i D(i) + w (L(i) - (D0(i) - D(i))) + w S(i) if feasible else inf

``dtheta_ij`` is the heading change of aircraft ``i`` over segment ``j`` in radians (net turn of the
continuous heading). In the literal (14) a single straight segment zeroes an aircraft's term
whatever its distance; the regularised form adds ``eps_theta`` (default 1 degree) to every factor.
``"detour"`` (not in the paper) adds to (13) ``w`` (default 4) times each aircraft's detour over the
horizon: the path ``L(i)`` it flies minus the progress ``D0(i) - D(i)`` it makes towards its
destination (0 on the direct route). Under (13) alone a turn of 10 degrees held for the whole
horizon costs about 2 nm of progress, less than a 25 kt speed difference gains, so the cheapest
resolution is often a detour; the weight makes a nm of detour cost more than a nm of progress.
With filed speeds (:attr:`CostContext.filed_speeds_kt`, the vehicle's
:attr:`~nftorch.simulation.ModelConfig.filed_speed`) it also counts each aircraft's speed change as a
manoeuvre of the same weight: ``S(i)`` the integral over the horizon of ``|u_i - u_filed,i|`` while
it flies (nm: the distance the speed change gains or loses), 0 when no filed speed is given.
A new cost is a class with ``__call__(traj, ctx) -> CostEval`` registered with :func:`register_cost`.

Gradient refinement (:mod:`nftorch.refine`) minimises a cost's smooth surrogate, :func:`soft_cost`:
the class's ``soft_performance(traj, ctx, temps)`` plus :func:`soft_barrier`, the smooth version of
the constraint check (temperatures in :class:`SoftCostTemps`)::

    envelope     sum over flying substeps of  w_u * hinge_tau_u(lo - u) + w_u * hinge_tau_u(u - hi)   (kt min)
    separation   sum over flying pairs/substeps  w_sep * hinge_tau_d(r_i + r_j + margin - d_ij)       (nm min)
    turn rate    w_omega * hinge(|omega| - limit)                                   (if a limit is set)
    (12)         1 + barrier
    (13)         sum_i D(i) + barrier
    (14)         sum_i D(i) (prod_j absh_tau(dtheta_ij) (+ eps))^(1/N) + barrier
    "detour"     its performance + barrier

``hinge_tau`` is the Huber hinge: 0 for ``x <= 0``, ``x^2 / (2 tau)`` up to ``tau``, ``x - tau/2``
beyond: C1 and *exactly zero inside the constraint set*, so the surrogate equals the hard cost on
feasible trajectories that keep a margin (the finite barrier replaces the infinity elsewhere).
``absh_tau`` is the Huber absolute value, equal to ``|x|`` for ``|x| >= tau``. A cost without
``soft_performance`` cannot be refined (:func:`check_refinable`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, NamedTuple

import torch

from .errors import ConfigError
from .physics.geometry import masked_pairwise_distances, planar_norm, step_lengths
from .rollout import Trajectory
from .units import nm_per_min_to_kt


@dataclass(frozen=True)
class CostContext:
    """What the costs compare a trajectory against (interface units).

    destinations_nm: ``(A, 2)``; radii_nm: ``(A,)``; speed_limits_kt: ``(lo, hi)``;
    turn_rate_limit: rad/min or None; check_separation: count a loss of separation as infeasible;
    unplanned: None, or ``(A,)`` bool, aircraft the plan does not reach (a lost ground link): their
    speed and turn rate are not the plan's to keep, so only their separation from others is checked.
    filed_speeds_kt: None, or ``(A,)`` the filed speeds a speed change is measured from (the
    ``detour`` cost's ``S(i)``).
    uncommanded: None, or ``(A,)`` bool, aircraft no plan commands (non-cooperative): the separation of
    a pair of two of them is no plan's to keep, so it is not checked (each one's separation from the
    commanded aircraft is).
    """

    destinations_nm: torch.Tensor
    radii_nm: torch.Tensor
    speed_limits_kt: tuple[float, float]
    turn_rate_limit: float | None = None
    check_separation: bool = True
    unplanned: torch.Tensor | None = None
    filed_speeds_kt: torch.Tensor | None = None
    uncommanded: torch.Tensor | None = None


class CostEval(NamedTuple):
    """``value`` ``(B,)`` the cost (inf where infeasible for (13)-(14)); ``feasible`` ``(B,)`` bool;
    ``violation`` ``(B,)`` >= 0, how far from feasible (kt-minutes of envelope excess plus heavily
    weighted separation and turn-rate excess), used to rank candidates when none is feasible."""

    value: torch.Tensor
    feasible: torch.Tensor
    violation: torch.Tensor


def better(value_a, violation_a, value_b, violation_b):
    """The one ranking rule of candidates and plans: ``a`` is better than ``b`` when it costs less,
    or costs the same and violates the constraints less. Elementwise on tensors, or on floats."""
    return (value_a < value_b) | ((value_a == value_b) & (violation_a < violation_b))


def ranking(ev: CostEval) -> list[int]:
    """The candidates of ``ev`` best first, by the rule of :func:`better` (a stable order: the
    first of equals first; non-finite costs last, ranked by their violation)."""
    keys = list(zip(ev.value.double().tolist(), ev.violation.double().tolist()))
    return sorted(range(len(keys)), key=keys.__getitem__)


@dataclass(frozen=True)
class SoftCostTemps:
    """Temperatures and weights of the softened costs.

    tau_speed_kt: hinge width of the envelope penalty; w_speed: weight per kt-minute.
    tau_sep_nm / margin_nm / w_sep: separation hinge width, extra margin beyond r_i + r_j, weight
    per nm-minute. tau_theta_rad: Huber width of |dtheta|. w_turn: weight per rad-minute over the
    turn-rate limit.
    """

    tau_speed_kt: float = 5.0
    w_speed: float = 10.0
    tau_sep_nm: float = 1.0
    margin_nm: float = 1.0
    w_sep: float = 1000.0
    tau_theta_rad: float = math.radians(0.5)
    w_turn: float = 1000.0


#: elements of one time chunk of the pairwise separation check (bounds its memory, ~16 MB a tensor)
_PAIR_CHUNK = 1 << 22

Penalty = Callable[[torch.Tensor], torch.Tensor]


def _counted(traj: Trajectory) -> torch.Tensor:
    """``(B, A, K)`` bool: the samples the constraints apply to, 1..K of aircraft flying at the start
    of the substep that leads to them (an arrival's last sample) or at its end (an entry's first
    sample: an aircraft is in the air from its entry on, so a loss of separation at the very sample
    it enters at counts, as every metric counts it). Without entries the second set is inside the
    first, so a closed encounter's samples are those flying at the start of the substep."""
    return traj.active[:, :, :-1] | traj.active[:, :, 1:]


def _planned(flying: torch.Tensor, ctx: CostContext) -> torch.Tensor:
    """``flying`` without the aircraft the plan does not reach (their envelope and turn rate are not
    checked, :attr:`CostContext.unplanned`)."""
    if ctx.unplanned is None:
        return flying
    return flying & ~ctx.unplanned.to(flying.device).view(1, -1, 1)


def _envelope_excess(speed_kt: torch.Tensor, ctx: CostContext, penalty: Penalty) -> torch.Tensor:
    """``penalty`` of the speed below and above the envelope, summed."""
    lo, hi = ctx.speed_limits_kt
    return penalty(lo - speed_kt) + penalty(speed_kt - hi)


def _turn_excess(traj: Trajectory, ctx: CostContext, penalty: Penalty) -> torch.Tensor:
    """``penalty`` of the turn rate beyond the limit (``ctx.turn_rate_limit`` not None)."""
    return penalty(traj.inputs[..., 1].abs() - ctx.turn_rate_limit)


def _excess(x: torch.Tensor) -> torch.Tensor:
    return x.clamp_min_(0)


def _boxes_within(x: torch.Tensor, y: torch.Tensor, flying: torch.Tensor, i: torch.Tensor, j: torch.Tensor,
                  limit: torch.Tensor) -> torch.Tensor:
    """``(P,)`` bool: pairs ``(i, j)`` whose bounding boxes over the flying samples ``(B, A, K)`` come
    within ``limit`` ``(P,)`` of each other in some candidate. The other pairs are farther apart than
    ``limit`` at every sample of every candidate, so they cannot intrude: skipping them is exact."""
    inf = torch.tensor(math.inf, dtype=x.dtype, device=x.device)
    lo_x, hi_x = torch.where(flying, x, inf).amin(-1), torch.where(flying, x, -inf).amax(-1)  # (B, A)
    lo_y, hi_y = torch.where(flying, y, inf).amin(-1), torch.where(flying, y, -inf).amax(-1)
    near = ((lo_x[:, i] - hi_x[:, j] <= limit) & (lo_x[:, j] - hi_x[:, i] <= limit)
            & (lo_y[:, i] - hi_y[:, j] <= limit) & (lo_y[:, j] - hi_y[:, i] <= limit))  # (B, P)
    return near.any(0)


def aircraft_violation(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B, A)`` each aircraft's share of :func:`constraint_violation`: its own envelope and turn-rate
    excess plus half of the separation intrusion of every pair it belongs to (so the row sums are
    the candidates' total violation). An aircraft's entry is 0 exactly when it keeps the envelope
    (and the turn-rate limit) and loses separation with no one.

    The separation term runs over unordered pairs ``i < j`` in time chunks of at most
    ``_PAIR_CHUNK`` pair-samples, so that its memory stays bounded at any ``B``, ``A`` and horizon;
    distances are taken in internal units, then scaled. Pairs whose bounding boxes stay apart in
    every candidate are skipped (:func:`_boxes_within`).
    """
    flying = _counted(traj)
    states = traj.states[:, :, 1:]
    dtype = states.dtype
    fly = _planned(flying, ctx).to(dtype)
    speed = states[..., 3] * nm_per_min_to_kt(traj.length_scale_nm)
    excess = _envelope_excess(speed, ctx, _excess)
    total = (excess * fly).sum(2) * traj.dt  # (B, A)
    if ctx.turn_rate_limit is not None:
        over = _turn_excess(traj, ctx, _excess)
        total = total + 1e3 * (over * fly).sum(2) * traj.dt
    n = states.shape[1]
    if ctx.check_separation and n > 1:
        i, j = torch.triu_indices(n, n, 1, device=states.device)  # (P,) pairs i < j
        radii = ctx.radii_nm.to(dtype)
        limit = ((radii[i] + radii[j]) / traj.length_scale_nm).unsqueeze(-1)  # (P, 1), internal units
        # an aircraft not flying is parked far outside the workspace, at its own spot (1e3 (i + 1), 0):
        # its pairs are then never in conflict, without masking every pair
        park = 1e3 * torch.arange(1, n + 1, dtype=dtype, device=states.device).unsqueeze(-1)  # (A, 1)
        x = torch.where(flying, states[..., 0], park)  # (B, A, K)
        y = torch.where(flying, states[..., 1], 0.0)
        near = _boxes_within(states[..., 0], states[..., 1], flying, i, j, limit.squeeze(-1))
        if ctx.uncommanded is not None:  # two aircraft no plan commands: no plan's separation to keep
            unc = ctx.uncommanded.to(states.device)
            near = near & ~(unc[i] & unc[j])
        i, j, limit = i[near], j[near], limit[near]
        chunk = max(1, _PAIR_CHUNK // max(1, x.shape[0] * i.numel()))
        intrusion = torch.zeros(x.shape[0], i.numel(), dtype=dtype, device=states.device)  # (B, P)
        for k in range(0, x.shape[-1], chunk):
            xs, ys = x[..., k : k + chunk], y[..., k : k + chunk]
            dist = torch.hypot(xs[:, i] - xs[:, j], ys[:, i] - ys[:, j])  # (B, P, chunk)
            intrusion = intrusion + (limit - dist).clamp_min_(0).sum(2)
        # the ordered-pair sum: each unordered pair counted twice, once for each of its aircraft
        share = (1e3 * traj.length_scale_nm * traj.dt) * intrusion
        total = total.index_add(1, i, share).index_add(1, j, share)
    return total


def separation_violation(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B,)`` the separation part of :func:`constraint_violation` alone (the predicted intrusion,
    without the envelope and turn-rate terms)."""
    inf = math.inf
    return constraint_violation(traj, replace(ctx, speed_limits_kt=(-inf, inf), turn_rate_limit=None))


def constraint_violation(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B,)`` total constraint violation; 0 exactly when the candidate is feasible: the sum over
    aircraft of :func:`aircraft_violation`."""
    return aircraft_violation(traj, ctx).sum(1)


def hinge(x: torch.Tensor, tau: float) -> torch.Tensor:
    """Huber hinge: 0 for x <= 0, x^2/(2 tau) on (0, tau), x - tau/2 beyond (C1)."""
    pos = x.clamp_min(0.0)
    return torch.where(pos < tau, pos * pos / (2.0 * tau), pos - 0.5 * tau)


def huber_abs(x: torch.Tensor, tau: float) -> torch.Tensor:
    """Huber absolute value: |x| for |x| >= tau, x^2/(2 tau) + tau/2 inside (C1, >= tau/2)."""
    a = x.abs()
    return torch.where(a >= tau, a, x * x / (2.0 * tau) + 0.5 * tau)


def soft_barrier(traj: Trajectory, ctx: CostContext, temps: SoftCostTemps) -> torch.Tensor:
    """``(B,)`` the smooth version of :func:`constraint_violation` (same samples, same excesses through
    the Huber hinge, separation with a margin), exactly 0 on trajectories feasible with margin."""
    flying = _counted(traj)
    planned = _planned(flying, ctx)
    speed = traj.speeds_kt[:, :, 1:]
    pen = _envelope_excess(speed, ctx, lambda v: hinge(v, temps.tau_speed_kt))
    total = temps.w_speed * torch.where(planned, pen, torch.zeros_like(pen)).sum((1, 2)) * traj.dt
    if ctx.turn_rate_limit is not None:
        over = _turn_excess(traj, ctx, lambda v: hinge(v, 1e-3))
        total = total + temps.w_turn * torch.where(planned, over, torch.zeros_like(over)).sum((1, 2)) * traj.dt
    n = traj.states.shape[1]
    if ctx.check_separation and n > 1:
        pos = traj.positions_nm[:, :, 1:]
        # (B, A, A, K), inf (so no penalty) unless both fly; finite gradients for the refiner
        dist = masked_pairwise_distances(pos[..., 0], pos[..., 1], flying, differentiable=True)
        limit = (ctx.radii_nm.unsqueeze(0) + ctx.radii_nm.unsqueeze(1)).to(dist).unsqueeze(-1) + temps.margin_nm
        pen = hinge(limit - dist, temps.tau_sep_nm)
        if ctx.uncommanded is not None:  # as in aircraft_violation: no pair of two uncommanded aircraft
            unc = ctx.uncommanded.to(pen.device)
            pen = torch.where((unc.unsqueeze(0) & unc.unsqueeze(1)).view(1, n, n, 1), torch.zeros_like(pen), pen)
        total = total + temps.w_sep * pen.sum((1, 2, 3)) * traj.dt / 2
    return total


def final_distances_nm(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B, A)`` distance to the final destination at the end of the horizon, 0 once arrived."""
    final = traj.states[:, :, -1, :2] * traj.length_scale_nm  # only the last sample, not all positions_nm
    d = planar_norm(final - ctx.destinations_nm.to(final))
    return torch.where(traj.active[:, :, -1], d, torch.zeros_like(d))


def detours_nm(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B, A)`` path flown over the horizon minus the progress made towards the destination."""
    start = traj.states[:, :, 0, :2] * traj.length_scale_nm
    d0 = planar_norm(start - ctx.destinations_nm.to(start))
    flying = traj.active[:, :, :-1].to(start.dtype)
    steps = step_lengths(traj.states[..., 0], traj.states[..., 1])  # (B, A, K)
    path = (steps * flying).sum(-1) * traj.length_scale_nm
    final = traj.states[:, :, -1, :2] * traj.length_scale_nm
    d = planar_norm(final - ctx.destinations_nm.to(final))
    return (path - (d0 - d)).clamp_min(0.0)  # >= 0 by the triangle inequality, up to round-off


def speed_changes_nm(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B, A)`` ``S(i)``: the integral of ``|u_i - u_filed,i|`` over the substeps aircraft ``i``
    flies (nm); zeros without filed speeds (:attr:`CostContext.filed_speeds_kt`)."""
    if ctx.filed_speeds_kt is None:
        return traj.states.new_zeros(traj.states.shape[:2])
    speed = traj.speeds_kt[:, :, 1:]  # (B, A, K): the speed each flying substep leads to
    off = (speed - ctx.filed_speeds_kt.to(speed).view(1, -1, 1)).abs() * _counted(traj).to(speed.dtype)
    return off.sum(-1) * (traj.dt / 60.0)


def heading_changes(traj: Trajectory) -> torch.Tensor:
    """``(B, A, N)`` ``|theta(t + jT) - theta(t + (j-1)T)|`` in radians (continuous heading)."""
    theta = traj.segment_boundaries()[..., 2]
    return (theta[..., 1:] - theta[..., :-1]).abs()


class FeasibilityCost:
    """Eq. (12): 1 if feasible, else 100."""

    name = "feasibility"

    def __call__(self, traj: Trajectory, ctx: CostContext) -> CostEval:
        violation = constraint_violation(traj, ctx)
        feasible = violation == 0
        value = torch.where(feasible, torch.ones_like(violation), torch.full_like(violation, 100.0))
        return CostEval(value, feasible, violation)

    def soft_performance(self, traj: Trajectory, ctx: CostContext, temps: SoftCostTemps) -> torch.Tensor:
        return torch.ones(traj.states.shape[0], dtype=traj.states.dtype, device=traj.states.device)


class DistanceCost:
    """Eq. (13): sum of distances to destination at the end of the horizon, inf if infeasible."""

    name = "distance"

    def performance(self, traj: Trajectory, ctx: CostContext) -> torch.Tensor:
        return final_distances_nm(traj, ctx).sum(-1)

    def __call__(self, traj: Trajectory, ctx: CostContext) -> CostEval:
        violation = constraint_violation(traj, ctx)
        feasible = violation == 0
        perf = self.performance(traj, ctx)
        return CostEval(torch.where(feasible, perf, torch.full_like(perf, math.inf)), feasible, violation)

    def soft_performance(self, traj: Trajectory, ctx: CostContext, temps: SoftCostTemps) -> torch.Tensor:
        """The performance term of the surrogate (:meth:`performance`, already smooth)."""
        return self.performance(traj, ctx)


class StraightnessCost(DistanceCost):
    """Eq. (14) literal: distance times the geometric mean of per-segment heading changes."""

    name = "straightness"
    eps_theta = 0.0

    def performance(self, traj: Trajectory, ctx: CostContext) -> torch.Tensor:
        dtheta = heading_changes(traj) + self.eps_theta
        # geometric mean in log space; log(0) = -inf -> mean 0, exactly as the literal product
        geo = torch.exp(torch.log(dtheta).mean(-1))
        return (final_distances_nm(traj, ctx) * geo).sum(-1)

    def soft_performance(self, traj: Trajectory, ctx: CostContext, temps: SoftCostTemps) -> torch.Tensor:
        """:meth:`performance` with ``|dtheta|`` through the Huber absolute value."""
        dtheta = huber_abs(heading_changes(traj), temps.tau_theta_rad) + self.eps_theta
        geo = torch.exp(torch.log(dtheta).mean(-1))
        return (final_distances_nm(traj, ctx) * geo).sum(-1)


class RegularisedStraightnessCost(StraightnessCost):
    """Eq. (14) with every heading-change factor offset by ``eps_theta`` = 1 degree."""

    name = "straightness-reg"
    eps_theta = math.radians(1.0)


class DetourCost(DistanceCost):
    """Eq. (13) plus ``detour_weight`` times the aircraft's detours (see the module docstring)."""

    name = "detour"
    detour_weight = 4.0

    def performance(self, traj: Trajectory, ctx: CostContext) -> torch.Tensor:
        manoeuvres = detours_nm(traj, ctx) + speed_changes_nm(traj, ctx)  # the latter 0 without filed speeds
        return final_distances_nm(traj, ctx).sum(-1) + self.detour_weight * manoeuvres.sum(-1)

    def soft_performance(self, traj: Trajectory, ctx: CostContext, temps: SoftCostTemps) -> torch.Tensor:
        """:meth:`performance` (smooth but for ``|u - u_filed|`` at 0, which is where a held filed
        speed sits)."""
        return self.performance(traj, ctx)


COSTS: dict[str, type] = {}


def register_cost(cls):
    """Add a cost class to :data:`COSTS` under ``cls.name`` (usable as a decorator)."""
    COSTS[cls.name] = cls
    return cls


for _cls in (FeasibilityCost, DistanceCost, StraightnessCost, RegularisedStraightnessCost, DetourCost):
    register_cost(_cls)


def make_cost(name: str):
    try:
        return COSTS[name]()
    except KeyError:
        raise ConfigError(f"unknown cost {name!r}; known: {sorted(COSTS)}") from None


def _owner(cls: type, attr: str) -> type | None:
    """The class of ``cls``'s MRO that defines ``attr``, None if none does."""
    return next((c for c in cls.__mro__ if attr in vars(c)), None)


def _refinable(cls: type) -> bool:
    """``cls`` defines ``soft_performance`` no higher up than its ``performance`` (a subclass that
    changes the performance must soften it too: it does not inherit its parent's surrogate)."""
    soft, perf = _owner(cls, "soft_performance"), _owner(cls, "performance")
    return soft is not None and (perf is None or issubclass(soft, perf))


def check_refinable(name: str):
    """An instance of the cost ``name`` if it has a softened surrogate, else ConfigError."""
    cls = COSTS.get(name)
    if cls is None or not _refinable(cls):
        known = sorted(k for k, c in COSTS.items() if _refinable(c))
        raise ConfigError(f"cost {name!r} has no softened surrogate (a soft_performance(traj, ctx, temps) method "
                          f"beside its performance), so it cannot be refined; refinable: {known}")
    return cls()


def soft_cost(name: str, traj: Trajectory, ctx: CostContext, temps: SoftCostTemps = SoftCostTemps()) -> torch.Tensor:
    """``(B,)`` the softened version of cost ``name``: smooth performance plus finite barrier."""
    return check_refinable(name).soft_performance(traj, ctx, temps) + soft_barrier(traj, ctx, temps)
