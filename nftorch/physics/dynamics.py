"""Vehicle model, paper eq. (2), and its integrator.

State ``(B, A, 4)`` = ``[x, y, theta, u]`` (internal units), input ``[a, omega]``::

    x' = u cos(theta),  y' = u sin(theta),  theta' = omega,  u' = a                        (2)

Integrator: fixed-step semi-implicit Euler with step ``dt`` (minutes). With ``a = F - c u`` from the
control law, the speed is updated implicitly in the damping ``c`` and explicitly in ``F``::

    u+     = (u + dt F) / (1 + dt c)
    theta+ = theta + dt omega
    q+     = q + dt u+ [cos theta+, sin theta+]

The damping ``|grad Phi . J|`` grows without bound as an aircraft nears another protected zone;
explicit Euler would then flip the sign of ``u`` (``dt c > 2``), while this update brakes smoothly
for any ``dt``. The heading is explicit and needs ``K_theta dt < 1`` (checked by the rollout config).
"""

from __future__ import annotations

import torch

from .control import ControlOutput


def step(state: torch.Tensor, control: ControlOutput, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advance ``(B, A, 4)`` states by one step.

    Returns the new state and the applied input ``(B, A, 2)`` ``[a, omega]`` (``a`` the effective
    acceleration ``(u+ - u) / dt``).
    """
    x, y, theta, u = state.unbind(-1)
    u_new = (u + dt * control.forcing) / (1.0 + dt * control.damping)
    theta_new = theta + dt * control.omega
    x_new = x + dt * u_new * torch.cos(theta_new)
    y_new = y + dt * u_new * torch.sin(theta_new)
    new_state = torch.stack((x_new, y_new, theta_new, u_new), -1)
    inputs = torch.stack(((u_new - u) / dt, control.omega), -1)
    return new_state, inputs
