"""The closed-loop substep: navigation field, control law, vehicle step and arrival freeze.

This is the one definition of a substep. The rollout (:func:`nftorch.rollout.rollout`) runs it
plainly (under autograd or inference) and the hand-written backward
(:mod:`nftorch.physics.adjoint`) runs the same function with a ``tape``, a dict the field, the law
and the integrator fill with the intermediates its adjoint needs: the two paths cannot compute
different trajectories, and the plain path computes nothing for the tape.

Everything is on components in an aircraft-first layout: ``(A, B)`` per quantity, ``(A, A, B)`` per
pair (reductions over partners then run over a leading dimension).

A law may carry an on-board filter (``law.onboard_filter(radii, length_scale_nm, speed_range=...,
accel_max=...)``, prepared once per rollout into ``Loop.onboard``): it sees the positions, headings and speeds of every aircraft and
who is flying, and may replace the law's commands before the vehicle step saturates them (the MVP
backup, :mod:`nftorch.physics.backup`).

Non-cooperative aircraft (``Loop.own_route``) fly their own route whatever the others do: their
commands are replaced, after the law and the on-board filter, by :func:`own_route_control` (straight
at the destination at the filed speed, or, as the ground predicts them, straight on at constant
velocity). The others sense them as any aircraft.

Aircraft with a recorded track (``Loop.replay``, :class:`Tracks`; non-cooperative aircraft of a recorded
day) fly it: after the vehicle step, their state is replaced by the track's at the substep's end time
(:func:`replay_states`, computed for the whole rollout at once): position, heading and speed linearly
interpolated between the samples (heading and speed the recorded ones, or each segment's direction and
length / duration). The others then sense that state.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch

from .control import ControlLaw, ControlOutput, DipolarNFLaw, LawScalars, hold_filed_speed
from .dynamics import step_components
from .field import FieldConstants, FieldParams, field_components, navigation_field
from .pairs import PairList
from ..units import wrap_angle
from .terminal import terminal_heading_goal


class OwnRoute(NamedTuple):
    """The aircraft that fly their own route (non-cooperative), aircraft-first.

    mask: ``(A, 1)`` bool; constant: True to fly straight on at constant velocity (how the ground and
    the others predict a non-cooperative aircraft: from its state), False to fly its route, straight at
    its destination (``dest_x``, ``dest_y``) with heading gain ``k_theta`` (the bank limit saturates
    it) at the speed ``speed`` ``(A, 1)`` (internal units; None: the speed it has)."""

    mask: torch.Tensor
    constant: bool
    k_theta: float = 1.0
    speed: torch.Tensor | None = None


def own_route_control(route: OwnRoute, x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor,
                      dest_x: torch.Tensor, dest_y: torch.Tensor, control: ControlOutput) -> ControlOutput:
    """``control`` with the commands of ``route.mask``'s aircraft replaced by their own route's: straight
    on (no turn, no speed change) when ``route.constant``, else a turn towards the destination at
    ``k_theta`` times the heading error and a first-order speed hold at ``route.speed``."""
    zero = torch.zeros_like(control.omega)
    if route.constant:
        forcing = damping = omega = zero
    else:
        err = torch.atan2(dest_y - y, dest_x - x) - theta  # heading error, wrapped below
        omega = route.k_theta * wrap_angle(err)
        if route.speed is None:
            forcing = damping = zero
        else:  # a = c (speed - u), c = 1/min: the vehicle's acceleration limit shapes it
            damping = torch.ones_like(omega)
            forcing = damping * route.speed
    m = route.mask
    return ControlOutput(torch.where(m, forcing, control.forcing), torch.where(m, damping, control.damping),
                         torch.where(m, omega, control.omega))


class Tracks(NamedTuple):
    """The recorded tracks a rollout replays (internal units), each aircraft's a polyline of ``L`` points
    (shorter ones padded: their last point repeated at later times, so that past its end an aircraft stays
    at it, at speed 0).

    mask: ``(A,)`` bool, the aircraft with a track; t: ``(A, L)`` the points' times on the scenario's clock
    (minutes, increasing); x, y: ``(A, L)`` the points; theta0, theta1, u0, u1: ``(A, L - 1)`` each segment's
    heading (unwrapped along the track) and speed at its start and at its end (the recorded velocity at
    the points; without one, the segment's direction and length / duration at both ends); bound: ``(A,)``
    the most an aircraft's replayed position moves in one substep, per minute (its fastest segment, or its
    first move after its entry), which the rollout's speed bound must cover. Rows of aircraft without a
    track are unused."""

    mask: torch.Tensor
    t: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor
    theta0: torch.Tensor
    theta1: torch.Tensor
    u0: torch.Tensor
    u1: torch.Tensor
    bound: torch.Tensor

    def select(self, index: torch.Tensor) -> "Tracks":
        """The tracks of the aircraft ``index`` (``(P,)`` long) alone."""
        return Tracks(*(v[index] for v in self))


def replay_states(tracks: Tracks, times: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The tracks' states at ``times`` ``(K,)`` (minutes on the scenario's clock): ``(x, y, theta, u, cos
    theta, sin theta)``, each ``(K, A, 1)``, linearly interpolated on the segment holding the time (clamped
    to the first point before the track, to the last after it). One ``searchsorted`` and gathers: no loop
    over aircraft or times."""
    t = tracks.t
    n_air, n_pts = t.shape
    tau = times.to(t).unsqueeze(0).expand(n_air, -1).contiguous()  # (A, K)
    j = (torch.searchsorted(t.contiguous(), tau, right=True) - 1).clamp(0, n_pts - 2)  # segment index
    t0, t1 = t.gather(1, j), t.gather(1, j + 1)
    frac = ((tau - t0) / (t1 - t0)).clamp(0.0, 1.0)

    def lerp(start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
        a = start.gather(1, j)
        return a + frac * (end.gather(1, j) - a)

    x = lerp(tracks.x[:, :-1], tracks.x[:, 1:])
    y = lerp(tracks.y[:, :-1], tracks.y[:, 1:])
    theta, u = lerp(tracks.theta0, tracks.theta1), lerp(tracks.u0, tracks.u1)
    return tuple(v.t().unsqueeze(-1) for v in (x, y, theta, u, torch.cos(theta), torch.sin(theta)))


def not_arrived(lp: "Loop", x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(A, B)`` bool: the aircraft at ``x, y`` that have not arrived. An aircraft has arrived within the
    arrival radius of its destination, or, with an exit gate (``lp.gate``), abeam its destination or past
    it (along the destination heading) within the gate's half-width of it. Without gates this is the one
    comparison of the substep's arrival test."""
    ex, ey = x - lp.dest_x, y - lp.dest_y
    flying = torch.addcmul(ex * ex, ey, ey) >= lp.delta2
    if lp.gate is not None:
        flying = flying & outside_gate(ex, ey, lp.gate, lp.zero)
    return flying


def outside_gate(ex: torch.Tensor, ey: torch.Tensor, gate: tuple, zero: "torch.Tensor | float" = 0.0) -> torch.Tensor:
    """bool: the aircraft at ``(ex, ey)`` from their destinations that have not passed their exit gates
    (``gate``: cos, sin of each destination heading and the gate's half-width, broadcast against ``ex``; a
    negative half-width is no gate): short of the destination along its heading, or farther than the
    half-width abeam it."""
    c, s, half = gate
    along = torch.addcmul(ex * c, ey, s)
    lateral = torch.addcmul(ey * c, ex, -s)
    return (along < zero) | (lateral.abs() > half)


class Loop(NamedTuple):
    """Per-rollout constants of the substep (aircraft-first layout)."""

    field: FieldConstants | None  # None: generic path (a custom control law)
    law: ControlLaw
    law_scalars: LawScalars | None
    dt: float
    dest_x: torch.Tensor  # (A, 1)
    dest_y: torch.Tensor
    delta2: torch.Tensor  # 0-d
    zero: torch.Tensor  # 0-d
    radii: torch.Tensor
    field_params: FieldParams
    wind: tuple | None = None  # (kx, ky, phi, ax, ay, mean_x, mean_y), each (B, M) or 0-d; None: calm
    lateral_accel_max: float | None = None
    speed_range: tuple[float, float] | None = None
    terminal_range: float | None = None  # terminal pursuit (nftorch.physics.terminal), internal units
    accel_max: torch.Tensor | None = None  # (A, 1) longitudinal acceleration limit, internal units; None: none
    filed_speed: tuple | None = None  # (scale, filed), each (A, 1): the law holds the filed speed; None: its own
    pair_reach: float | None = None  # near pairs (nftorch.physics.pairs): beyond it a pair's terms are 0; None: all pairs
    speed_max: float | None = None  # bound on every aircraft's speed over the rollout (internal units); None: none known
    pairs: PairList | None = None  # the near pairs of the current chunk (set by the rollout); None: all pairs
    onboard: Callable | None = None  # the law's on-board filter of its output (a law's ``onboard_filter``); None: none
    own_route: OwnRoute | None = None  # non-cooperative aircraft; None: everyone flies the law
    replay: tuple | None = None  # (mask (A, 1), then x, y, theta, u, cos, sin (K, A, 1)): recorded tracks flown; None: none
    gate: tuple | None = None  # exit gates (cos, sin of the destination heading, half-width; each (A, 1)); None: none


def fused_law(law) -> bool:
    """True if ``law`` is a built-in law (or a subclass changing only ``goal_term``): the substep
    then evaluates it on components (:meth:`DipolarNFLaw.components`) without building states."""
    return isinstance(law, DipolarNFLaw) and type(law).__call__ is DipolarNFLaw.__call__


def substep(lp: Loop, carry: tuple, seg: tuple, tape: dict | None = None,
            enters: torch.Tensor | None = None,
            replay: tuple | None = None) -> tuple[tuple, torch.Tensor, torch.Tensor]:
    """One closed-loop substep on components, aircraft first.

    ``carry = (x, y, theta, u, cos theta, sin theta, active)``, each ``(A, B)``; ``seg`` the
    segment's goal: ``(goal_x, goal_y, cos theta_d, sin theta_d)`` (each ``(A, B)``) on the fused
    path, ``(goal (B, A, 3),)`` on the generic one. Returns the new carry and the applied
    ``[a, omega]`` (0 for aircraft not flying). Arrived aircraft are frozen (``where``, so nothing
    computed for them can leak into the trajectory) and leave the field from the next substep on.

    ``enters``: None, or the aircraft that enter the air at the end of this substep, an ``(A, 1)`` or
    ``(A, B)`` bool (:func:`nftorch.rollout.rollout`'s ``entry_step``): not flying until now, frozen at
    their entry state, they fly from the next substep on (unless they enter inside their arrival disc),
    as arrivals leave: ``active = (active | enters) & not arrived``.

    ``replay``: None, or the replayed aircraft's (``lp.replay[0]``) state at the end of this substep,
    ``(x, y, theta, u, cos theta, sin theta)`` each ``(A, 1)`` (one time of :func:`replay_states`): their
    state is that, whatever their law and the others do, and their inputs those it implies (the change of
    speed and heading over the substep, per minute).

    ``tape``: None (plain), or a dict that receives the fields of
    :class:`~nftorch.physics.adjoint.Tape` (fused path of the model
    :func:`~nftorch.physics.adjoint.supported` accepts).
    """
    x, y, theta, u, cos_t, sin_t, active = carry
    if lp.field is not None:
        goal_x, goal_y, normal_x, normal_y = seg
        heading_goal = None
        if lp.terminal_range is not None:
            heading_goal = terminal_heading_goal(x, y, u, cos_t, sin_t, lp.dest_x, lp.dest_y, lp.terminal_range,
                                                 lp.law.gains.k_theta, lp.lateral_accel_max)
        f = field_components(x, y, goal_x, goal_y, normal_x, normal_y, lp.field, active, inactive_own=False,
                             tape=tape, heading_goal=heading_goal, pairs=lp.pairs)
        control = lp.law.components(theta, cos_t, sin_t, f.grad_x, f.grad_y, f.dx, f.dy, f.gamma, lp.law_scalars,
                                    normal_x, normal_y, tape=tape, heading_x=f.heading_x, heading_y=f.heading_y)
    else:  # any control law: (B, A, ...) states through the public interfaces
        (goal,) = seg
        state = torch.stack((x, y, theta, u), -1).transpose(0, 1)
        field = navigation_field(state[..., :2], goal[..., :2], goal[..., 2], lp.radii, lp.field_params, active.t())
        control = ControlOutput(*(c.t() for c in lp.law(state, field, goal)))  # goal: (B, A, 3) with theta_id
    if lp.filed_speed is not None:  # the law holds each aircraft's filed speed
        control = hold_filed_speed(control, *lp.filed_speed)
    if lp.onboard is not None:  # e.g. the MVP backup (nftorch.physics.backup): aircraft in conflict escape
        control = lp.onboard(x, y, theta, u, cos_t, sin_t, active, control)
    if lp.own_route is not None:  # non-cooperative aircraft fly their own route whatever the others do
        control = own_route_control(lp.own_route, x, y, theta, lp.dest_x, lp.dest_y, control)
    new = step_components(x, y, theta, u, control, lp.dt, lp.lateral_accel_max, tape=tape,
                          speed_range=lp.speed_range, accel_max=lp.accel_max)
    omega = new.omega
    new_x, new_y = new.x, new.y
    if lp.wind is not None:  # ground velocity = air velocity + wind at the substep's start
        kx, ky, phi, ax, ay, mx, my = lp.wind
        cos_phase = torch.cos(x.unsqueeze(-1) * kx + y.unsqueeze(-1) * ky + phi)  # (A, B, M)
        new_x = new_x + lp.dt * ((cos_phase * ax).sum(-1) + mx)
        new_y = new_y + lp.dt * ((cos_phase * ay).sum(-1) + my)
    new_theta, new_u, accel, new_cos, new_sin = new.theta, new.u, new.accel, new.cos_theta, new.sin_theta
    if replay is not None:  # recorded tracks flown: the track's state, whatever the law commanded
        m = lp.replay[0]
        rx, ry, rtheta, ru, rcos, rsin = replay
        new_x, new_y = torch.where(m, rx, new_x), torch.where(m, ry, new_y)
        accel = torch.where(m, (ru - u) / lp.dt, accel)
        omega = torch.where(m, (rtheta - theta) / lp.dt, omega)
        new_theta, new_u = torch.where(m, rtheta, new_theta), torch.where(m, ru, new_u)
        new_cos, new_sin = torch.where(m, rcos, new_cos), torch.where(m, rsin, new_sin)
    if tape is not None:
        tape.update(active=active, x=x, y=y, cos_t=cos_t, sin_t=sin_t)
    x = torch.where(active, new_x, x)
    y = torch.where(active, new_y, y)
    theta = torch.where(active, new_theta, theta)
    u = torch.where(active, new_u, u)
    accel = torch.where(active, accel, lp.zero)
    omega = torch.where(active, omega, lp.zero)
    cos_t, sin_t = new_cos, new_sin
    if enters is not None:  # aircraft entering now fly from their (frozen) entry state
        enters = enters & ~active
        active = active | enters
        cos_t, sin_t = torch.where(enters, torch.cos(theta), cos_t), torch.where(enters, torch.sin(theta), sin_t)
    active = active & not_arrived(lp, x, y)
    # cos/sin of the new heading serve the next substep; for frozen aircraft they are never used
    return (x, y, theta, u, cos_t, sin_t, active), accel, omega
