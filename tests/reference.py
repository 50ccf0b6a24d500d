"""Reference implementations of the closed loop, for equivalence tests and the benchmark.

Not part of the installed package: the tests import it as ``reference`` and
``experiments/bench.py`` loads this file by path.

Two references, both independent of the optimised hot paths in :mod:`nftorch.physics` and
:mod:`nftorch.rollout`:

* :func:`numpy_rollout` (and :func:`numpy_constraint_violation`): the closed loop written as a
  direct port of the paper would run it: one candidate, one substep, one aircraft and one aircraft
  pair at a time, with NumPy 2-vectors and Python floats. It is the yardstick of the batched
  rollout's speed (``python experiments/bench.py``) and an independent check of its numbers.
* :func:`rollout_v0` (and :func:`constraint_violation_v0`): a frozen copy of the batched torch
  code as it was before the performance work (issue 6), field, control law, integrator and the
  separation check included. The optimised code must reproduce it to ~1e-10 in float64.

Both take the same inputs as :func:`nftorch.rollout.rollout` (a :class:`~nftorch.rollout.ClosedLoop`,
initial states ``(B, A, 4)``, goals as a tensor ``(B, A, N, 3)`` or a goal function) and support
everything the built-in closed loop can be configured with: both field couplings, the f-term, both
control laws, ``forward_only`` on or off. Neither is meant to be fast or used in production.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from nftorch.errors import ConfigError
from nftorch.rollout import ClosedLoop, Trajectory

_TINY = 1e-12  # same clamp as nftorch.physics.field


# ============================================================================ NumPy per-candidate loop
class NumpyTrajectory(NamedTuple):
    """float64 arrays for the candidates that were rolled out (``b`` of them, in the order asked).

    states ``(b, A, K + 1, 4)``, inputs ``(b, A, K, 2)``, active ``(b, A, K + 1)`` bool,
    goals ``(b, A, N, 3)``.
    """

    states: np.ndarray
    inputs: np.ndarray
    active: np.ndarray
    goals: np.ndarray


def _np_goal_from_params(z, q, theta, dest, radius, scale, domain):
    """One aircraft's goal ``[x, y, theta_d]`` from ``z`` (2,) (:func:`nftorch.goals.goals_from_params`)."""
    r_min, r_max = domain.range_nm[0] / scale, domain.range_nm[1] / scale
    to_dest = dest[:2] - q
    if domain.reference == "destination":
        psi_ref = math.atan2(to_dest[1], to_dest[0])
    else:
        psi_ref = theta
    psi = psi_ref + (2.0 * z[1] - 1.0) * math.radians(domain.bearing_deg)
    rng = r_min + z[0] * (r_max - r_min)
    if domain.capture and domain.reference == "destination" and rng >= math.hypot(to_dest[0], to_dest[1]):
        psi = psi_ref
    e = np.array([math.cos(psi), math.sin(psi)])
    rho = 1.0 - radius - domain.margin_nm / scale
    qe = float(q @ e)
    disc = max(qe * qe - float(q @ q) + rho * rho, 0.0)
    t = min(rng, max(-qe + math.sqrt(disc), 0.0))
    goal = q + t * e
    return np.array([goal[0], goal[1], psi])


