"""Hand-written backward (adjoint) of the closed-loop substep, for the default model.

Autograd through the rollout records one graph node per tensor operation (~95 per substep) and
replays them backwards; at the sizes of the MPC both are dominated by per-operation overhead
(docs/performance.md). This module instead runs the substep (:func:`nftorch.physics.substep.substep`:
navigation field eq. (3), control law eq. (7)-(11), semi-implicit Euler step, arrival freeze)
without recording, with a tape: the same function call as the plain rollout, which fills a dict
with what the derivative needs (a :class:`Tape`). :func:`substep_vjp` propagates the adjoints by
hand and :class:`ManualChunk` wraps a run of substeps as one ``torch.autograd.Function``. Values
are therefore those of the plain rollout by construction; gradients match autograd to rounding
(``tests/test_adjoint.py``).

It covers the model the planner uses: the "sensing" coupling with ``d_s < 1``, no f-term, the
built-in laws ``"dnf"`` and ``"dnf-saturated"`` (either ``forward_only``, either ``p_axis``: ``sgn(p)``
is piecewise constant, a constant of the backward), no wind. Anything else
goes through autograd (:func:`supported` says why not).

The one derivative that is not spelled out in the code's comments is that of the pair block:
with ``t = tanh(x)``, ``x = beta / d_s^2`` and ``l = d log t / dx = 1/t - t``, the adjoint of ``x`` from
``log G = sum log t`` and ``grad log G = sum l (q_i - q_j)`` is ``l (adj_logG - adj_l (1/t + t))``,
because ``dl/dx = -(1/t^2 + 1)(1 - t^2) = -l (1/t + t)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ..errors import ConfigError
from .control import DipolarNFLaw, SaturatedDipolarNFLaw
from .field import _TINY, FieldConstants
from .substep import Loop, substep


class Consts(NamedTuple):
    """Per-rollout constants of the taped substep and its adjoint (see :func:`make_consts`)."""

    loop: Loop  # the substep's constants
    field: FieldConstants
    k_theta: float
    dt: float
    zero: torch.Tensor  # 0-d
    bwd: "Scalars"  # the backward's constants as 0-d tensors


class Scalars(NamedTuple):
    """0-d tensors of the loop's dtype (a Python float operand costs a conversion per operation)."""

    inv_dt: torch.Tensor
    dt: torch.Tensor
    neg_dt: torch.Tensor
    k_theta: torch.Tensor
    k_u: torch.Tensor  # K_u, or K_u / l^2 for the saturated law
    neg_ld: torch.Tensor  # -(1 + 1/k)
    k: torch.Tensor
    neg_inv_k: torch.Tensor
    half: torch.Tensor
    two_c: torch.Tensor  # 2 / scale
    log_lim: float  # log G_i at or below which a pair factor may have been clamped at contact


class Tape(NamedTuple):
    """What :func:`substep_vjp` needs of one substep (each ``(A, B)`` unless noted)."""

    active: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor
    px: torch.Tensor  # positions seen by the pair block (inactive aircraft parked far away)
    py: torch.Tensor
    dlog_b: torch.Tensor  # (A, A, B) 1/t - t
    q: torch.Tensor  # (A, A, B) 1/t + t
    nx: torch.Tensor
    ny: torch.Tensor
    dx: torch.Tensor
    dy: torch.Tensor
    proj: torch.Tensor
    h: torch.Tensor
    beta0: torch.Tensor
    ch: torch.Tensor
    rb0: torch.Tensor
    hw_x: torch.Tensor
    hw_y: torch.Tensor
    s: torch.Tensor
    sig1: torch.Tensor  # s^k / D, the weight of log s in log D
    factor2: torch.Tensor
    e_x: torch.Tensor  # grad Phi / factor2
    e_y: torch.Tensor
    grad_x: torch.Tensor
    grad_y: torch.Tensor
    cos_t: torch.Tensor
    sin_t: torch.Tensor
    sign: torch.Tensor | None  # sgn(p) of the reversing law; None: forward only
    degenerate: torch.Tensor
    at_y: torch.Tensor  # the arguments of atan2
    at_x: torch.Tensor
    pdot: torch.Tensor  # grad Phi . J
    tz: torch.Tensor | None  # tanh(K_z / l^2) of the saturated law
    den: torch.Tensor  # 1 + dt * damping
    u_new: torch.Tensor
    cos_new: torch.Tensor
    sin_new: torch.Tensor
    log_g: torch.Tensor
    g2: torch.Tensor  # |grad Phi|^2


