"""Terminal pursuit: the point the heading steers to near the destination.

Far from its destination an aircraft's heading follows the field of the segment's goal, a point
20-150 nm ahead whose dipole lines the aircraft up on a ray (eq. (3)-(4)). On the final approach
that goal lies beyond the destination on the ray through it, and the dipole makes the trajectory
converge onto the ray only gradually: an aircraft deflected off it a few nm out (by a neighbour, or
entering off its bearing) reaches the ray past the 2 nm arrival disc, flies on and loops back, for
60-140 nm (docs/model.md, "Terminal pursuit"). Within ``reach`` of its destination the heading
therefore steers to the destination itself, a point goal without the dipole (the heading at arrival
does not matter: the aircraft leaves the sector), unless the destination lies inside one of its
turning circles, which no turn reaches: then it steers to the destination's mirror image across its
heading line, turning away from it (a teardrop) until the destination comes out of the circle and a
turn reaches it. (Steering straight ahead instead lets an aircraft at a constant speed orbit its
destination at about two turn radii, where the heading law's proportional zone widens each turn
past the arrival disc and the destination falls back inside: 19 of 30 near-destination starts on
the filed-speed vehicle never arrived, none with the teardrop; ``tests/test_terminal.py``.) The field's obstacle and workspace
terms act on either point as on any goal (:func:`~nftorch.physics.field.field_components`), and the
speed law keeps the segment's goal.
"""

from __future__ import annotations

import torch

from .dynamics import turn_radius
from .geometry import inside_turning_circle


def terminal_heading_goal(
    x: torch.Tensor,
    y: torch.Tensor,
    u: torch.Tensor,
    cos_theta: torch.Tensor,
    sin_theta: torch.Tensor,
    dest_x: torch.Tensor,
    dest_y: torch.Tensor,
    reach: float,
    k_theta: float | None,
    lateral_accel_max: float | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(mask, goal_x, goal_y)``, each of the shape of ``x`` (any, e.g. ``(A, B)``): ``mask`` the
    aircraft within ``reach`` (internal units) of their destination, ``goal`` the point their heading
    steers to (the destination, or its mirror image across the heading line while it is inside a
    turning circle, :func:`~nftorch.physics.geometry.inside_turning_circle` of ``dist^2`` and the cross
    product ``dist sin(bearing error)``)."""
    tx, ty = dest_x - x, dest_y - y
    dist2 = torch.addcmul(tx * tx, ty, ty)
    cross = torch.addcmul(cos_theta * ty, sin_theta, tx, value=-1.0)
    inside = inside_turning_circle(dist2, cross, turn_radius(u, k_theta, lateral_accel_max))
    along = torch.addcmul(tx * cos_theta, ty, sin_theta)
    # mirror: along J, and the lateral offset cross * N (N = (-sin, cos)) flipped to -cross * N
    goal_x = torch.where(inside, torch.addcmul(x + along * cos_theta, cross, sin_theta), dest_x.expand_as(x))
    goal_y = torch.where(inside, torch.addcmul(y + along * sin_theta, cross, cos_theta, value=-1.0), dest_y.expand_as(y))
    return dist2 < reach * reach, goal_x, goal_y