def _np_own_field(i, q, goal, radii, active, params):
    """``(phi, grad (2,))`` of aircraft ``i``'s field at its own position (one candidate)."""
    k = params.k
    d = q[i] - goal[i, :2]
    gamma = float(d @ d)
    normal = np.array([math.cos(goal[i, 2]), math.sin(goal[i, 2])])
    proj = float(d @ normal)
    h = params.eps_nh + proj * proj
    grad_log_h = (2.0 * proj / h) * normal
    beta0 = max((1.0 - radii[i]) ** 2 - float(q[i] @ q[i]), _TINY)
    grad_log_beta0 = -2.0 * q[i] / beta0
    if getattr(params, "boundary_range", None) is not None:  # sensed: tanh(beta0 / (2 d_b))
        sb = 2.0 * params.boundary_range
        t = max(math.tanh(beta0 / sb), _TINY)
        beta0, grad_log_beta0 = t, -2.0 * q[i] * (1.0 / t - t) / sb
    log_g, grad_log_g = 0.0, np.zeros(2)
    for j in range(q.shape[0]):  # one aircraft pair at a time
        if j == i or not active[j]:
            continue
        diff = q[i] - q[j]
        beta = max(float(diff @ diff) - (radii[i] + radii[j]) ** 2, _TINY)
        if params.coupling == "product":
            log_b, dlog_b = math.log(beta), 1.0 / beta
        else:
            scale = params.sensing_range**2
            x = beta / scale
            log_b = math.log(max(math.tanh(x), _TINY))
            dlog_b = 0.0 if 2.0 * x > 700.0 else 2.0 / (scale * math.sinh(2.0 * x))
        log_g += log_b
        grad_log_g = grad_log_g + 2.0 * dlog_b * diff
    s, grad_s = gamma, 2.0 * d
    if params.f_level > 0:
        g_ratio = math.exp(log_g) / params.f_threshold
        if g_ratio < 1.0:
            s += params.f_level * (1 - 3 * g_ratio**2 + 2 * g_ratio**3)
            grad_s = grad_s + 6 * params.f_level * g_ratio**2 * (g_ratio - 1) * grad_log_g
    log_w = math.log(h) + log_g + math.log(beta0)
    grad_log_w = grad_log_h + grad_log_g + grad_log_beta0
    log_s = math.log(max(s, _TINY**2))
    log_d = float(np.logaddexp(k * log_s, log_w))
    phi = math.exp(log_s - log_d / k)
    factor = math.exp(log_w - log_d - log_d / k)
    return phi, factor * (grad_s - (s / k) * grad_log_w)


def _np_control(state_i, grad, goal_xy, gains, saturated):
    """``(forcing, damping, omega)`` of one aircraft (:mod:`nftorch.physics.control`)."""
    theta = state_i[2]
    heading = np.array([math.cos(theta), math.sin(theta)])
    d = state_i[:2] - goal_xy
    if gains.forward_only:
        sign = -1.0
    else:
        sign = 1.0 if float(heading @ d) >= 0 else -1.0
    if grad[0] * grad[0] + grad[1] * grad[1] < 1e-30:
        theta_nh = math.atan2(heading[1], heading[0])
    else:
        theta_nh = math.atan2(sign * grad[1], sign * grad[0])
    k_z = float(grad @ grad) + float(d @ d)
    damping = abs(float(grad @ heading)) + gains.m + gains.k_b
    goal_term = gains.k_u * (math.tanh(k_z / gains.length_scale**2) if saturated else k_z)
    forcing = -sign * goal_term
    omega = -gains.k_theta * ((theta - theta_nh + math.pi) % (2.0 * math.pi) - math.pi)
    return forcing, damping, omega


