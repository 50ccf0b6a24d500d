"""Vehicle model, paper eq. (2), and its integrator.

State ``(B, A, 4)`` = ``[x, y, theta, u]`` (internal units), input ``[a, omega]``::

    x' = u cos(theta),  y' = u sin(theta),  theta' = omega,  u' = a                        (2)

Integrator: fixed-step semi-implicit Euler with step ``dt`` (minutes). With ``a = F - c u`` from the
control law, the speed is updated implicitly in the damping ``c`` and explicitly in ``F``::

    u+     = (u + dt F) / (1 + dt c)
    u+     = clamp(u+, min(u, u_lo), max(u, u_hi))            (speed range, if set)
    u+     = clamp(u+, u - dt a_lim, u + dt a_lim)             (acceleration limit, if set)
    omega  = clamp(omega_cmd, -a_max / u+, a_max / u+)        (bank limit, if a_max is set)
    theta+ = theta + dt omega
    q+     = q + dt u+ [cos theta+, sin theta+]

The damping ``|grad Phi . J|`` grows without bound as an aircraft nears another protected zone;
explicit Euler would then flip the sign of ``u`` (``dt c > 2``), while this update brakes smoothly
for any ``dt``. The heading is explicit and needs ``K_theta dt < 1`` (checked by the rollout config).

The optional bank limit is the vehicle's: a coordinated turn at bank ``phi`` has lateral acceleration
``a_max = g tan(phi)`` and turn rate ``a_max / V``, so a commanded turn rate beyond it is saturated
(``a_max`` in internal units, normalised length per minute squared; see
:func:`nftorch.units.lateral_accel_internal`).

The optional speed range ``[u_lo, u_hi]`` is the vehicle's too: the speed the law commands is
saturated there, as an aircraft's autothrottle holds its speed between the minimum and maximum
operating speeds of its flight level. A speed already outside the range (an aircraft entering the
sector slower or faster) is never pushed towards it, only kept from moving further out.

The optional acceleration limit ``a_lim`` is the vehicle's longitudinal one (thrust minus drag over
mass for an accelerating airliner, about 1 kt/s in cruise; the airbrakes' for a decelerating one):
the speed changes by at most ``dt a_lim`` a step (internal units, normalised length per minute
squared, a float or ``(A, 1)`` per aircraft; :func:`nftorch.units.accel_internal`). Applied after
the speed range, so an aircraft inside the envelope stays inside.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .control import ControlOutput


class StepComponents(NamedTuple):
    """One integrator step on components (each of one shape, e.g. ``(A, B)``): the new
    ``x, y, theta, u``, ``cos`` and ``sin`` of the new heading (reused by the next step's law), the
    applied acceleration ``(u+ - u) / dt`` and the applied turn rate."""

    x: torch.Tensor
    y: torch.Tensor
    theta: torch.Tensor
    u: torch.Tensor
    cos_theta: torch.Tensor
    sin_theta: torch.Tensor
    accel: torch.Tensor
    omega: torch.Tensor


def step_components(
    x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor, u: torch.Tensor, control: ControlOutput, dt: float,
    lateral_accel_max: float | None = None, tape: dict | None = None,
    speed_range: tuple[float, float] | None = None, accel_max: "torch.Tensor | float | None" = None,
) -> StepComponents:
    """The semi-implicit Euler step of the module docstring on components (the rollout's hot path).

    ``tape``: a dict to fill with what the hand-written backward needs (no bank limit, no speed
    range, no acceleration limit); None computes nothing extra. ``speed_range``: ``(u_lo, u_hi)``
    internal units, or None. ``accel_max``: the acceleration limit (internal units), or None."""
    den = 1.0 + dt * control.damping
    u_new = torch.add(u, control.forcing, alpha=dt) / den
    if speed_range is not None:
        lo, hi = speed_range
        u_new = torch.minimum(torch.maximum(u_new, u.clamp(max=lo)), u.clamp(min=hi))
    if accel_max is not None:
        step = accel_max * dt
        u_new = torch.minimum(torch.maximum(u_new, u - step), u + step)
    omega = control.omega
    if lateral_accel_max is not None:
        # at the faster end of the step: the speed moves monotonically from u to u+ within it,
        # so the turn is inside the bank limit at every speed the step is flown at
        limit = lateral_accel_max / torch.maximum(u, u_new).clamp_min(1e-9)
        omega = torch.minimum(torch.maximum(omega, -limit), limit)
    theta_new = torch.add(theta, omega, alpha=dt)
    cos_new, sin_new = torch.cos(theta_new), torch.sin(theta_new)
    x_new = torch.addcmul(x, u_new, cos_new, value=dt)
    y_new = torch.addcmul(y, u_new, sin_new, value=dt)
    if tape is not None:
        tape.update(den=den, u_new=u_new, cos_new=cos_new, sin_new=sin_new)
    return StepComponents(x_new, y_new, theta_new, u_new, cos_new, sin_new, (u_new - u) / dt, omega)


def step(state: torch.Tensor, control: ControlOutput, dt: float,
         lateral_accel_max: float | None = None,
         speed_range: tuple[float, float] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Advance ``(B, A, 4)`` states by one step.

    Returns the new state and the applied input ``(B, A, 2)`` ``[a, omega]`` (``a`` the effective
    acceleration ``(u+ - u) / dt``).
    """
    x, y, theta, u = state.unbind(-1)
    out = step_components(x, y, theta, u, control, dt, lateral_accel_max, speed_range=speed_range)
    new_state = torch.stack((out.x, out.y, out.theta, out.u), -1)
    inputs = torch.stack((out.accel, out.omega), -1)
    return new_state, inputs


def turn_radius(speed: torch.Tensor, k_theta: float | None, lateral_accel_max: float | None) -> torch.Tensor:
    """Radius (internal units) of the tightest turn the closed loop flies at ``speed``: the larger of
    the heading law's ``u / K_theta`` and the bank limit's ``u^2 / (g tan phi)`` (either may be None)."""
    radius = speed / k_theta if k_theta else torch.zeros_like(speed)
    if lateral_accel_max is not None:
        radius = torch.maximum(radius, speed * speed / lateral_accel_max)
    return radius
