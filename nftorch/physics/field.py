"""Dipolar navigation function, paper eq. (3)-(6), batched over candidates.

All quantities are in internal units (lengths normalised by the workspace radius, so the workspace
is the unit disc). For aircraft ``i`` with goal ``q_id`` and desired arrival heading ``theta_id``::

    Phi_i   = (gamma_i + f_i) / ((gamma_i + f_i)^k + H_i * G_i * beta0_i)^(1/k)        (3)
    gamma_i = |q_i - q_id|^2
    beta0_i = (1 - r_i)^2 - |q_i|^2                 workspace obstacle (textbook form, see docs)
    H_i     = eps_nh + ((q_i - q_id) . [cos theta_id, sin theta_id])^2                 (4)-(5)
    G_i     = prod_{j != i, j active} b_ij                                             proximity
    f_i     = Y (1 - 3 (G_i/X)^2 + 2 (G_i/X)^3)  for G_i <= X, else 0   (Dimarogonas et al.)

with ``beta_ij = |q_i - q_j|^2 - (r_i + r_j)^2`` and either ``b_ij = beta_ij`` (``coupling =
"product"``, the plain form of the paper) or ``b_ij = tanh(beta_ij / d_s^2)`` (``coupling =
"sensing"``: equal to ``beta_ij / d_s^2`` near contact and switched smoothly to 1 beyond the sensing
range ``d_s``, so distant traffic does not change the field).

Everything is evaluated in log space: ``W = H G beta0`` spans tens of orders of magnitude with many
aircraft, and ``log D = logaddexp(k log s, log W)`` with ``s = gamma + f`` never overflows. The
gradient with respect to the aircraft's own position is in closed form::

    grad Phi_i = (W / D) D^(-1/k) (grad s - (s / k) grad log W)

which is finite at the goal (``s -> 0``) and differentiable (for refinement) everywhere the field
is defined. Singular factors are clamped at a tiny positive value, never divided by zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..errors import ConfigError

#: clamp for quantities that vanish only on contact / at the boundary (normalised length^2)
_TINY = 1e-12


@dataclass(frozen=True)
class FieldParams:
    """Parameters of the dipolar navigation function (internal, normalised units).

    Attributes:
        k: tuning exponent of eq. (3).
        eps_nh: ``epsilon_nh`` of eq. (4), in normalised length^2.
        coupling: ``"sensing"`` (smoothly switched ``tanh(beta/d_s^2)``) or ``"product"``
            (plain ``prod beta_ij``).
        sensing_range: ``d_s`` of the sensing coupling, in units of the workspace radius.
        f_level: ``Y`` of the f-term (0 disables it; arrived aircraft leave the sector anyway).
        f_threshold: ``X`` of the f-term, in units of ``G``.
    """

    k: float = 4.0
    eps_nh: float = 1e-3
    coupling: str = "sensing"
    sensing_range: float = 1.0 / 3.0
    f_level: float = 0.0
    f_threshold: float = 0.1

    def __post_init__(self) -> None:
        if not (self.k > 0):
            raise ConfigError(f"field k must be positive, got {self.k!r}")
        if not (self.eps_nh > 0):
            raise ConfigError(f"field eps_nh must be positive, got {self.eps_nh!r}")
        if self.coupling not in ("sensing", "product"):
            raise ConfigError(f"field coupling must be 'sensing' or 'product', got {self.coupling!r}")
        if not (self.sensing_range > 0):
            raise ConfigError(f"field sensing_range must be positive, got {self.sensing_range!r}")
        if not (self.f_level >= 0) or not (self.f_threshold > 0):
            raise ConfigError("field f_level must be >= 0 and f_threshold > 0")


class FieldEval(NamedTuple):
    """One evaluation of every aircraft's own field at its own position.

    phi: ``(B, A)`` values in [0, 1).
    grad: ``(B, A, 2)`` ``d Phi_i / d q_i``.
    """

    phi: torch.Tensor
    grad: torch.Tensor


def pairwise_log_proximity(
    q: torch.Tensor, radii: torch.Tensor, active: torch.Tensor | None, params: FieldParams
) -> tuple[torch.Tensor, torch.Tensor]:
    """``log G_i`` ``(B, A)`` and ``grad_i log G_i`` ``(B, A, 2)`` from positions ``q`` ``(B, A, 2)``.

    Pairs with an inactive partner (arrived aircraft) and the diagonal contribute nothing.
    """
    n_aircraft = q.shape[-2]
    diff = q.unsqueeze(-2) - q.unsqueeze(-3)  # (B, A, A, 2): q_i - q_j
    dist2 = (diff * diff).sum(-1)  # (B, A, A)
    reach = (radii.unsqueeze(-1) + radii.unsqueeze(-2)) ** 2  # (A, A)
    beta = (dist2 - reach).clamp_min(_TINY)
    if params.coupling == "product":
        log_b = torch.log(beta)
        dlog_b = 1.0 / beta  # d log b / d beta
    else:
        scale = params.sensing_range**2
        x = beta / scale
        log_b = torch.log(torch.tanh(x).clamp_min(_TINY))
        # d log tanh(x) / d beta = 2 / (scale * sinh(2x)); sinh overflows to inf far away -> 0
        dlog_b = 2.0 / (scale * torch.sinh(2.0 * x))
    mask = ~torch.eye(n_aircraft, dtype=torch.bool, device=q.device)
    if active is not None:
        mask = mask & active.unsqueeze(-2)  # partner j must be active
    zero = torch.zeros((), dtype=q.dtype, device=q.device)
    log_b = torch.where(mask, log_b, zero)
    dlog_b = torch.where(mask, dlog_b, zero)
    log_g = log_b.sum(-1)
    grad_log_g = 2.0 * (dlog_b.unsqueeze(-1) * diff).sum(-2)
    return log_g, grad_log_g


def navigation_field(
    q: torch.Tensor,
    goal: torch.Tensor,
    goal_heading: torch.Tensor,
    radii: torch.Tensor,
    params: FieldParams,
    active: torch.Tensor | None = None,
) -> FieldEval:
    """Evaluate eq. (3) and its own-position gradient for every aircraft.

    Args:
        q: ``(B, A, 2)`` positions (normalised).
        goal: ``(B, A, 2)`` goals ``q_id`` (normalised).
        goal_heading: ``(B, A)`` desired arrival headings ``theta_id`` (rad).
        radii: ``(A,)`` protected radii ``r_i`` (normalised).
        params: field parameters.
        active: optional ``(B, A)`` bool; inactive aircraft are not obstacles to anyone.

    Returns:
        ``FieldEval(phi (B, A), grad (B, A, 2))``.
    """
    k = params.k
    d = q - goal  # (B, A, 2)
    gamma = (d * d).sum(-1)
    normal = torch.stack((torch.cos(goal_heading), torch.sin(goal_heading)), -1)  # (B, A, 2)
    proj = (d * normal).sum(-1)
    h = params.eps_nh + proj * proj
    grad_log_h = (2.0 * proj / h).unsqueeze(-1) * normal

    beta0 = ((1.0 - radii) ** 2 - (q * q).sum(-1)).clamp_min(_TINY)  # (B, A)
    grad_log_beta0 = -2.0 * q / beta0.unsqueeze(-1)

    log_g, grad_log_g = pairwise_log_proximity(q, radii, active, params)

    s = gamma
    grad_s = 2.0 * d
    if params.f_level > 0:
        g_ratio = torch.exp(log_g) / params.f_threshold
        inside = g_ratio < 1.0
        f = torch.where(inside, params.f_level * (1 - 3 * g_ratio**2 + 2 * g_ratio**3), torch.zeros_like(g_ratio))
        # df/dG * G = 6 Y (G/X)^2 (G/X - 1)
        df_g = torch.where(inside, 6 * params.f_level * g_ratio**2 * (g_ratio - 1), torch.zeros_like(g_ratio))
        s = s + f
        grad_s = grad_s + df_g.unsqueeze(-1) * grad_log_g

    log_w = torch.log(h) + log_g + torch.log(beta0)
    grad_log_w = grad_log_h + grad_log_g + grad_log_beta0
    log_s = torch.log(s.clamp_min(_TINY**2))
    log_d = torch.logaddexp(k * log_s, log_w)
    phi = torch.exp(log_s - log_d / k)
    factor = torch.exp(log_w - log_d - log_d / k)  # (W / D) * D^(-1/k)
    grad = factor.unsqueeze(-1) * (grad_s - (s / k).unsqueeze(-1) * grad_log_w)
    return FieldEval(phi, grad)


def field_values(
    q: torch.Tensor,
    goal: torch.Tensor,
    goal_heading: torch.Tensor,
    radii: torch.Tensor,
    params: FieldParams,
    active: torch.Tensor | None = None,
) -> torch.Tensor:
    """``Phi_i`` only ``(B, A)``; a convenience for plots and autograd checks."""
    return navigation_field(q, goal, goal_heading, radii, params, active).phi