def numpy_rollout(
    loop: ClosedLoop,
    x0,
    n_segments: int,
    steps_per_segment: int,
    *,
    goals=None,
    z=None,
    domain=None,
    active0=None,
    candidates=None,
) -> NumpyTrajectory:
    """The closed loop of :func:`nftorch.rollout.rollout`, one candidate and aircraft pair at a time.

    Args:
        loop: the closed loop; its law must be one of the built-in ``dnf`` / ``dnf-saturated``.
        x0: ``(B, A, 4)`` initial states (internal units).
        goals: ``(B, A, N, 3)`` fixed goals per segment, or
        z, domain: ``(B, A, N, 2)`` goal parameters and the :class:`~nftorch.goals.GoalDomain`
            (goals placed from the predicted state at each segment start, as ``ParamGoals``).
        active0: ``(B, A)`` bool, aircraft still flying at the start (default all).
        candidates: indices of the candidates to roll out (default all ``B``).

    Returns:
        a :class:`NumpyTrajectory` in float64.
    """
    name = getattr(loop.law, "name", None)
    if name not in ("dnf", "dnf-saturated"):
        raise ConfigError(f"numpy_rollout supports the built-in laws only, got {name!r}")
    if (goals is None) == (z is None):
        raise ConfigError("give exactly one of goals or z (with domain)")
    x0 = np.asarray(torch.as_tensor(x0).detach().double().cpu())
    batch, n_air = x0.shape[:2]
    goals_np = None if goals is None else np.asarray(torch.as_tensor(goals).detach().double().cpu())
    z_np = None if z is None else np.asarray(torch.as_tensor(z).detach().double().cpu())
    act0 = np.ones((batch, n_air), bool) if active0 is None else np.asarray(torch.as_tensor(active0).cpu())
    radii = np.asarray(loop.radii.detach().double().cpu())
    dest = np.asarray(loop.destinations.detach().double().cpu())
    gains, params, dt = loop.law.gains, loop.field, loop.dt
    saturated = name == "dnf-saturated"
    delta2 = loop.arrival_radius**2
    idx = range(batch) if candidates is None else list(candidates)
    n_steps = n_segments * steps_per_segment
    out_states = np.zeros((len(idx), n_air, n_steps + 1, 4))
    out_inputs = np.zeros((len(idx), n_air, n_steps, 2))
    out_active = np.zeros((len(idx), n_air, n_steps + 1), bool)
    out_goals = np.zeros((len(idx), n_air, n_segments, 3))
    for row, b in enumerate(idx):  # one candidate at a time
        state = x0[b].copy()
        active = np.array([bool(act0[b, i]) and float((state[i, :2] - dest[i, :2]) @ (state[i, :2] - dest[i, :2])) >= delta2
                           for i in range(n_air)])
        out_states[row, :, 0], out_active[row, :, 0] = state, active
        k = 0
        for segment in range(n_segments):
            goal = np.zeros((n_air, 3))
            for i in range(n_air):
                if goals_np is not None:
                    goal[i] = goals_np[b, i, segment]
                else:
                    goal[i] = _np_goal_from_params(z_np[b, i, segment], state[i, :2], state[i, 2], dest[i],
                                                   radii[i], loop.length_scale_nm, domain)
            out_goals[row, :, segment] = goal
            for _ in range(steps_per_segment):
                q = state[:, :2]
                new_state = state.copy()
                for i in range(n_air):  # one aircraft at a time
                    if not active[i]:
                        continue
                    _, grad = _np_own_field(i, q, goal, radii, active, params)
                    forcing, damping, omega = _np_control(state[i], grad, goal[i, :2], gains, saturated)
                    x, y, theta, u = state[i]
                    u_new = (u + dt * forcing) / (1.0 + dt * damping)
                    theta_new = theta + dt * omega
                    new_state[i] = (x + dt * u_new * math.cos(theta_new), y + dt * u_new * math.sin(theta_new),
                                    theta_new, u_new)
                    out_inputs[row, i, k] = ((u_new - u) / dt, omega)
                state = new_state
                for i in range(n_air):
                    off = state[i, :2] - dest[i, :2]
                    active[i] = active[i] and float(off @ off) >= delta2
                k += 1
                out_states[row, :, k], out_active[row, :, k] = state, active
    return NumpyTrajectory(out_states, out_inputs, out_active, out_goals)


def numpy_constraint_violation(traj: NumpyTrajectory, length_scale_nm: float, dt: float, ctx) -> np.ndarray:
    """``(b,)`` :func:`nftorch.costs.constraint_violation` of a :class:`NumpyTrajectory`, pair by pair."""
    lo, hi = ctx.speed_limits_kt
    radii = np.asarray(ctx.radii_nm.detach().double().cpu())
    n_cand, n_air, k1 = traj.active.shape
    out = np.zeros(n_cand)
    for b in range(n_cand):
        total_speed, total_turn, total_sep = 0.0, 0.0, 0.0
        for k in range(1, k1):
            for i in range(n_air):
                if not traj.active[b, i, k - 1]:
                    continue
                v = traj.states[b, i, k, 3] * length_scale_nm * 60.0
                total_speed += max(lo - v, 0.0) + max(v - hi, 0.0)
                if ctx.turn_rate_limit is not None:
                    total_turn += max(abs(traj.inputs[b, i, k - 1, 1]) - ctx.turn_rate_limit, 0.0)
                if ctx.check_separation:
                    for j in range(n_air):
                        if j == i or not traj.active[b, j, k - 1]:
                            continue
                        dist = math.hypot(*((traj.states[b, i, k, :2] - traj.states[b, j, k, :2]) * length_scale_nm))
                        total_sep += max(radii[i] + radii[j] - dist, 0.0)
        out[b] = total_speed * dt + 1e3 * total_turn * dt + 1e3 * total_sep * dt
    return out