def supported(loop) -> str | None:
    """None if :class:`ManualChunk` covers ``loop`` (a :class:`~nftorch.rollout.ClosedLoop`), else why not."""
    p = loop.field
    if type(loop.law) not in (DipolarNFLaw, SaturatedDipolarNFLaw):
        return f"control law {type(loop.law).__name__} (only the built-in laws have a hand-written backward)"
    if p.coupling != "sensing" or p.sensing_range >= 1.0:
        return "field coupling other than 'sensing' with sensing_range < 1"
    if p.f_level > 0:
        return "field f-term (f_level > 0)"
    if p.heading_goal_range is not None:
        return "heading goal range"
    if loop.terminal_range is not None:
        return "terminal pursuit (terminal_range)"
    if loop.wind is not None:
        return "wind"
    if loop.lateral_accel_max is not None:
        return "bank-limited turn rate (lateral_accel_max)"
    if loop.speed_range is not None:
        return "speed-saturated vehicle (speed_range)"
    if loop.accel_max is not None:
        return "acceleration-limited vehicle (accel_max)"
    if loop.filed_speed is not None:
        return "the filed speed (filed_speed)"
    if getattr(loop, "exit_gate", None) is not None:
        return "exit gates (exit_gate)"
    return None


def make_consts(lp: Loop) -> Consts:
    """The constants of :class:`ManualChunk` from the substep's (a built-in law on the fused path)."""
    g = lp.law.gains
    l2 = g.length_scale**2 if isinstance(lp.law, SaturatedDipolarNFLaw) else None
    field = lp.field
    k, c2 = field.params.k, 2.0 * field.inv_scale

    def t(v: float) -> torch.Tensor:
        return torch.tensor(v, dtype=lp.zero.dtype, device=lp.zero.device)

    sc = Scalars(t(1.0 / lp.dt), t(lp.dt), t(-lp.dt), t(g.k_theta), t(g.k_u if l2 is None else g.k_u / l2),
                 t(-(1.0 + 1.0 / k)), t(k), t(-1.0 / k), t(0.5), t(c2),
                 math.log(math.tanh(4.0 * _TINY * field.inv_scale)))
    return Consts(lp, field, g.k_theta, lp.dt, lp.zero, sc)


def substep_taped(c: Consts, carry: tuple, seg: tuple) -> tuple[tuple, torch.Tensor, torch.Tensor, Tape]:
    """:func:`nftorch.physics.substep.substep` (the same call) with its :class:`Tape`."""
    tape: dict = {}
    carry, accel, omega = substep(c.loop, carry, seg, tape)
    return carry, accel, omega, Tape(**tape)


