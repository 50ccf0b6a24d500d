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
    "detour"                   sum_i D(i) + w (L(i) - (D0(i) - D(i))) if feasible else inf

``dtheta_ij`` is the heading change of aircraft ``i`` over segment ``j`` in radians (net turn of the
continuous heading). In the literal (14) a single straight segment zeroes an aircraft's term
whatever its distance; the regularised form adds ``eps_theta`` (default 1 degree) to every factor.
``"detour"`` (not in the paper) adds to (13) ``w`` (default 4) times each aircraft's detour over the
horizon: the path ``L(i)`` it flies minus the progress ``D0(i) - D(i)`` it makes towards its
destination (0 on the direct route). Under (13) alone a turn of 10 degrees held for the whole
horizon costs about 2 nm of progress, less than a 25 kt speed difference gains, so the cheapest
resolution is often a detour; the weight makes a nm of detour cost more than a nm of progress.
A new cost is a class with ``__call__(traj, ctx) -> CostEval`` registered with :func:`register_cost`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from .errors import ConfigError
from .rollout import Trajectory
from .units import nm_per_min_to_kt


@dataclass(frozen=True)
class CostContext:
    """What the costs compare a trajectory against (interface units).

    destinations_nm: ``(A, 2)``; radii_nm: ``(A,)``; speed_limits_kt: ``(lo, hi)``;
    turn_rate_limit: rad/min or None; check_separation: count a loss of separation as infeasible.
    """

    destinations_nm: torch.Tensor
    radii_nm: torch.Tensor
    speed_limits_kt: tuple[float, float]
    turn_rate_limit: float | None = None
    check_separation: bool = True


class CostEval(NamedTuple):
    """``value`` ``(B,)`` the cost (inf where infeasible for (13)-(14)); ``feasible`` ``(B,)`` bool;
    ``violation`` ``(B,)`` >= 0, how far from feasible (kt-minutes of envelope excess plus heavily
    weighted separation and turn-rate excess), used to rank candidates when none is feasible."""

    value: torch.Tensor
    feasible: torch.Tensor
    violation: torch.Tensor


#: elements of one time chunk of the pairwise separation check (bounds its memory, ~16 MB a tensor)
_PAIR_CHUNK = 1 << 22


def constraint_violation(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B,)`` total constraint violation; 0 exactly when the candidate is feasible.

    The separation term runs over unordered pairs ``i < j`` (counted twice, as the ordered sum it
    equals) in time chunks of at most ``_PAIR_CHUNK`` pair-samples, so that its memory stays
    bounded at any ``B``, ``A`` and horizon; distances are taken in internal units, then scaled.
    """
    flying = traj.active[:, :, :-1]  # flying at the start of each substep -> sample k+1 counts
    states = traj.states[:, :, 1:]
    dtype = states.dtype
    fly = flying.to(dtype)
    speed = states[..., 3] * nm_per_min_to_kt(traj.length_scale_nm)
    lo, hi = ctx.speed_limits_kt
    excess = (lo - speed).clamp_min_(0) + (speed - hi).clamp_min_(0)
    total = (excess * fly).sum((1, 2)) * traj.dt
    if ctx.turn_rate_limit is not None:
        over = (traj.inputs[..., 1].abs() - ctx.turn_rate_limit).clamp_min_(0)
        total = total + 1e3 * (over * fly).sum((1, 2)) * traj.dt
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
        chunk = max(1, _PAIR_CHUNK // max(1, x.shape[0] * i.numel()))
        intrusion = torch.zeros(x.shape[0], dtype=dtype, device=states.device)
        for k in range(0, x.shape[-1], chunk):
            xs, ys = x[..., k : k + chunk], y[..., k : k + chunk]
            dist = torch.hypot(xs[:, i] - xs[:, j], ys[:, i] - ys[:, j])  # (B, P, chunk)
            intrusion = intrusion + (limit - dist).clamp_min_(0).sum((1, 2))
        total = total + (2e3 * traj.length_scale_nm * traj.dt) * intrusion
    return total


def final_distances_nm(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B, A)`` distance to the final destination at the end of the horizon, 0 once arrived."""
    final = traj.states[:, :, -1, :2] * traj.length_scale_nm  # only the last sample, not all positions_nm
    d = torch.linalg.vector_norm(final - ctx.destinations_nm.to(final), dim=-1)
    return torch.where(traj.active[:, :, -1], d, torch.zeros_like(d))


def detours_nm(traj: Trajectory, ctx: CostContext) -> torch.Tensor:
    """``(B, A)`` path flown over the horizon minus the progress made towards the destination."""
    start = traj.states[:, :, 0, :2] * traj.length_scale_nm
    d0 = torch.linalg.vector_norm(start - ctx.destinations_nm.to(start), dim=-1)
    flying = traj.active[:, :, :-1].to(start.dtype)
    q = traj.states[..., :2]
    steps = torch.linalg.vector_norm(q[:, :, 1:] - q[:, :, :-1], dim=-1)  # (B, A, K)
    path = (steps * flying).sum(-1) * traj.length_scale_nm
    final = traj.states[:, :, -1, :2] * traj.length_scale_nm
    d = torch.linalg.vector_norm(final - ctx.destinations_nm.to(final), dim=-1)
    return (path - (d0 - d)).clamp_min(0.0)  # >= 0 by the triangle inequality, up to round-off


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


class StraightnessCost(DistanceCost):
    """Eq. (14) literal: distance times the geometric mean of per-segment heading changes."""

    name = "straightness"
    eps_theta = 0.0

    def performance(self, traj: Trajectory, ctx: CostContext) -> torch.Tensor:
        dtheta = heading_changes(traj) + self.eps_theta
        # geometric mean in log space; log(0) = -inf -> mean 0, exactly as the literal product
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
        return final_distances_nm(traj, ctx).sum(-1) + self.detour_weight * detours_nm(traj, ctx).sum(-1)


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