# ============================================================================ frozen pre-optimisation torch
def _navigation_field_v0(q, goal, goal_heading, radii, params, active=None):
    """``(phi, grad)`` exactly as :func:`nftorch.physics.field.navigation_field` before issue 6."""
    k = params.k
    d = q - goal
    gamma = (d * d).sum(-1)
    normal = torch.stack((torch.cos(goal_heading), torch.sin(goal_heading)), -1)
    proj = (d * normal).sum(-1)
    h = params.eps_nh + proj * proj
    grad_log_h = (2.0 * proj / h).unsqueeze(-1) * normal
    beta0 = ((1.0 - radii) ** 2 - (q * q).sum(-1)).clamp_min(_TINY)
    grad_log_beta0 = -2.0 * q / beta0.unsqueeze(-1)
    if getattr(params, "boundary_range", None) is not None:  # sensed: tanh(beta0 / (2 d_b))
        sb = 2.0 * params.boundary_range
        t = torch.tanh(beta0 / sb).clamp_min(_TINY)
        beta0, grad_log_beta0 = t, -2.0 * q * ((1.0 / t - t) / sb).unsqueeze(-1)

    n_aircraft = q.shape[-2]
    diff = q.unsqueeze(-2) - q.unsqueeze(-3)
    dist2 = (diff * diff).sum(-1)
    reach = (radii.unsqueeze(-1) + radii.unsqueeze(-2)) ** 2
    beta = (dist2 - reach).clamp_min(_TINY)
    if params.coupling == "product":
        log_b = torch.log(beta)
        dlog_b = 1.0 / beta
    else:
        scale = params.sensing_range**2
        x = beta / scale
        log_b = torch.log(torch.tanh(x).clamp_min(_TINY))
        dlog_b = 2.0 / (scale * torch.sinh(2.0 * x))
    mask = ~torch.eye(n_aircraft, dtype=torch.bool, device=q.device)
    if active is not None:
        mask = mask & active.unsqueeze(-2)
    zero = torch.zeros((), dtype=q.dtype, device=q.device)
    log_b = torch.where(mask, log_b, zero)
    dlog_b = torch.where(mask, dlog_b, zero)
    log_g = log_b.sum(-1)
    grad_log_g = 2.0 * (dlog_b.unsqueeze(-1) * diff).sum(-2)

    s = gamma
    grad_s = 2.0 * d
    if params.f_level > 0:
        g_ratio = torch.exp(log_g) / params.f_threshold
        inside = g_ratio < 1.0
        f = torch.where(inside, params.f_level * (1 - 3 * g_ratio**2 + 2 * g_ratio**3), torch.zeros_like(g_ratio))
        df_g = torch.where(inside, 6 * params.f_level * g_ratio**2 * (g_ratio - 1), torch.zeros_like(g_ratio))
        s = s + f
        grad_s = grad_s + df_g.unsqueeze(-1) * grad_log_g
    log_w = torch.log(h) + log_g + torch.log(beta0)
    grad_log_w = grad_log_h + grad_log_g + grad_log_beta0
    log_s = torch.log(s.clamp_min(_TINY**2))
    log_d = torch.logaddexp(k * log_s, log_w)
    phi = torch.exp(log_s - log_d / k)
    factor = torch.exp(log_w - log_d - log_d / k)
    grad = factor.unsqueeze(-1) * (grad_s - (s / k).unsqueeze(-1) * grad_log_w)
    return phi, grad