def substep_vjp(c: Consts, tp: Tape, b_x, b_y, b_theta, b_u, b_cos, b_sin, b_accel, b_omega):
    """Adjoints of one substep's inputs from those of its outputs.

    ``b_x .. b_u``: adjoints of the new ``x, y, theta, u``; ``b_cos, b_sin`` of the new heading's
    cosine and sine (used by the next substep's law), ``b_accel, b_omega`` of the applied inputs.
    Returns the adjoints of ``(x, y, theta, u, cos_t, sin_t)`` and of the goal ``(gx, gy, nx, ny)``.
    """
    sc = c.bwd
    a = tp.active
    zero = c.zero
    full = bool(a.all())  # every aircraft flying (the common case): no freeze to undo
    # ---- arrival freeze: frozen aircraft pass their adjoints straight through (b_x .. b_u are the
    # caller's fresh tensors and may be updated in place; b_accel, b_omega may not)
    if full:
        bxn, byn, bthn, bun = b_x, b_y, b_theta, b_u
        bacc = b_accel * sc.inv_dt
        bom = b_omega
    else:
        bxn, byn = torch.where(a, b_x, zero), torch.where(a, b_y, zero)
        bthn, bun = torch.where(a, b_theta, zero), torch.where(a, b_u, zero)
        bx, by = b_x.sub_(bxn), b_y.sub_(byn)
        bth, bu = b_theta.sub_(bthn), b_u.sub_(bun)
        bacc = torch.where(a, b_accel, zero).mul_(sc.inv_dt)
        bom = torch.where(a, b_omega, zero)
    # ---- integrator: q+ = q + dt u+ J(theta+), theta+ = theta + dt omega, u+ = (u + dt F) / den
    dt = c.dt
    rot = torch.addcmul(byn * tp.cos_new, bxn, tp.sin_new, value=-1.0)  # J_perp . b_q
    bun = bun.add_(bacc).addcmul_(bxn, tp.cos_new, value=dt).addcmul_(byn, tp.sin_new, value=dt)
    bthn = bthn.addcmul_(rot, tp.u_new, value=dt).addcmul_(tp.cos_new, b_sin).addcmul_(tp.sin_new, b_cos, value=-1.0)
    bom = torch.add(bom, bthn, alpha=dt)
    r = bun / tp.den
    if full:
        bx, by, bth = bxn, byn, bthn
        bu = r - bacc
    else:
        bx, by, bth = bx.add_(bxn), by.add_(byn), bth.add_(bthn)
        bu = bu.sub_(bacc).add_(r)
    b_forcing = r * sc.dt
    b_damping = torch.mul(r, tp.u_new).mul_(sc.neg_dt)
    # ---- law: omega = K_theta pi - K_theta ((theta - theta_nh + pi) mod 2 pi)
    bth = bth.add_(bom, alpha=-c.k_theta)
    # theta_nh = atan2(at_y, at_x), d atan2(y, x) = (x dy - y dx) / (x^2 + y^2), with at = sgn(p) grad Phi
    # (x^2 + y^2 = |grad Phi|^2), or [cos, sin] theta (x^2 + y^2 = 1) where grad Phi is degenerate
    deg = tp.degenerate
    if not bool(deg.any()):
        w = (bom * sc.k_theta).div_(tp.g2)
        bgx, bgy = w * tp.at_y, torch.mul(w, tp.at_x).neg_()  # minus the adjoint of sgn(p) grad Phi
        if tp.sign is not None:  # the adjoint of grad Phi (forward only: sgn(p) = -1)
            bgx, bgy = bgx.mul_(tp.sign).neg_(), bgy.mul_(tp.sign).neg_()
        b_cos_t = b_sin_t = None
    else:
        rr = torch.addcmul(tp.at_x * tp.at_x, tp.at_y, tp.at_y)
        w = (bom * sc.k_theta).div_(rr)
        bay, bax = w * tp.at_x, -(w * tp.at_y)
        b_sin_t = torch.where(deg, bay, zero)
        b_cos_t = torch.where(deg, bax, zero)
        bsy, bsx = bay.sub_(b_sin_t), bax.sub_(b_cos_t)
        if tp.sign is None:
            bgx, bgy = bsx.neg_(), bsy.neg_()
        else:
            bgx, bgy = bsx.mul_(tp.sign), bsy.mul_(tp.sign)
    b_term = b_forcing if tp.sign is None else b_forcing.mul_(tp.sign).neg_()
    bp = b_damping.mul_(torch.sign(tp.pdot))  # damping = |grad Phi . J| + M + K_b
    bgx = bgx.addcmul_(bp, tp.cos_t)
    bgy = bgy.addcmul_(bp, tp.sin_t)
    if b_cos_t is None:
        b_cos_t, b_sin_t = bp * tp.grad_x, bp * tp.grad_y
    else:
        b_cos_t, b_sin_t = b_cos_t.addcmul_(bp, tp.grad_x), b_sin_t.addcmul_(bp, tp.grad_y)
    bkz = b_term * sc.k_u  # d goal_term / d K_z: K_u, or K_u (1 - tz^2) / l^2
    if tp.tz is not None:
        bkz = bkz.addcmul_(bkz * tp.tz, tp.tz, value=-1.0)
    bgx = bgx.addcmul_(tp.grad_x, bkz, value=2.0)  # K_z = |grad Phi|^2 + gamma
    bgy = bgy.addcmul_(tp.grad_y, bkz, value=2.0)
    # ---- field: grad Phi = e * factor2, e = d - (s / k) hw, factor2 = 2 exp(log W - (1 + 1/k) log D)
    bex, bey = bgx * tp.factor2, bgy * tp.factor2
    blw = torch.addcmul(bgx.mul_(tp.e_x), bgy, tp.e_y).mul_(tp.factor2)
    bld = blw * sc.neg_ld
    # log D = logaddexp(k log s, log W): weights sig1 and 1 - sig1
    bls = torch.mul(bld, tp.sig1).mul_(sc.k)
    blw = blw.add_(bld).addcmul_(bld, tp.sig1, value=-1.0)
    bs = bls.div_(tp.s)
    if float(tp.s.amin()) <= _TINY**2:  # log s = log max(s, tiny^2): no gradient below
        bs = torch.where(tp.s > _TINY**2, bs, zero)
    bs = bs.addcmul_(torch.addcmul(tp.hw_x * bex, tp.hw_y, bey), sc.neg_inv_k)
    nsk = tp.s * sc.neg_inv_k
    bhwx, bhwy = nsk * bex, nsk * bey
    # log W = log h + log beta0 + log G (a sensed boundary: tp.beta0 = t = tanh(beta0 / s_b) and
    # tp.rb0 = d log t / d beta0 = (1/t - t) / s_b)
    bh = blw / tp.h
    isb = c.field.inv_boundary_scale  # 1 / s_b, or None
    bb0 = blw / tp.beta0 if isb is None else blw * tp.rb0
    # hw = ch n - q / beta0 + grad log G / scale
    bch = torch.addcmul(bhwx * tp.nx, bhwy, tp.ny)
    bnx, bny = bhwx * tp.ch, bhwy * tp.ch
    bx = bx.addcmul_(bhwx, tp.rb0, value=-1.0)
    by = by.addcmul_(bhwy, tp.rb0, value=-1.0)
    brb0 = torch.addcmul(bhwx * tp.x, bhwy, tp.y)  # minus the adjoint of rb0
    if isb is None:  # d rb0 / d beta0 = -rb0^2
        bb0 = bb0.addcmul_(brb0, tp.rb0 * tp.rb0)
    else:  # d rb0 / d beta0 = -(1/t^2 + 1)(1 - t^2) / s_b^2
        t2 = tp.beta0 * tp.beta0
        bb0 = bb0.addcmul_(brb0, (torch.reciprocal(t2) + 1.0) * (1.0 - t2) * (isb * isb))
    bproj = bch / tp.h
    bh = bh.addcmul_(bch, tp.ch / tp.h, value=-1.0)
    # beta0 = max(boundary - |q|^2, tiny): no gradient at the clamp (sensed: where t = tanh(tiny / s_b))
    floor = _TINY if isb is None else math.tanh(_TINY * float(isb)) * (1 + 1e-6)
    if float(tp.beta0.amin()) <= floor:
        bb0 = torch.where(tp.beta0 > floor, bb0, zero)
    bx = bx.addcmul_(tp.x, bb0, value=-2.0)
    by = by.addcmul_(tp.y, bb0, value=-2.0)
    bproj = bproj.addcmul_(tp.proj, bh, value=2.0)  # h = eps + proj^2
    bdx = bex.addcmul_(bproj, tp.nx)
    bdy = bey.addcmul_(bproj, tp.ny)
    bnx = bnx.addcmul_(bproj, tp.dx)
    bny = bny.addcmul_(bproj, tp.dy)
    bgam = bs.add_(bkz)  # s = gamma, and K_z = |grad Phi|^2 + gamma
    bdx = bdx.addcmul_(tp.dx, bgam, value=2.0)
    bdy = bdy.addcmul_(tp.dy, bgam, value=2.0)
    bx = bx.add_(bdx)
    by = by.add_(bdy)
    # ---- pair block (module docstring), in units of 2 / scale: log G_i = sum_j log t_ij with
    # adjoint blw, hw gets grad log G_i / scale = sum_j l_ij (q_i - q_j) / scale with adjoint bhw
    pdx = tp.px.unsqueeze(1) - tp.px.unsqueeze(0)  # (A, A, B)
    pdy = tp.py.unsqueeze(1) - tp.py.unsqueeze(0)
    hx, hy = bhwx.mul_(sc.half).unsqueeze(1), bhwy.mul_(sc.half).unsqueeze(1)  # adjoint of grad log G / (2 / scale)
    bl = torch.addcmul(hx * pdx, hy, pdy)  # adjoint of l_ij, / (2 / scale)
    bxs = torch.addcmul(blw.unsqueeze(1), bl, tp.q, value=-2.0 * c.field.inv_scale).mul_(tp.dlog_b)
    if float(tp.log_g.amin()) <= sc.log_lim:  # a pair may be clamped at contact: no gradient there
        bxs = torch.where(tp.dlog_b < 1.0 / (2.0 * _TINY * c.field.inv_scale), bxs, zero)
    bpdx = torch.addcmul(hx * tp.dlog_b, pdx, bxs)  # adjoint of q_i - q_j, / (2 / scale)
    bpdy = torch.addcmul(hy * tp.dlog_b, pdy, bxs)
    bpx = (bpdx.sum(1) - bpdx.sum(0)).mul_(sc.two_c)
    bpy = (bpdy.sum(1) - bpdy.sum(0)).mul_(sc.two_c)
    bx = bx.add_(bpx if full else torch.where(a, bpx, zero))
    by = by.add_(bpy if full else torch.where(a, bpy, zero))
    return (bx, by, bth, bu, b_cos_t, b_sin_t), (bdx.neg(), bdy.neg(), bnx, bny)


