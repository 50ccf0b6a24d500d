"""Batched closed-loop rollout: navigation field + control law + vehicle model over N segments.

Shapes (internal units, see :mod:`nftorch.units`): ``B`` candidates, ``A`` aircraft, ``N`` horizon
segments of ``S`` substeps of ``dt`` minutes each, ``K = N * S`` substeps in all.

Goals are given per segment, either as a tensor ``(B, A, N, 3)`` ``[x, y, theta_d]`` or as a callable
``goal_fn(segment, state (B, A, 4), active (B, A)) -> (B, A, 3)`` evaluated at the start of each
segment (used for goals relative to the aircraft's predicted position). An aircraft that comes
within ``arrival_radius`` of its *final destination* has arrived: it leaves the sector, i.e. it is
frozen in place and removed from every other aircraft's field from that substep on.

Everything is a differentiable torch computation (no in-place updates of tensors that need grad).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Union

import torch

from .errors import ConfigError, NumericalError
from .physics.control import ControlLaw, SaturatedDipolarNFLaw
from .physics.dynamics import step
from .physics.field import FieldParams, navigation_field
from .units import nm_per_min_to_kt, rad_to_deg, wrap_angle

GoalFn = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]
Goals = Union[torch.Tensor, GoalFn]


@dataclass(frozen=True)
class ClosedLoop:
    """What is fixed about the closed loop of one scenario (internal units).

    Attributes:
        radii: ``(A,)`` protected radii ``r_i``.
        destinations: ``(A, 3)`` final destinations ``[x, y, theta_d]``.
        length_scale_nm: the workspace radius ``R`` in nm (internal length 1).
        arrival_radius: ``Delta``, normalised.
        field: navigation-function parameters.
        law: the control law.
        dt: integration step (minutes).
    """

    radii: torch.Tensor
    destinations: torch.Tensor
    length_scale_nm: float
    arrival_radius: float
    field: FieldParams
    law: ControlLaw
    dt: float = 0.1

    def __post_init__(self) -> None:
        if not (self.dt > 0):
            raise ConfigError(f"integration step dt must be positive, got {self.dt!r} min")
        k_theta = getattr(getattr(self.law, "gains", None), "k_theta", None)
        if k_theta is not None and k_theta * self.dt >= 1.0:
            raise ConfigError(
                f"integration step dt={self.dt} min is too long for k_theta={k_theta}/min: need k_theta*dt < 1"
            )
        if not (self.arrival_radius > 0):
            raise ConfigError(f"arrival radius must be positive, got {self.arrival_radius!r}")

    @property
    def n_aircraft(self) -> int:
        return int(self.radii.shape[0])

    def to(self, device=None, dtype=None) -> "ClosedLoop":
        return replace(
            self, radii=self.radii.to(device=device, dtype=dtype), destinations=self.destinations.to(device, dtype)
        )


@dataclass
class Trajectory:
    """A batch of closed-loop trajectories (internal units unless a name says otherwise).

    Attributes:
        states: ``(B, A, K + 1, 4)`` ``[x, y, theta, u]`` at every substep, the initial state first.
        inputs: ``(B, A, K, 2)`` applied ``[a, omega]``.
        active: ``(B, A, K + 1)`` bool, False once an aircraft has arrived (or was inactive).
        goals: ``(B, A, N, 3)`` the goals ``[x, y, theta_d]`` flown in each segment.
        dt: substep (min); steps_per_segment: substeps per segment; length_scale_nm: ``R``.
    """

    states: torch.Tensor
    inputs: torch.Tensor
    active: torch.Tensor
    goals: torch.Tensor
    dt: float
    steps_per_segment: int
    length_scale_nm: float

    @property
    def n_steps(self) -> int:
        return int(self.inputs.shape[2])

    @property
    def times_min(self) -> torch.Tensor:
        """``(K + 1,)`` times of the samples (minutes from the rollout start)."""
        return torch.arange(self.n_steps + 1, dtype=self.states.dtype, device=self.states.device) * self.dt

    @property
    def positions_nm(self) -> torch.Tensor:
        return self.states[..., :2] * self.length_scale_nm

    @property
    def speeds_kt(self) -> torch.Tensor:
        return nm_per_min_to_kt(self.states[..., 3] * self.length_scale_nm)

    @property
    def headings_deg(self) -> torch.Tensor:
        """Headings wrapped to (-180, 180]."""
        return rad_to_deg(wrap_angle(self.states[..., 2]))

    @property
    def goals_nm(self) -> torch.Tensor:
        return self.goals[..., :2] * self.length_scale_nm

    def segment_boundaries(self) -> torch.Tensor:
        """``(B, A, N + 1, 4)`` states at the start of each segment and at the end of the horizon."""
        return self.states[:, :, :: self.steps_per_segment]

    def arrival_step(self) -> torch.Tensor:
        """``(B, A)`` index of the first inactive sample, ``K + 1`` for aircraft never arriving."""
        k1 = self.active.shape[-1]
        idx = torch.arange(k1, device=self.active.device).expand_as(self.active)
        return torch.where(self.active, torch.full_like(idx, k1), idx).amin(-1)


def rollout(
    loop: ClosedLoop,
    x0: torch.Tensor,
    goals: Goals,
    n_segments: int,
    steps_per_segment: int,
    active0: torch.Tensor | None = None,
) -> Trajectory:
    """Roll the closed loop out from ``x0`` ``(B, A, 4)`` over ``n_segments`` goal segments.

    Args:
        loop: the scenario's closed loop.
        x0: ``(B, A, 4)`` initial states (internal units).
        goals: ``(B, A, N, 3)`` goals per segment, or ``goal_fn(segment, state, active)``.
        n_segments: ``N``.
        steps_per_segment: substeps per segment (``T / dt``).
        active0: ``(B, A)`` bool, aircraft still flying at the start (default: all).

    Returns:
        the :class:`Trajectory` (``K = n_segments * steps_per_segment`` substeps).
    """
    if x0.dim() != 3 or x0.shape[-1] != 4 or x0.shape[1] != loop.n_aircraft:
        raise ConfigError(f"initial states must be (B, {loop.n_aircraft}, 4), got {tuple(x0.shape)}")
    if isinstance(goals, torch.Tensor) and (goals.dim() != 4 or goals.shape[2] < n_segments or goals.shape[-1] != 3):
        raise ConfigError(f"goals must be (B, A, N>={n_segments}, 3), got {tuple(goals.shape)}")
    batch = x0.shape[0]
    active = torch.ones(batch, loop.n_aircraft, dtype=torch.bool, device=x0.device) if active0 is None else active0
    dest = loop.destinations[:, :2]
    delta2 = loop.arrival_radius**2
    active = active & (((x0[..., :2] - dest) ** 2).sum(-1) >= delta2)

    state = x0
    states, inputs, actives, applied = [x0], [], [active], []
    for segment in range(n_segments):
        goal = goals[:, :, segment] if isinstance(goals, torch.Tensor) else goals(segment, state, active)
        applied.append(goal)
        goal_xy, goal_heading = goal[..., :2], goal[..., 2]
        for _ in range(steps_per_segment):
            field = navigation_field(state[..., :2], goal_xy, goal_heading, loop.radii, loop.field, active)
            new_state, u_in = step(state, loop.law(state, field, goal_xy), loop.dt)
            keep = active.unsqueeze(-1)
            state = torch.where(keep, new_state, state)
            inputs.append(torch.where(keep, u_in, torch.zeros_like(u_in)))
            active = active & (((state[..., :2] - dest) ** 2).sum(-1) >= delta2)
            states.append(state)
            actives.append(active)
    return Trajectory(
        states=torch.stack(states, 2),
        inputs=torch.stack(inputs, 2),
        active=torch.stack(actives, 2),
        goals=torch.stack(applied, 2),
        dt=loop.dt,
        steps_per_segment=steps_per_segment,
        length_scale_nm=loop.length_scale_nm,
    )


def check_finite(traj: Trajectory, ids: tuple[str, ...] | None = None, where: str = "rollout") -> None:
    """Raise :class:`NumericalError` naming the aircraft, quantity and time of the first non-finite value."""
    names = ("x", "y", "heading", "speed")
    for quantity, tensor in (("state", traj.states), ("input", traj.inputs)):
        bad = ~torch.isfinite(tensor)
        if bad.any():
            b, a, k, c = (int(v) for v in bad.nonzero()[0])
            label = ids[a] if ids is not None else f"#{a}"
            comp = names[c] if quantity == "state" else ("acceleration", "turn rate")[c]
            raise NumericalError(
                f"{where}: non-finite {comp} for aircraft {label!r} at t={k * traj.dt:.2f} min (candidate {b})"
            )


def default_law() -> ControlLaw:
    return SaturatedDipolarNFLaw()