def _law_v0(gains, saturated, state, grad, goal):
    """``(forcing, damping, omega)`` exactly as the built-in laws before issue 6."""
    theta = state[..., 2]
    heading = torch.stack((torch.cos(theta), torch.sin(theta)), -1)
    if gains.forward_only:
        sign = torch.full_like(theta, -1.0)
    else:
        p = (heading * (state[..., :2] - goal)).sum(-1)
        sign = torch.where(p >= 0, torch.ones_like(p), -torch.ones_like(p))
    gx, gy = grad[..., 0], grad[..., 1]
    degenerate = (gx * gx + gy * gy) < 1e-30
    safe_x = torch.where(degenerate, heading[..., 0], sign * gx)
    safe_y = torch.where(degenerate, heading[..., 1], sign * gy)
    theta_nh = torch.atan2(safe_y, safe_x)
    d = state[..., :2] - goal
    k_z = (grad * grad).sum(-1) + (d * d).sum(-1)
    damping = (grad * heading).sum(-1).abs() + gains.m + gains.k_b
    goal_term = gains.k_u * (torch.tanh(k_z / gains.length_scale**2) if saturated else k_z)
    forcing = -sign * goal_term
    omega = -gains.k_theta * (torch.remainder(state[..., 2] - theta_nh + math.pi, 2.0 * math.pi) - math.pi)
    return forcing, damping, omega


def rollout_v0(loop: ClosedLoop, x0, goals, n_segments: int, steps_per_segment: int, active0=None) -> Trajectory:
    """Frozen copy of :func:`nftorch.rollout.rollout` (built-in laws) as it was before issue 6."""
    name = getattr(loop.law, "name", None)
    if name not in ("dnf", "dnf-saturated"):
        raise ConfigError(f"rollout_v0 supports the built-in laws only, got {name!r}")
    gains, saturated, dt = loop.law.gains, name == "dnf-saturated", loop.dt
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
            _, grad = _navigation_field_v0(state[..., :2], goal_xy, goal_heading, loop.radii, loop.field, active)
            forcing, damping, omega = _law_v0(gains, saturated, state, grad, goal_xy)
            x, y, theta, u = state.unbind(-1)
            u_new = (u + dt * forcing) / (1.0 + dt * damping)
            theta_new = theta + dt * omega
            new_state = torch.stack((x + dt * u_new * torch.cos(theta_new), y + dt * u_new * torch.sin(theta_new),
                                     theta_new, u_new), -1)
            u_in = torch.stack(((u_new - u) / dt, omega), -1)
            keep = active.unsqueeze(-1)
            state = torch.where(keep, new_state, state)
            inputs.append(torch.where(keep, u_in, torch.zeros_like(u_in)))
            active = active & (((state[..., :2] - dest) ** 2).sum(-1) >= delta2)
            states.append(state)
            actives.append(active)
    return Trajectory(torch.stack(states, 2), torch.stack(inputs, 2), torch.stack(actives, 2), torch.stack(applied, 2),
                      dt, steps_per_segment, loop.length_scale_nm)


def constraint_violation_v0(traj: Trajectory, ctx) -> torch.Tensor:
    """Frozen copy of :func:`nftorch.costs.constraint_violation` as it was before issue 6."""
    flying = traj.active[:, :, :-1]
    speed = traj.speeds_kt[:, :, 1:]
    lo, hi = ctx.speed_limits_kt
    excess = (lo - speed).clamp_min(0) + (speed - hi).clamp_min(0)
    total = torch.where(flying, excess, torch.zeros_like(excess)).sum((1, 2)) * traj.dt
    if ctx.turn_rate_limit is not None:
        over = (traj.inputs[..., 1].abs() - ctx.turn_rate_limit).clamp_min(0)
        total = total + 1e3 * torch.where(flying, over, torch.zeros_like(over)).sum((1, 2)) * traj.dt
    if ctx.check_separation and traj.states.shape[1] > 1:
        pos = traj.positions_nm[:, :, 1:]
        diff = pos.unsqueeze(2) - pos.unsqueeze(1)
        dist = torch.linalg.vector_norm(diff, dim=-1)
        limit = (ctx.radii_nm.unsqueeze(0) + ctx.radii_nm.unsqueeze(1)).to(dist).unsqueeze(-1)
        both = flying.unsqueeze(2) & flying.unsqueeze(1)
        offdiag = ~torch.eye(pos.shape[1], dtype=torch.bool, device=pos.device).unsqueeze(-1)
        intrusion = torch.where(both & offdiag, (limit - dist).clamp_min(0), torch.zeros_like(dist))
        total = total + 1e3 * intrusion.sum((1, 2, 3)) * traj.dt
    return total