def _run(c: Consts, n: int, carry: tuple, seg: tuple, keep: bool):
    """``n`` taped substeps from ``carry = (x, y, theta, u, active)``; the stacked outputs and the tapes."""
    x, y, theta, u, active = carry
    state = (x, y, theta, u, torch.cos(theta), torch.sin(theta), active)
    rows, acts, tapes = [], [], []
    for _ in range(n):
        if keep:
            state, accel, omega, tape = substep_taped(c, state, seg)
            tapes.append(tape)
        else:
            state, accel, omega = substep(c.loop, state, seg)
        rows.extend((*state[:4], accel, omega))
        acts.append(state[6])
    out = torch.stack(rows).view(n, 6, *x.shape)
    return out, torch.stack(acts), tapes


class ManualChunk(torch.autograd.Function):
    """``n`` closed-loop substeps as one autograd node with the hand-written backward.

    ``forward(consts, n, recompute, x, y, theta, u, active, gx, gy, nx, ny)`` (each ``(A, B)``)
    returns ``out (n, 6, A, B)`` = ``[x, y, theta, u, accel, omega]`` after each substep and
    ``active (n, A, B)``. With ``recompute`` only the inputs are kept and the substeps are run
    again during backward (the ``checkpoint`` option of the rollout). First derivatives only
    (``create_graph=True`` raises): use ``rollout(..., backward="autograd")`` for higher ones.
    """

    @staticmethod
    def forward(ctx, consts, n, recompute, x, y, theta, u, active, gx, gy, nx, ny):
        out, acts, tapes = _run(consts, n, (x, y, theta, u, active), (gx, gy, nx, ny), keep=not recompute)
        ctx.consts, ctx.n, ctx.tapes = consts, n, tapes
        ctx.save_for_backward(x, y, theta, u, active, gx, gy, nx, ny)
        ctx.mark_non_differentiable(acts)
        return out, acts

    @staticmethod
    def backward(ctx, b_out, _b_acts):
        if torch.is_grad_enabled():  # create_graph=True: the tape holds no graph of its own
            raise ConfigError("the hand-written backward of the rollout gives first derivatives only "
                              "(create_graph=True); roll out with backward='autograd' for higher ones")
        x, y, theta, u, active, gx, gy, nx, ny = ctx.saved_tensors
        c, tapes = ctx.consts, ctx.tapes
        if not tapes:
            with torch.no_grad():
                _, _, tapes = _run(c, ctx.n, (x, y, theta, u, active), (gx, gy, nx, ny), keep=True)
        if b_out is None:
            b_out = torch.zeros((ctx.n, 6, *x.shape), dtype=x.dtype, device=x.device)
        zero = torch.zeros_like(x)
        bx = by = bth = bu = bc = bs = zero
        bg = None
        for i in range(ctx.n - 1, -1, -1):
            o = b_out[i]
            (bx, by, bth, bu, bc, bs), g = substep_vjp(c, tapes[i], bx + o[0], by + o[1], bth + o[2], bu + o[3],
                                                       bc, bs, o[4], o[5])
            bg = list(g) if bg is None else [acc.add_(v) for acc, v in zip(bg, g)]
        ctx.tapes = None
        t0 = tapes[0]
        bth = bth.addcmul(t0.cos_t, bs).addcmul_(t0.sin_t, bc, value=-1.0)  # cos/sin of the first heading
        return (None, None, None, bx, by, bth, bu, None, *bg)
