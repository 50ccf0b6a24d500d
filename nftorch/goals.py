"""The MPC's decision variable ``Theta``: intermediate goals, parameterised on a compact domain.

For every aircraft and horizon segment the planner chooses ``z = (z_range, z_bearing)`` in the unit
square ``[0, 1]^2`` (so ``Theta`` is a ``(A, N, 2)`` point of a compact cube, as the annealing
theory needs, and a uniform proposal is density 1). At the start of segment ``s`` of a rollout,
with the aircraft at ``q`` and its final destination at bearing ``psi_dest``::

    range   = r_min + z_range * (r_max - r_min)
    psi     = psi_ref + (2 z_bearing - 1) * delta_max      psi_ref: bearing to destination or heading
    goal    = q + range * [cos psi, sin psi]   pulled back along the ray to stay inside the workspace
    theta_d = psi                                          desired heading at the intermediate goal

and, with ``capture`` on, ``psi = psi_dest`` whenever ``range`` reaches past the destination (the
final approach: the aircraft is aimed through its destination and leaves the sector there); with
``extend`` also on, only if a turn can reach the destination, else ``psi = heading`` (fly on).

so every goal is reachable ("relative to the aircraft's predicted position"): it is placed from
where the rollout says the aircraft will be when the segment starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .errors import ConfigError
from .modes import GoalReference, coerce_modes
from .physics.dynamics import turn_radius as _turn_radius
from .physics.geometry import inside_turning_circle, planar_norm
from .rollout import ClosedLoop
from .units import wrap_angle


@dataclass(frozen=True)
class GoalDomain:
    """The compact goal domain (interface units).

    Attributes:
        range_nm: ``(r_min, r_max)``, distance of the goal ahead of the aircraft.
        bearing_deg: ``delta_max``, half-width of the bearing window.
        reference: ``"destination"`` (window centred on the bearing to the final destination) or
            ``"heading"`` (centred on the current heading).
        margin_nm: goals stay this far inside the workspace boundary (beyond the protected radius).
        capture: when a sampled range reaches past the final destination (and the window is
            centred on it), aim exactly at the destination: the goal then lies on the ray through
            the destination, beyond it, so the aircraft passes through ``Delta`` at cruise speed
            and leaves the sector (the final approach).
        extend: with ``capture``, do not aim at a destination that a turn from the current heading
            cannot reach (it lies inside a turning circle of :func:`turn_radius`): the goal is then
            placed straight ahead, so the aircraft flies on until the destination is reachable and
            captures it on the next try, instead of circling it.
    """

    range_nm: tuple[float, float] = (20.0, 150.0)
    bearing_deg: float = 30.0
    reference: GoalReference = GoalReference.DESTINATION
    margin_nm: float = 5.0
    capture: bool = True
    extend: bool = True

    def __post_init__(self) -> None:
        lo, hi = self.range_nm
        if not (0 < lo < hi <= 1e4):
            raise ConfigError(f"goal range_nm must satisfy 0 < min < max, got {self.range_nm!r}")
        if not (0 < self.bearing_deg <= 180):
            raise ConfigError(f"goal bearing_deg must be in (0, 180], got {self.bearing_deg!r}")
        coerce_modes(self, "goal ", reference=GoalReference)
        if not (self.margin_nm >= 0):
            raise ConfigError(f"goal margin_nm must be >= 0, got {self.margin_nm!r}")


def turn_radius(speed: torch.Tensor, loop: ClosedLoop) -> torch.Tensor:
    """Radius (internal units) of the tightest turn ``loop`` flies at ``speed``
    (:func:`nftorch.physics.dynamics.turn_radius`)."""
    return _turn_radius(speed, getattr(getattr(loop.law, "gains", None), "k_theta", None), loop.lateral_accel_max)


def goals_from_params(
    z: torch.Tensor, state: torch.Tensor, loop: ClosedLoop, domain: GoalDomain
) -> torch.Tensor:
    """Goals ``(B, A, 3)`` ``[x, y, theta_d]`` (internal units) for one segment.

    Args:
        z: ``(B, A, 2)`` parameters in ``[0, 1]^2``.
        state: ``(B, A, 4)`` internal states at the start of the segment.
    """
    scale = loop.length_scale_nm
    r_min, r_max = domain.range_nm[0] / scale, domain.range_nm[1] / scale
    q = state[..., :2]
    if domain.reference == "destination":
        to_dest = loop.destinations[:, :2] - q
        psi_ref = torch.atan2(to_dest[..., 1], to_dest[..., 0])
    else:
        psi_ref = state[..., 2]
    psi = psi_ref + (2.0 * z[..., 1] - 1.0) * math.radians(domain.bearing_deg)
    rng = r_min + z[..., 0] * (r_max - r_min)
    if domain.capture and domain.reference == "destination":
        dist = planar_norm(to_dest)
        capture = rng >= dist
        if domain.extend:
            # the destination is out of reach of a turn from the current heading when it lies inside a
            # turning circle; then fly straight on (extend) and come back. The bearing error is clamped
            # at 90 deg, so that behind the aircraft a destination within 2 R counts as out of reach even
            # outside the circles (kept as flown: the circles' own test changes trajectories)
            err = wrap_angle(psi_ref - state[..., 2])
            sin_err = torch.sin(err.abs().clamp_max(0.5 * math.pi))
            extend = capture & inside_turning_circle(dist, sin_err, turn_radius(state[..., 3], loop))
            psi = torch.where(extend, state[..., 2], psi)
            capture = capture & ~extend
        psi = torch.where(capture, psi_ref, psi)
    e = torch.stack((torch.cos(psi), torch.sin(psi)), -1)
    # keep the goal inside the disc of radius rho: largest t <= range with |q + t e| <= rho
    rho = 1.0 - loop.radii - domain.margin_nm / scale  # (A,)
    qe = (q * e).sum(-1)
    disc = (qe * qe - (q * q).sum(-1) + rho * rho).clamp_min(0.0)
    t_max = (-qe + torch.sqrt(disc)).clamp_min(0.0)
    t = torch.minimum(rng, t_max)
    goal = q + t.unsqueeze(-1) * e
    return torch.cat((goal, psi.unsqueeze(-1)), -1)


class ParamGoals:
    """``goal_fn`` for :func:`nftorch.rollout.rollout` from parameters ``z`` ``(B, A, N, 2)``."""

    def __init__(self, z: torch.Tensor, loop: ClosedLoop, domain: GoalDomain):
        self.z, self.loop, self.domain = z, loop, domain

    def __call__(self, segment: int, state: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        return goals_from_params(self.z[:, :, segment], state, self.loop, self.domain)
