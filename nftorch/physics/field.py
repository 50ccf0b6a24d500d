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

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..errors import ConfigError
from ..modes import Coupling, coerce_modes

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
        boundary_range: (default ``0.1``, 30 nm at R = 300 nm) None: the workspace term is the paper's ``beta0 = (1 - r_i)^2 - |q|^2``,
            felt everywhere; a value ``d_b`` (units of the workspace radius): it is sensed like the
            other aircraft, ``tanh(beta0 / (2 d_b))``, about ``tanh(delta / d_b)`` at a distance
            ``delta`` from the boundary, so it acts only within a few ``d_b`` of the boundary.
        heading_goal_range: None, or ``L_h`` (units of the workspace radius): the heading the law
            steers to is taken from the field of a goal at most ``L_h`` away, on the same ray as the
            real goal (same dipole), while the speed law keeps the real goal's field. The obstacles'
            pull on the heading relative to the goal's grows with the goal distance
            (``|q - q_d| |grad log G| / (2k)``), and the saturated law needs goals 100-150 nm ahead
            for cruise speed, so without it a neighbour a few nm away outweighs a goal 150 nm ahead.
            Built-in laws on the rollout's fused path only (a custom law sees the plain field).
    """

    k: float = 4.0
    eps_nh: float = 1e-3
    coupling: Coupling = Coupling.SENSING
    sensing_range: float = 3.5 / 300.0
    f_level: float = 0.0
    f_threshold: float = 0.1
    boundary_range: float | None = 0.1
    heading_goal_range: float | None = None

    def __post_init__(self) -> None:
        if not (self.k > 0):
            raise ConfigError(f"field k must be positive, got {self.k!r}")
        if not (self.eps_nh > 0):
            raise ConfigError(f"field eps_nh must be positive, got {self.eps_nh!r}")
        coerce_modes(self, "field ", coupling=Coupling)
        if not (self.sensing_range > 0):
            raise ConfigError(f"field sensing_range must be positive, got {self.sensing_range!r}")
        if not (self.f_level >= 0) or not (self.f_threshold > 0):
            raise ConfigError("field f_level must be >= 0 and f_threshold > 0")
        if self.boundary_range is not None and not (
                isinstance(self.boundary_range, (int, float)) and 0 < self.boundary_range <= 1):
            raise ConfigError(f"field boundary_range must be None or in (0, 1], got {self.boundary_range!r}")
        if self.heading_goal_range is not None and not (
                isinstance(self.heading_goal_range, (int, float)) and not isinstance(self.heading_goal_range, bool)
                and 0 < self.heading_goal_range <= 10):
            raise ConfigError(f"field heading_goal_range must be None or in (0, 10], got {self.heading_goal_range!r}")
        if self.heading_goal_range is not None and self.f_level > 0:
            raise ConfigError("field heading_goal_range does not cover the f-term: use it with f_level = 0")


class FieldEval(NamedTuple):
    """One evaluation of every aircraft's own field at its own position.

    phi: ``(B, A)`` values in [0, 1).
    grad: ``(B, A, 2)`` ``d Phi_i / d q_i``.
    """

    phi: torch.Tensor
    grad: torch.Tensor


class FieldConstants(NamedTuple):
    """What the field needs of the radii and parameters, prepared once per rollout (see
    :func:`field_constants`); shapes broadcast against the aircraft-first layout ``(A, B)``.

    Attributes:
        params: the field parameters.
        pair_offset: ``(A, A, 1)`` ``-(r_i + r_j)^2 / scale``, with ``+BIG`` on the diagonal so that
            an aircraft is never its own obstacle (``scale = d_s^2`` for "sensing", 1 for "product").
        inv_scale: ``1 / scale``.
        boundary: ``(A, 1)`` ``(1 - r_i)^2``, the workspace term ``beta0 = boundary - |q|^2``.
        inv_boundary_scale: 0-d ``1 / (2 d_b)`` of a sensed workspace term ``tanh(beta0 / (2 d_b))``, or None.
        offdiag: ``(A, A, 1)`` float, 0 on the diagonal ("product" coupling only, else None).
        far: 0-d; an inactive aircraft is moved to ``(far, far)`` by the "sensing" coupling, where
            every factor ``tanh`` involving it is exactly 1 (so it contributes exactly nothing).
        eps_nh, k, log2: 0-d tensors ``epsilon_nh``, ``k``, ``log 2``.

    Scalars that enter tensor arithmetic are 0-d tensors of the loop's dtype: a Python float
    operand costs a conversion per operation in float32.
    """

    params: FieldParams
    pair_offset: torch.Tensor
    inv_scale: float
    boundary: torch.Tensor
    offdiag: torch.Tensor | None
    far: torch.Tensor
    eps_nh: torch.Tensor
    k: torch.Tensor
    log2: torch.Tensor
    inv_boundary_scale: torch.Tensor | None = None


class FieldComponents(NamedTuple):
    """The field of every aircraft at its own position, aircraft first: each ``(A, B)``.

    phi: ``Phi_i`` (None unless asked for); grad_x, grad_y: ``d Phi_i / d q_i``; dx, dy:
    ``q_i - q_id``; gamma: ``|q_i - q_id|^2`` (the last three are reused by the control law);
    heading_x, heading_y: with ``heading_goal_range`` or a ``heading_goal``, a vector along the
    gradient of the field of the heading goal (its direction is all the law uses), else None.
    """

    phi: torch.Tensor | None
    grad_x: torch.Tensor
    grad_y: torch.Tensor
    dx: torch.Tensor
    dy: torch.Tensor
    gamma: torch.Tensor
    heading_x: torch.Tensor | None = None
    heading_y: torch.Tensor | None = None


#: diagonal / far-away offset of the scaled pair term: tanh of it is exactly 1 in float32 and float64
_BIG = 1e6


def field_constants(radii: torch.Tensor, params: FieldParams) -> FieldConstants:
    """Prepare the per-scenario constants of :func:`field_components` from ``radii`` ``(A,)``."""
    n = radii.shape[0]
    scale = params.sensing_range**2 if params.coupling == "sensing" else 1.0
    reach = (radii.unsqueeze(-1) + radii.unsqueeze(-2)) ** 2  # (A, A)
    eye = torch.eye(n, dtype=torch.bool, device=radii.device)
    pair_offset = torch.where(eye, torch.full_like(reach, _BIG), -reach / scale).unsqueeze(-1)
    offdiag = (~eye).to(radii.dtype).unsqueeze(-1) if params.coupling == "product" else None
    far = math.sqrt(_BIG * scale + 4.0)  # |q_i - (far, far)| >= far for |q_i| <= 1: beta / d_s^2 >= BIG

    def scalar(v: float) -> torch.Tensor:
        return torch.tensor(v, dtype=radii.dtype, device=radii.device)

    return FieldConstants(params, pair_offset, 1.0 / scale, ((1.0 - radii) ** 2).unsqueeze(-1), offdiag,
                          scalar(far), scalar(params.eps_nh), scalar(params.k), scalar(math.log(2.0)),
                          None if params.boundary_range is None else scalar(0.5 / params.boundary_range))


def field_components(
    x: torch.Tensor,
    y: torch.Tensor,
    goal_x: torch.Tensor,
    goal_y: torch.Tensor,
    normal_x: torch.Tensor,
    normal_y: torch.Tensor,
    consts: FieldConstants,
    active: torch.Tensor | None = None,
    need_phi: bool = False,
    inactive_own: bool = True,
    tape: dict | None = None,
    heading_goal: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    pairs: "PairList | None" = None,
) -> FieldComponents:
    """Eq. (3) and its closed-form own-position gradient on components, aircraft first.

    The hot path of the rollout: every argument is ``(A, B)`` (``A`` aircraft first, so that pair
    terms ``(A, A, B)`` reduce over a leading dimension), ``normal`` is ``[cos, sin]`` of the goal
    heading ``theta_id``. ``active`` ``(A, B)`` bool removes inactive aircraft from the others'
    fields (by a mask on the pairs). With ``inactive_own=False`` the caller declares that it has no
    use for the field *of* inactive aircraft (the rollout freezes them): with the "sensing"
    coupling they are then simply moved to ``(far, far)``, where every factor coupling them to an
    active aircraft is exactly 1 (no mask; their own values are then meaningless, but finite).
    Otherwise the values
    are those of :func:`navigation_field`.

    ``tape``: a dict to fill with the intermediates the hand-written backward needs
    (:class:`nftorch.physics.adjoint.Tape`; "sensing" coupling without f-term only); None (the
    plain evaluation) computes nothing extra.

    ``heading_goal``: None, or ``(mask, goal_x, goal_y)`` (each ``(A, B)``; the terminal pursuit of
    :mod:`nftorch.physics.terminal`): where ``mask``, the heading follows the field of the point goal
    ``(goal_x, goal_y)`` without the dipole (the obstacle and workspace terms unchanged), and
    ``heading_x, heading_y`` are returned. Without the f-term only.

    ``pairs``: None (every pair), or the near pairs of :func:`nftorch.physics.pairs.near_pairs`
    (the "sensing" coupling with ``inactive_own=False``, no ``tape``): the pair terms are evaluated
    on those pairs only; every other pair's must be exactly zero (its ``tanh`` exactly 1).
    """
    params = consts.params
    k = params.k
    inv_scale = consts.inv_scale
    # ---- proximity G_i = prod_j b_ij over (A, A, B) pairs i, j
    px, py = x, y
    pair_mask = None
    if active is not None:
        if consts.offdiag is None and not inactive_own:  # move them (all) to (far, far)
            px, py = torch.where(active, x, consts.far), torch.where(active, y, consts.far)
        else:  # partner j must be active (the diagonal is already taken care of by pair_offset)
            pair_mask = active.to(x.dtype).unsqueeze(0)
    if pairs is not None:
        if consts.offdiag is not None or pair_mask is not None or tape is not None:
            raise ConfigError("near pairs need the 'sensing' coupling, inactive_own=False and no tape")
        return _field_rest(x, y, goal_x, goal_y, normal_x, normal_y, consts, need_phi, tape, heading_goal,
                           *_near_pair_terms(px, py, pairs, inv_scale))
    pdx = px.unsqueeze(1) - px.unsqueeze(0)  # q_i - q_j
    pdy = py.unsqueeze(1) - py.unsqueeze(0)
    dist2 = torch.addcmul(pdx * pdx, pdy, pdy)
    xs = torch.add(consts.pair_offset, dist2, alpha=inv_scale).clamp_min_(_TINY * inv_scale)  # beta / scale
    if consts.offdiag is None:  # sensing: b = tanh(beta / d_s^2)
        t = torch.tanh(xs)
        if inv_scale <= 1.0:  # (d_s >= 1 only) tanh(x) can fall below the clamp
            t = t.clamp_min(_TINY)
        log_b = torch.log(t)
        inv_t = torch.reciprocal(t)
        dlog_b = inv_t - t  # d log tanh(x) / dx = 1 / (sinh x cosh x) = 1/t - t
        if tape is not None:
            tape["q"] = inv_t + t
    else:  # product: b = beta
        log_b = torch.log(xs).mul_(consts.offdiag)
        dlog_b = torch.reciprocal(xs)
    if pair_mask is not None:
        log_b = log_b * pair_mask
        dlog_b = dlog_b * pair_mask
    log_g = log_b.sum(1)  # (A, B)
    # grad_i log G_i = 2 sum_j (d log b / d beta) (q_i - q_j) = (2 / scale) * (glx, gly)
    glx = (dlog_b * pdx).sum(1)
    gly = (dlog_b * pdy).sum(1)
    if tape is not None:
        tape.update(px=px, py=py, dlog_b=dlog_b)
    return _field_rest(x, y, goal_x, goal_y, normal_x, normal_y, consts, need_phi, tape, heading_goal, log_g, glx, gly)


def _near_pair_terms(px: torch.Tensor, py: torch.Tensor, pairs, inv_scale: float):
    """``log G_i`` and ``sum_j (d log b / d beta) (q_i - q_j)`` of the sensing coupling over the near
    pairs only (each ``(A, B)``)."""
    pdx = px.index_select(0, pairs.i) - px.index_select(0, pairs.j)  # (P, B)
    pdy = py.index_select(0, pairs.i) - py.index_select(0, pairs.j)
    dist2 = torch.addcmul(pdx * pdx, pdy, pdy)
    t = torch.tanh(torch.add(pairs.offset, dist2, alpha=inv_scale).clamp_min_(_TINY * inv_scale))
    if inv_scale <= 1.0:
        t = t.clamp_min(_TINY)
    dlog_b = torch.reciprocal(t) - t
    zero = px.new_zeros(px.shape)
    log_g = zero.index_add(0, pairs.i, torch.log(t))
    glx = zero.index_add(0, pairs.i, dlog_b * pdx)
    gly = zero.index_add(0, pairs.i, dlog_b * pdy)
    return log_g, glx, gly


def _field_rest(x, y, goal_x, goal_y, normal_x, normal_y, consts: FieldConstants, need_phi: bool, tape, heading_goal,
                log_g: torch.Tensor, glx: torch.Tensor, gly: torch.Tensor) -> FieldComponents:
    """:func:`field_components` from the pair sums on: the own terms, ``Phi`` and its gradient."""
    params = consts.params
    k = params.k
    inv_scale = consts.inv_scale
    # ---- own terms: goal distance gamma, dipole H, workspace beta0
    dx, dy = x - goal_x, y - goal_y
    gamma = torch.addcmul(dx * dx, dy, dy)
    proj = torch.addcmul(dx * normal_x, dy, normal_y)
    h = torch.addcmul(consts.eps_nh, proj, proj)
    beta0 = (consts.boundary - torch.addcmul(x * x, y, y)).clamp_min_(_TINY)
    ch = proj / h  # grad log H = 2 ch n
    if consts.inv_boundary_scale is None:
        rb0 = torch.reciprocal(beta0)  # grad log beta0 = -2 q / beta0
    else:  # sensed: beta0 -> t = tanh(beta0 / s) (>= tanh(tiny / s) > 0), grad log t = -2 q (1/t - t) / s
        beta0 = torch.tanh(beta0 * consts.inv_boundary_scale)
        rb0 = (torch.reciprocal(beta0) - beta0) * consts.inv_boundary_scale
    # half of grad log W = grad log H + grad log G + grad log beta0
    hw_x = torch.addcmul(ch * normal_x, x, rb0, value=-1.0).add_(glx, alpha=inv_scale)
    hw_y = torch.addcmul(ch * normal_y, y, rb0, value=-1.0).add_(gly, alpha=inv_scale)
    log_w = torch.log(h * beta0).add_(log_g)

    s = gamma
    hs_x, hs_y = dx, dy  # half of grad s
    if params.f_level > 0:
        g_ratio = torch.exp(log_g) / params.f_threshold
        inside = g_ratio < 1.0
        zero = torch.zeros_like(g_ratio)
        f = torch.where(inside, params.f_level * (1 - 3 * g_ratio**2 + 2 * g_ratio**3), zero)
        # df/dG * G = 6 Y (G/X)^2 (G/X - 1); half of grad f = that * (glx, gly) / scale
        df_g = torch.where(inside, (6 * params.f_level * inv_scale) * g_ratio**2 * (g_ratio - 1), zero)
        s = s + f
        hs_x = torch.addcmul(dx, df_g, glx)
        hs_y = torch.addcmul(dy, df_g, gly)

    log_s = torch.log(s.clamp_min(_TINY**2))
    ks = log_s * consts.k
    log_d = torch.logaddexp(ks, log_w)
    phi = torch.exp(log_s - log_d / k) if need_phi else None
    # grad Phi = (W / D) D^(-1/k) (grad s - (s / k) grad log W)
    factor2 = torch.exp(torch.add(log_w, log_d, alpha=-(1.0 + 1.0 / k)).add_(consts.log2))  # 2 (W / D) D^(-1/k)
    e_x = torch.addcmul(hs_x, s, hw_x, value=-1.0 / k)
    e_y = torch.addcmul(hs_y, s, hw_y, value=-1.0 / k)
    grad_x = e_x * factor2
    grad_y = e_y * factor2
    hx = hy = None
    if params.heading_goal_range is not None:
        # the heading goal q - c d (c = min(1, L_h / |d|)): its grad is a positive multiple of
        # c d - (c^2 gamma / k) (grad log W / 2), where only the dipole term of grad log W changes:
        # hw + (ch_h - ch) n
        c = (params.heading_goal_range * torch.rsqrt(gamma.clamp_min(_TINY**2))).clamp_max(1.0)
        proj_h = proj * c
        dch = proj_h / torch.addcmul(consts.eps_nh, proj_h, proj_h) - ch
        sk = c * c * gamma / k
        hx = c * dx - sk * torch.addcmul(hw_x, dch, normal_x)
        hy = c * dy - sk * torch.addcmul(hw_y, dch, normal_y)
    if heading_goal is not None:
        # the point goal p without the dipole: its grad is a positive multiple of
        # (q - p) - (|q - p|^2 / k) (grad log W / 2 without the dipole term: hw - ch n)
        mask, hgx, hgy = heading_goal
        tdx, tdy = x - hgx, y - hgy
        tk = torch.addcmul(tdx * tdx, tdy, tdy) / k
        tx = tdx - tk * torch.addcmul(hw_x, ch, normal_x, value=-1.0)
        ty = tdy - tk * torch.addcmul(hw_y, ch, normal_y, value=-1.0)
        hx = torch.where(mask, tx, grad_x if hx is None else hx)
        hy = torch.where(mask, ty, grad_y if hy is None else hy)
    if tape is not None:
        tape.update(log_g=log_g, nx=normal_x, ny=normal_y, dx=dx, dy=dy, proj=proj,
                    h=h, beta0=beta0, ch=ch, rb0=rb0, hw_x=hw_x, hw_y=hw_y, s=s, sig1=torch.exp(ks - log_d),
                    factor2=factor2, e_x=e_x, e_y=e_y, grad_x=grad_x, grad_y=grad_y)
    return FieldComponents(phi, grad_x, grad_y, dx, dy, gamma, hx, hy)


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

    (Any leading batch shape works; the evaluation is :func:`field_components` on the transpose.)
    """
    shape = torch.broadcast_shapes(q.shape[:-1], goal.shape[:-1], goal_heading.shape)
    n = shape[-1]
    flat = (-1, n)

    def comp(t: torch.Tensor) -> torch.Tensor:  # (..., A) -> (A, B)
        return t.expand(shape).reshape(flat).t()

    act = None if active is None else comp(active)
    out = field_components(comp(q[..., 0]), comp(q[..., 1]), comp(goal[..., 0]), comp(goal[..., 1]),
                           comp(torch.cos(goal_heading)), comp(torch.sin(goal_heading)),
                           field_constants(radii, params), act, need_phi=True)
    phi = out.phi.t().reshape(shape)
    grad = torch.stack((out.grad_x.t(), out.grad_y.t()), -1).reshape(*shape, 2)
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
