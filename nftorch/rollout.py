"""Batched closed-loop rollout: navigation field + control law + vehicle model over N segments.

Shapes (internal units, see :mod:`nftorch.units`): ``B`` candidates, ``A`` aircraft, ``N`` horizon
segments of ``S`` substeps of ``dt`` minutes each, ``K = N * S`` substeps in all.

Goals are given per segment, either as a tensor ``(B, A, N, 3)`` ``[x, y, theta_d]`` or as a callable
``goal_fn(segment, state (B, A, 4), active (B, A)) -> (B, A, 3)`` evaluated at the start of each
segment (used for goals relative to the aircraft's predicted position). An aircraft that comes
within ``arrival_radius`` of its *final destination* has arrived: it leaves the sector, i.e. it is
frozen in place and removed from every other aircraft's field from that substep on. Entries are
the mirror image (``entry_step``): until the substep it enters at, an aircraft is frozen at its
entry state and in no one's field, nor in the on-board filter's; from then on it flies. An aircraft
with a recorded track (:attr:`ClosedLoop.tracks`, given the rollout's ``time_min``) is at its track's
state at every substep whatever the others do, and is sensed there.

Everything is a differentiable torch computation (in-place updates only of fresh intermediates
that autograd does not save).

The loop runs the substep of :mod:`nftorch.physics.substep` on components in an aircraft-first
layout, ``(A, B)`` per quantity and ``(A, A, B)`` per pair, with the built-in control laws
evaluated through :meth:`~nftorch.physics.control.DipolarNFLaw.components` (any other law goes
through the public ``law(state, field, goal)`` interface; docs/performance.md). The trajectory tensors it returns are
``(B, A, ...)`` views of ``(time, component, A, B)`` storage (not contiguous). Options:
``checkpoint`` (recompute instead of store, for backward) and ``compile`` (``torch.compile``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Any, Callable, NamedTuple, Sequence, Union

import torch
import torch.utils.checkpoint

from .errors import ConfigError, NumericalError
from .physics import adjoint
from .physics.control import FILED_HEADROOM, ControlLaw
from .physics.field import FieldParams, field_constants
from .physics.pairs import near_pairs as _near_pairs
from .physics.pairs import pair_reach as _pair_reach
from .physics.substep import Loop as _Loop
from .physics.substep import not_arrived as _not_arrived
from .physics.substep import OwnRoute as _OwnRoute
from .physics.substep import Tracks
from .physics.substep import replay_states as _replay_states
from .physics.substep import fused_law as _fused_law
from .physics.substep import substep as _substep
from .units import nm_per_min_to_kt, rad_to_deg, wrap_angle

GoalFn = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]
Goals = Union[torch.Tensor, GoalFn]


class _Entries(NamedTuple):
    """The entries of one rollout: ``step``, ``(A, 1)`` or ``(A, B)`` long, the substep each aircraft
    enters at (from the rollout start); ``steps``, the substeps in ``1..K`` some aircraft enters at."""

    step: torch.Tensor
    steps: frozenset

    def at(self, k: int) -> torch.Tensor | None:
        """The aircraft entering at substep ``k`` (bool like ``step``), or None if none does."""
        return self.step == k if k in self.steps else None

    def within(self, k0: int, n: int) -> torch.Tensor | None:
        """The aircraft entering at a substep in ``k0 + 1 .. k0 + n``, or None if none does."""
        if not any(k0 < k <= k0 + n for k in self.steps):
            return None
        return (self.step > k0) & (self.step <= k0 + n)

    def flying_or_entering(self, active: torch.Tensor, k0: int, n: int) -> torch.Tensor:
        """``active`` ``(A, B)`` with the aircraft entering within the next ``n`` substeps: those the
        pair lists of those substeps must hold (an entering aircraft is at its entry state until then)."""
        soon = self.within(k0, n)
        return active if soon is None else active | soon


def entry_samples(enter_min: "Sequence[float]", dt_min: float, start_time_min: float = 0.0) -> torch.Tensor:
    """``(A,)`` long: the sample of a trajectory starting at ``start_time_min`` (``dt_min`` apart) that
    each entry time ``enter_min`` falls on, ``round((enter_min - start_time_min) / dt_min)`` (the
    rollout's ``entry_step``; <= 0 for an aircraft in the air from the start)."""
    return torch.tensor([round((t - start_time_min) / dt_min) for t in enter_min], dtype=torch.long)


def _entries(entry_step: torch.Tensor | None, n_air: int, batch: int, n_steps: int, device) -> _Entries | None:
    """The :class:`_Entries` of ``entry_step`` ``(A,)`` or ``(B, A)``, or None if no aircraft enters
    after the start (then the rollout is the one without entries)."""
    if entry_step is None:
        return None
    if entry_step.shape not in ((n_air,), (batch, n_air)) or entry_step.dtype.is_floating_point:
        raise ConfigError(f"entry_step must be an integer ({n_air},) or ({batch}, {n_air}) tensor, "
                          f"got {entry_step.dtype} {tuple(entry_step.shape)}")
    step = entry_step.to(device=device, dtype=torch.long)
    step = step.unsqueeze(-1) if step.dim() == 1 else step.t().contiguous()  # (A, 1) or (A, B)
    later = step[step > 0]
    if later.numel() == 0:
        return None
    return _Entries(step, frozenset(int(k) for k in later.unique().tolist() if k <= n_steps))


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
        wind: optional :class:`~nftorch.wind.WindField`; candidate ``b`` flies realisation ``b % K``
            and the wind adds to the ground velocity (``q' = u J + w(q)``, explicit in ``w``).
        lateral_accel_max: the vehicle's bank limit ``g tan(phi)`` (internal units): turn rates are
            saturated at ``lateral_accel_max / u`` (:func:`~nftorch.physics.dynamics.step_components`);
            None: no limit.
        speed_range: the speed range ``(u_lo, u_hi)`` the vehicle holds (internal units; floats, or
            ``(A, 1)`` tensors for per-aircraft bounds, ``-inf, inf`` for an aircraft not held): the
            commanded speed is saturated there (:func:`~nftorch.physics.dynamics.step_components`);
            None: no limit.
        fallback_field: the field flown on a fallback step (no candidate the MPC could clear, flown
            without the speed hold: :func:`fallback_flight`); None: ``field``.
        hard_envelope: the vehicle holds ``speed_range`` in every mode (a fallback step, a lost
            uplink, no plan): :func:`hold_speed` and :func:`fallback_flight` keep it for everyone.
        accel_max: the vehicle's longitudinal acceleration limit, ``(A, 1)`` (internal units,
            ``inf`` for an aircraft without one), in every mode; None: no limit.
        terminal_range: within this distance (internal units) of its destination an aircraft's
            heading steers to the destination itself (:mod:`nftorch.physics.terminal`; the built-in
            laws on the fused path); None: to the segment's goal all the way.
        filed_speed: ``(A, 1)`` the speed each aircraft's law holds (internal units;
            :attr:`~nftorch.simulation.ModelConfig.filed_speed`,
            :func:`~nftorch.physics.control.hold_filed_speed`), applied before the on-board filter;
            None: the law's own speed.
        own_route: ``(A,)`` bool, the non-cooperative aircraft (``cooperative: false``): they fly their
            own route whatever the others do (:func:`~nftorch.physics.substep.own_route_control`):
            straight at their destination at their filed speed (``filed_speed``, else the speed they
            have), or with ``own_route_constant`` straight on at constant velocity (how the ground
            predicts them, from their state); everyone else senses them as any aircraft. None: all
            cooperative.
        tracks: the recorded tracks of the non-cooperative aircraft that have one
            (:class:`~nftorch.physics.substep.Tracks`, times on the scenario's clock): a rollout given the
            time of its start (``rollout(..., time_min=...)``) replays them, each such aircraft at its
            track's state at every substep whatever its law and the others do; not with
            ``own_route_constant`` (the ground's prediction, from the state). None: no track.
        exit_gate: ``(A,)`` each aircraft's exit-gate half-width (normalised; negative: none), or None:
            an aircraft has also arrived once abeam its destination (across its destination heading) or
            past it, within that distance of it (:attr:`nftorch.scenario.Aircraft.exit_gate_nm`).
    """

    radii: torch.Tensor
    destinations: torch.Tensor
    length_scale_nm: float
    arrival_radius: float
    field: FieldParams
    law: ControlLaw
    dt: float = 0.1
    wind: Any = None
    lateral_accel_max: float | None = None
    speed_range: tuple[float, float] | None = None
    fallback_field: FieldParams | None = None
    terminal_range: float | None = None
    hard_envelope: bool = False
    accel_max: torch.Tensor | None = None
    filed_speed: torch.Tensor | None = None
    own_route: torch.Tensor | None = None
    own_route_constant: bool = False
    tracks: Tracks | None = None
    exit_gate: torch.Tensor | None = None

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
        if (self.speed_range is not None and not isinstance(self.speed_range[0], torch.Tensor)
                and not (0 <= self.speed_range[0] < self.speed_range[1])):
            raise ConfigError(f"speed range must be (lo, hi) with 0 <= lo < hi, got {self.speed_range!r}")

    @property
    def n_aircraft(self) -> int:
        return int(self.radii.shape[0])

    def select(self, index: torch.Tensor) -> "ClosedLoop":
        """This loop for the aircraft ``index`` (``(P,)`` long, in that order) alone: every per-aircraft
        tensor (radii, destinations, per-aircraft speed bounds, acceleration limits, filed speeds, own
        routes, tracks) sliced, the rest shared."""
        n = self.n_aircraft

        def pick(v):
            return v[index] if isinstance(v, torch.Tensor) and v.dim() >= 1 and v.shape[0] == n else v

        return replace(self, radii=self.radii[index], destinations=self.destinations[index],
                       speed_range=None if self.speed_range is None else tuple(pick(v) for v in self.speed_range),
                       accel_max=pick(self.accel_max), filed_speed=pick(self.filed_speed),
                       own_route=pick(self.own_route),
                       tracks=None if self.tracks is None else self.tracks.select(index),
                       exit_gate=None if self.exit_gate is None else self.exit_gate[index])

    @property
    def replays(self) -> bool:
        """True if a rollout of this loop replays recorded tracks (some aircraft has one, and the loop is
        not the ground's constant-velocity prediction)."""
        return self.tracks is not None and not self.own_route_constant and bool(self.tracks.mask.any())

    def to(self, device=None, dtype=None) -> "ClosedLoop":
        return replace(
            self, radii=self.radii.to(device=device, dtype=dtype), destinations=self.destinations.to(device, dtype)
        )


@dataclass
class Trajectory:
    """A batch of closed-loop trajectories (internal units unless a name says otherwise).

    Attributes:
        states: ``(B, A, K + 1, 4)`` ``[x, y, theta, u]`` at every substep, the initial state first
            (from :func:`rollout`: a non-contiguous view; ``.contiguous()`` if a layout matters).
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
        """Headings wrapped to [-180, 180)."""
        return rad_to_deg(wrap_angle(self.states[..., 2]))

    @property
    def goals_nm(self) -> torch.Tensor:
        return self.goals[..., :2] * self.length_scale_nm

    def segment_boundaries(self) -> torch.Tensor:
        """``(B, A, N + 1, 4)`` states at the start of each segment and at the end of the horizon."""
        return self.states[:, :, :: self.steps_per_segment]

    def head(self, n_steps: int) -> "Trajectory":
        """The first ``n_steps`` substeps (views, no copy)."""
        n_seg = -(-n_steps // self.steps_per_segment)
        return Trajectory(self.states[:, :, : n_steps + 1], self.inputs[:, :, :n_steps], self.active[:, :, : n_steps + 1],
                          self.goals[:, :, :n_seg], self.dt, self.steps_per_segment, self.length_scale_nm)

    def scatter(self, index: torch.Tensor, n_aircraft: int, state: torch.Tensor, goals: torch.Tensor) -> "Trajectory":
        """This trajectory of the aircraft ``index`` (``(P,)`` long) of an ``n_aircraft`` scenario, as the
        scenario's: the others frozen at ``state`` (``(A, 4)`` internal), not flying, without inputs, with
        ``goals`` (``(A, 3)``) in every segment; the batch is this one's."""
        batch, _, samples, _ = self.states.shape
        segments = self.goals.shape[2]
        states = state.to(self.states).expand(batch, -1, -1).unsqueeze(2).expand(-1, -1, samples, -1).clone()
        states[:, index] = self.states
        inputs = self.inputs.new_zeros((batch, n_aircraft, *self.inputs.shape[2:]))
        inputs[:, index] = self.inputs
        active = self.active.new_zeros((batch, n_aircraft, samples))
        active[:, index] = self.active
        full_goals = goals.to(self.goals).expand(batch, -1, -1).unsqueeze(2).expand(-1, -1, segments, -1).clone()
        full_goals[:, index] = self.goals
        return Trajectory(states, inputs, active, full_goals, self.dt, self.steps_per_segment, self.length_scale_nm)

    def arrival_step(self, entry_step: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, A)`` index of the first inactive sample, ``K + 1`` for aircraft never arriving; with
        ``entry_step`` (``(A,)`` or ``(B, A)``, the sample each aircraft enters at), the first inactive
        sample at or after its entry (before it, an aircraft is not in the air, not arrived)."""
        k1 = self.active.shape[-1]
        idx = torch.arange(k1, device=self.active.device).expand_as(self.active)
        if entry_step is None:
            return torch.where(self.active, torch.full_like(idx, k1), idx).amin(-1)
        entered = idx >= entry_step.to(self.active.device).expand(self.active.shape[:2]).unsqueeze(-1)
        return torch.where(entered & ~self.active, idx, torch.full_like(idx, k1)).amin(-1)


#: substeps per checkpointed chunk with ``rollout(..., checkpoint=True)``
_CHECKPOINT_CHUNK = 10
#: ``rollout(..., checkpoint=None)`` recomputes when the backward would keep more than this
_AUTO_CHECKPOINT_BYTES = 1 << 30


def hold_speed(loop: ClosedLoop, held: "torch.Tensor | bool") -> ClosedLoop:
    """``loop`` with its speed hold (``speed_range``) kept only for the ``held`` aircraft (an
    ``(A,)`` bool tensor, or one bool for all); the others fly the law's speed. A loop without a
    speed hold, or whose vehicle holds it in every mode (``hard_envelope``), is returned unchanged."""
    held = torch.as_tensor(held, dtype=torch.bool)
    if loop.speed_range is None or loop.hard_envelope or bool(held.all()):
        return loop
    if not bool(held.any()):
        return replace(loop, speed_range=None)
    dtype, device = loop.destinations.dtype, loop.destinations.device
    mask = held.to(device).unsqueeze(-1)
    lo, hi = (torch.as_tensor(v, dtype=dtype, device=device) for v in loop.speed_range)
    inf = torch.tensor(math.inf, dtype=dtype, device=device)
    return replace(loop, speed_range=(torch.where(mask, lo, -inf), torch.where(mask, hi, inf)))


def fallback_flight(loop: ClosedLoop, plain_field: bool = False) -> ClosedLoop:
    """``loop`` as every aircraft flies a fallback step: without the speed hold (unless the vehicle
    holds it in every mode, ``hard_envelope``), in the loop's ``fallback_field`` if it has one
    (:attr:`~nftorch.simulation.ModelConfig.fallback_heading_goal_range`) unless ``plain_field``."""
    field = loop.field if plain_field or loop.fallback_field is None else loop.fallback_field
    if (loop.speed_range is None or loop.hard_envelope) and loop.fallback_field is None:
        return loop
    return replace(loop, speed_range=loop.speed_range if loop.hard_envelope else None, field=field,
                   fallback_field=None)


def backward_memory_bytes(batch: int, n_aircraft: int, n_steps: int, dtype: torch.dtype, manual: bool = True) -> int:
    """Estimate of what a rollout's backward keeps without checkpointing: per substep two pair tensors
    ``(A, A, B)`` and ~40 ``(A, B)`` tensors on the hand-written backward's tape
    (:class:`~nftorch.physics.adjoint.Tape`), ~2.5x that for autograd (the measured peaks are in
    docs/performance.md)."""
    item = torch.empty((), dtype=dtype).element_size()
    per_step = (2 * n_aircraft * n_aircraft + 40 * n_aircraft) * batch * item
    return int(per_step * n_steps * (1.0 if manual else 2.5))


def _prepare(loop: ClosedLoop, dtype: torch.dtype, device) -> _Loop:
    """The constants of the hot loop, once per rollout."""
    fused = _fused_law(loop.law)
    dest = loop.destinations[:, :2].to(dtype)
    onboard = getattr(loop.law, "onboard_filter", None)  # e.g. the MVP backup, nftorch.physics.backup
    accel_max = None if loop.accel_max is None else loop.accel_max.to(dtype=dtype, device=device)
    filed = None
    if loop.filed_speed is not None:
        ceiling = loop.filed_speed.to(dtype=dtype, device=device)
        filed = (ceiling * (FILED_HEADROOM / loop.law.cruise_speed()), ceiling)
    speed_range = loop.speed_range
    if speed_range is not None and isinstance(speed_range[0], torch.Tensor):
        speed_range = tuple(b.to(dtype=dtype, device=device) for b in speed_range)

    def scalar(v: float) -> torch.Tensor:
        return torch.tensor(v, dtype=dtype, device=device)

    own_route = None
    if loop.own_route is not None and bool(loop.own_route.any()):
        k_theta = getattr(getattr(loop.law, "gains", None), "k_theta", 1.0)
        own_route = _OwnRoute(loop.own_route.to(device=device).unsqueeze(-1), loop.own_route_constant, k_theta,
                              None if filed is None else filed[1])

    return _Loop(field_constants(loop.radii.to(dtype), loop.field) if fused else None, loop.law,
                 loop.law.scalars(dtype, device) if fused else None, loop.dt, dest[:, :1], dest[:, 1:],
                 scalar(loop.arrival_radius**2), scalar(0.0), loop.radii, loop.field,
                 lateral_accel_max=loop.lateral_accel_max, speed_range=speed_range,
                 terminal_range=loop.terminal_range if fused else None,
                 accel_max=accel_max, filed_speed=filed, own_route=own_route,
                 onboard=None if onboard is None else onboard(loop.radii.to(dtype=dtype, device=device),
                                                               loop.length_scale_nm, speed_range=speed_range,
                                                               accel_max=accel_max),
                 gate=_gate(loop, dtype, device))


def _gate(loop: ClosedLoop, dtype, device) -> tuple | None:
    """The substep's exit gates of ``loop`` (cos, sin of each destination heading, half-width; (A, 1) each;
    an aircraft without a gate has half-width -1, which nothing is within), or None."""
    if loop.exit_gate is None:
        return None
    heading = loop.destinations[:, 2].to(dtype=dtype, device=device).unsqueeze(-1)
    return torch.cos(heading), torch.sin(heading), loop.exit_gate.to(dtype=dtype, device=device).unsqueeze(-1)


#: near pairs are used when they are at most this fraction of all pairs (below, the dense pair
#: tensors are as fast as gathering and scattering them)
_NEAR_PAIR_FRACTION = 0.5


def _with_near_pairs(lp: _Loop, n_steps: int, carry: tuple, entering: torch.Tensor | None = None) -> _Loop:
    """``lp`` with the near pairs of the ``n_steps`` substeps from ``carry`` (:mod:`nftorch.physics.pairs`),
    or unchanged where the loop has no bound for them or they would be most pairs. ``entering``: the
    aircraft that enter during those substeps (bool broadcasting with ``(A, B)``), listed from their
    entry states."""
    if lp.pair_reach is None:
        return lp
    x, y, active = carry[0], carry[1], carry[6]
    if entering is not None:
        active = active | entering
    n_air = x.shape[0]
    px, py = torch.where(active, x, lp.field.far), torch.where(active, y, lp.field.far)
    # each aircraft moves at most speed_max dt a substep (q+ = q + dt u+), so a pair closes by twice that
    reach = lp.pair_reach + 2.0 * n_steps * lp.dt * lp.speed_max * (1.0 + 1e-6) + 1e-9
    pairs = _near_pairs(px, py, lp.field.pair_offset, reach)
    if pairs.i.numel() > _NEAR_PAIR_FRACTION * n_air * (n_air - 1):
        return lp
    return lp._replace(pairs=pairs)


def _near_pair_bounds(lp: _Loop, loop: ClosedLoop, x0: torch.Tensor) -> _Loop:
    """``lp`` with what :func:`_with_near_pairs` and the on-board filter's candidate pairs
    (:func:`_run_chunk`) need, where it applies: a bound on every speed, which a vehicle holding its
    speed range for everyone gives (the range's top, or a faster initial speed, which the vehicle only
    keeps from rising), and for the field's near pairs the "sensing" coupling."""
    p = loop.field
    if lp.speed_range is None or loop.n_aircraft < 2:
        return lp
    hi = lp.speed_range[1]
    top = float(hi.max()) if isinstance(hi, torch.Tensor) else float(hi)
    speed_max = max(top, float(x0[..., 3].max()))
    if lp.replay is not None:  # a replayed aircraft moves as its track does
        speed_max = max(speed_max, float(loop.tracks.bound[loop.tracks.mask].max()))
    if not math.isfinite(speed_max):
        return lp
    lp = lp._replace(speed_max=speed_max)
    if p.coupling != "sensing" or p.f_level > 0:
        return lp
    return lp._replace(pair_reach=_pair_reach(loop.radii, p.sensing_range, x0.dtype))


#: with a speed bound, an on-board filter that can list its candidate pairs for a run of substeps
#: (``for_substeps``, :meth:`~nftorch.physics.backup.MVPFilter.for_substeps`) lists them every this
#: many substeps of a chunk
_ONBOARD_PAIR_STEPS = 10


def _run_chunk(lp: _Loop, substep, n_steps: int, carry: tuple, seg: tuple, k0: int = 0,
               entries: _Entries | None = None) -> tuple[tuple, list[tuple]]:
    """``n_steps`` substeps from substep ``k0`` of the rollout; the carry and, per substep,
    ``(x, y, theta, u, accel, omega, active)``."""
    if entries is None:
        lp = _with_near_pairs(lp, n_steps, carry)
    else:
        lp = _with_near_pairs(lp, n_steps, carry, entries.within(k0, n_steps))
    listing = getattr(lp.onboard, "for_substeps", None) if lp.speed_max is not None else None
    out = []
    for k in range(n_steps):
        if listing is not None and k % _ONBOARD_PAIR_STEPS == 0:
            # each aircraft moves at most speed_max dt a substep (q+ = q + dt u+)
            m = min(_ONBOARD_PAIR_STEPS, n_steps - k)
            travel = m * lp.dt * lp.speed_max * (1.0 + 1e-6)
            flying = carry[6] if entries is None else entries.flying_or_entering(carry[6], k0 + k, m)
            lp = lp._replace(onboard=listing(carry[0], carry[1], flying, travel))
        replay = None if lp.replay is None else tuple(v[k0 + k] for v in lp.replay[1:])
        if entries is None and replay is None:
            carry, accel, omega = substep(lp, carry, seg)
        else:
            carry, accel, omega = substep(lp, carry, seg, None, None if entries is None else entries.at(k0 + k + 1),
                                          replay)
        out.append(carry[:4] + (accel, omega, carry[6]))
    return carry, out


def _checkpointed_chunk(lp: _Loop, substep, n_steps: int, carry: tuple, seg: tuple, k0: int = 0,
                        entries: _Entries | None = None) -> tuple[tuple, list[tuple]]:
    """:func:`_run_chunk` under ``torch.utils.checkpoint``: only its inputs and outputs are kept for the
    backward pass, its intermediates are recomputed then."""

    def run(*flat):
        c, out = _run_chunk(lp, substep, n_steps, tuple(flat[:7]), tuple(flat[7:]), k0, entries)
        return c + tuple(torch.stack(v) for v in zip(*out))  # outputs stacked (n_steps, A, B)

    flat = torch.utils.checkpoint.checkpoint(run, *carry, *seg, use_reentrant=False)
    return tuple(flat[:7]), list(zip(*(t.unbind(0) for t in flat[7:])))


class _CompiledSubstep:
    """``torch.compile`` of ``substep`` with an eager fallback.

    ``torch.compile`` only wraps; compilation happens at the first call. So the first call runs
    inside the handler too: if wrapping or that call raises (no C compiler, unsupported Python or
    operation), one ``RuntimeWarning`` names the error and the eager ``substep`` serves that call
    and every later one.
    """

    def __init__(self, substep):
        self.eager = substep
        self.fn = None
        self.checked = False
        try:
            self.fn = torch.compile(substep, dynamic=False)
        except Exception as exc:  # noqa: BLE001 - any failure means: run eagerly
            self._fall_back(exc)

    def _fall_back(self, exc: Exception) -> None:
        warnings.warn(f"torch.compile is unavailable here ({type(exc).__name__}: {str(exc)[:200]}): "
                      "rollout runs eagerly", RuntimeWarning, stacklevel=3)
        self.fn, self.checked = self.eager, True

    def __call__(self, *args):
        if self.checked:
            return self.fn(*args)
        try:
            out = self.fn(*args)
        except Exception as exc:  # noqa: BLE001 - compilation errors surface here, at the first call
            self._fall_back(exc)
            out = self.fn(*args)
        self.checked = True
        return out


def rollout(
    loop: ClosedLoop,
    x0: torch.Tensor,
    goals: Goals,
    n_segments: int,
    steps_per_segment: int,
    active0: torch.Tensor | None = None,
    *,
    checkpoint: bool | int | None = None,
    compile: bool = False,
    backward: str = "auto",
    near_pairs: bool = True,
    entry_step: torch.Tensor | None = None,
    time_min: float | None = None,
) -> Trajectory:
    """Roll the closed loop out from ``x0`` ``(B, A, 4)`` over ``n_segments`` goal segments.

    Args:
        loop: the scenario's closed loop.
        x0: ``(B, A, 4)`` initial states (internal units).
        goals: ``(B, A, N, 3)`` goals per segment, or ``goal_fn(segment, state, active)``.
        n_segments: ``N``.
        steps_per_segment: substeps per segment (``T / dt``).
        active0: ``(B, A)`` bool, aircraft still flying at the start (default: all).
        checkpoint: recompute instead of store (for the backward pass only; no effect without
            autograd): an integer ``n`` checkpoints each chunk of ``n`` substeps (chunks never
            straddle segments; ``torch.utils.checkpoint``), ``True`` chunks of
            ``min(steps_per_segment, 10)`` substeps (the peak-memory / time trade-off of
            docs/performance.md), ``False`` or 0 off. Memory then grows with the trajectory only,
            at the cost of a second forward pass during backward. Values and gradients are
            unchanged. ``None`` (default): ``True`` when what the backward would keep is estimated
            above 1 GiB (:func:`backward_memory_bytes`; e.g. B=1024, A=24, 180 substeps), else off.
        compile: evaluate the substep through ``torch.compile`` (falls back to eager, with a
            warning, where compilation is unavailable). Off by default: see docs/performance.md.
        backward: how gradients are computed when autograd is recording: ``"manual"`` runs each
            segment (or checkpoint chunk) as one :class:`~nftorch.physics.adjoint.ManualChunk` with
            the hand-written backward (the default model only: ``physics.adjoint.supported``);
            ``"autograd"`` records every operation; ``"auto"`` (default) takes ``"manual"``
            wherever it is supported and ``compile`` is off. Values are the same either way.
        near_pairs: evaluate the field's pair terms on the near pairs of each chunk only
            (:mod:`nftorch.physics.pairs`) where a speed bound makes that exact: a vehicle holding
            its speed range for everyone, no wind, the "sensing" coupling, not on the hand-written
            backward or under ``compile``. The same trajectory up to floating-point summation order.
        entry_step: None (everyone in ``active0`` is in the air from the start), or ``(A,)`` / ``(B, A)``
            integers, the substep each aircraft enters the air at: an aircraft with ``entry_step = k
            > 0`` is not flying before sample ``k`` (whatever ``active0`` says), frozen at its initial
            state, out of every field and on-board filter, and flies from sample ``k`` on (``k > K``:
            not in this rollout); ``k <= 0``: ``active0`` decides. Masks, as for arrivals; a rollout
            where some aircraft enters takes the autograd backward (``backward="manual"`` refuses it).
        time_min: the time of ``x0`` on the scenario's clock (minutes; substep ``k`` ends at ``time_min + k
            dt``): the loop's recorded tracks (:attr:`ClosedLoop.tracks`) are replayed at those times.
            Needed when the loop replays tracks (:attr:`ClosedLoop.replays`; ConfigError without it),
            unused otherwise.

    Returns:
        the :class:`Trajectory` (``K = n_segments * steps_per_segment`` substeps).

    The loop runs on components in an aircraft-first layout (``(A, B)`` per quantity, ``(A, A, B)``
    per pair): reductions over partners then run over a leading dimension, which is several times
    faster than over a trailing one at the sizes of the MPC.
    """
    if x0.dim() != 3 or x0.shape[-1] != 4 or x0.shape[1] != loop.n_aircraft:
        raise ConfigError(f"initial states must be (B, {loop.n_aircraft}, 4), got {tuple(x0.shape)}")
    _check_dtypes(loop, x0, goals)
    if isinstance(goals, torch.Tensor) and (goals.dim() != 4 or goals.shape[2] < n_segments or goals.shape[-1] != 3):
        raise ConfigError(f"goals must be (B, A, N>={n_segments}, 3), got {tuple(goals.shape)}")
    if backward not in ("auto", "manual", "autograd"):
        raise ConfigError(f"backward must be 'auto', 'manual' or 'autograd', got {backward!r}")
    entries = _entries(entry_step, loop.n_aircraft, x0.shape[0], n_segments * steps_per_segment, x0.device)
    replays = loop.replays
    if replays and (time_min is None or not math.isfinite(time_min)):
        raise ConfigError(f"rollout: the loop replays recorded tracks: give time_min, the time of x0 on the "
                          f"scenario's clock (minutes), got {time_min!r}")
    why_not = (adjoint.supported(loop) or (None if entries is None else "aircraft entering during the rollout")
               or ("recorded tracks replayed" if replays else None)
               or (None if loop.own_route is None or not bool(loop.own_route.any()) else "non-cooperative aircraft"))
    if backward == "manual" and (why_not or compile):
        raise ConfigError(f"backward='manual' is not available for {why_not or 'compile=True'}")
    grad_mode = torch.is_grad_enabled() and not torch.is_inference_mode_enabled()
    manual = grad_mode and backward != "autograd" and why_not is None and not compile
    if checkpoint is None:  # (no estimate needed without autograd: sampling rollouts skip it)
        checkpoint = grad_mode and backward_memory_bytes(
            x0.shape[0], loop.n_aircraft, n_segments * steps_per_segment, x0.dtype, manual) > _AUTO_CHECKPOINT_BYTES
    if isinstance(checkpoint, bool):
        chunk = min(steps_per_segment, _CHECKPOINT_CHUNK) if checkpoint else 0
    elif isinstance(checkpoint, int) and checkpoint >= 0:
        chunk = checkpoint
    else:
        raise ConfigError(f"checkpoint must be a bool, a number of substeps >= 0 or None, got {checkpoint!r}")
    fused = _fused_law(loop.law)
    lp = _prepare(loop, x0.dtype, x0.device)
    if replays:  # every replayed state of the rollout at once: substep k ends at time_min + k dt
        times = time_min + loop.dt * torch.arange(1, n_segments * steps_per_segment + 1, dtype=torch.float64)
        states = _replay_states(loop.tracks, times)
        mask = loop.tracks.mask.to(device=x0.device).unsqueeze(-1)
        lp = lp._replace(replay=(mask,) + tuple(v.to(dtype=x0.dtype, device=x0.device) for v in states))
    substep = _CompiledSubstep(_substep) if compile else _substep

    if loop.wind is not None:
        lp = lp._replace(wind=loop.wind.components(x0.shape[0], x0.dtype, x0.device))
    elif fused and not manual and not compile and near_pairs:
        lp = _near_pair_bounds(lp, loop, x0)
    x, y, theta, u = x0.permute(2, 1, 0).contiguous().unbind(0)  # (A, B) each
    active = torch.ones_like(x, dtype=torch.bool) if active0 is None else active0.t().contiguous()
    if entries is not None:  # not in the air before their entry
        active = active & (entries.step <= 0)
    active = active & _not_arrived(lp, x, y)
    n_air, batch = x.shape
    if manual:  # each chunk one ManualChunk; it takes (x, y, theta, u, active) and makes its own cos/sin
        consts = adjoint.make_consts(lp)
        outs, acts = [], [active.unsqueeze(0)]  # per chunk: (n, 6, A, B) [x, y, theta, u, accel, omega], (n, A, B)

        def run(carry: tuple, seg: tuple, n: int, k0: int) -> tuple:
            out, act = adjoint.ManualChunk.apply(consts, n, bool(chunk), *carry[:4], carry[6], *seg)
            outs.append(out)
            acts.append(act)
            return (*out[-1, :4].unbind(0), None, None, act[-1])

        carry = (x, y, theta, u, None, None, active)
    else:
        steps = [(x, y, theta, u, None, None, active)]  # per sample: (x, y, theta, u, accel, omega, active)
        run_chunk = _checkpointed_chunk if chunk and grad_mode else _run_chunk

        def run(carry: tuple, seg: tuple, n: int, k0: int) -> tuple:
            carry, out = run_chunk(lp, substep, n, carry, seg, k0, entries)
            steps.extend(out)
            return carry

        carry = (x, y, theta, u, torch.cos(theta), torch.sin(theta), active)
    applied = []
    for segment in range(n_segments):
        goal = _segment_goal(goals, segment, carry[:4], carry[6])
        applied.append(goal)
        seg = _goal_components(goal) if fused else (goal,)
        done = 0
        while done < steps_per_segment:  # chunks never straddle segments
            n = steps_per_segment - done if chunk == 0 else min(chunk, steps_per_segment - done)
            carry = run(carry, seg, n, segment * steps_per_segment + done)
            done += n

    # one copy each into (K + 1, 4, A, B) / (K, 2, A, B) / (K + 1, A, B), returned as (B, A, ...) views
    if manual:
        states = torch.cat([torch.stack((x, y, theta, u)).unsqueeze(0)] + [o[:, :4] for o in outs])
        inputs = torch.cat([o[:, 4:] for o in outs])
        active = torch.cat(acts)
    else:
        states = torch.stack([v for st in steps for v in st[:4]]).view(len(steps), 4, n_air, batch)
        inputs = torch.stack([v for st in steps[1:] for v in st[4:6]]).view(len(steps) - 1, 2, n_air, batch)
        active = torch.stack([st[6] for st in steps])
    return _trajectory(loop, states, inputs, active, applied, steps_per_segment)


def _goal_components(goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A segment's ``(B, A, 3)`` goal as the fused path's ``(goal_x, goal_y, cos, sin)``, each ``(A, B)``."""
    gx, gy, heading = goal.permute(2, 1, 0).contiguous().unbind(0)
    return gx, gy, torch.cos(heading), torch.sin(heading)


def _trajectory(loop: ClosedLoop, states: torch.Tensor, inputs: torch.Tensor, active: torch.Tensor,
                applied: list[torch.Tensor], steps_per_segment: int) -> Trajectory:
    """The :class:`Trajectory` as ``(B, A, ...)`` views of ``(time, component, A, B)`` storage."""
    return Trajectory(
        states=states.permute(3, 2, 0, 1),
        inputs=inputs.permute(3, 2, 0, 1),
        active=active.permute(2, 1, 0),
        goals=torch.stack(applied, 2),
        dt=loop.dt,
        steps_per_segment=steps_per_segment,
        length_scale_nm=loop.length_scale_nm,
    )


def _check_dtypes(loop: ClosedLoop, x0: torch.Tensor, goals: Goals) -> None:
    """ConfigError unless ``x0``, a goal tensor and a goal function's ``z`` share the loop's dtype
    (one mismatched input would silently promote the whole rollout)."""
    dtype = loop.destinations.dtype
    z = getattr(goals, "z", None)  # ParamGoals
    for name, t in (("loop radii", loop.radii), ("initial states x0", x0),
                    ("goals", goals if isinstance(goals, torch.Tensor) else None),
                    ("goal parameters z", z if isinstance(z, torch.Tensor) else None)):
        if t is not None and t.dtype != dtype:
            raise ConfigError(f"rollout: {name} are {t.dtype}, but the closed loop is {dtype} "
                              f"(cast them, or build the loop with dtype={t.dtype})")


def _segment_goal(goals: Goals, segment: int, xyzu: tuple, active: torch.Tensor) -> torch.Tensor:
    """``(B, A, 3)`` goal of ``segment`` from the tensor or the callable (given the ``(A, B)`` carry)."""
    if isinstance(goals, torch.Tensor):
        return goals[:, :, segment]
    goal = goals(segment, torch.stack(tuple(v.t() for v in xyzu), -1), active.t())
    if goal.dtype != xyzu[0].dtype:
        raise ConfigError(f"rollout: the goal function returned {goal.dtype} goals for segment {segment}, "
                          f"but the closed loop is {xyzu[0].dtype}")
    return goal


def check_finite(
    traj: Trajectory, ids: tuple[str, ...] | None = None, where: str = "rollout", start_time_min: float = 0.0
) -> None:
    """Raise :class:`NumericalError` naming the aircraft, quantity and time of the first non-finite value."""
    names = ("x", "y", "heading", "speed")
    for quantity, tensor in (("state", traj.states), ("input", traj.inputs)):
        bad = ~torch.isfinite(tensor)
        if bad.any():
            b, a, k, c = (int(v) for v in bad.nonzero()[0])
            label = ids[a] if ids is not None else f"#{a}"
            comp = names[c] if quantity == "state" else ("acceleration", "turn rate")[c]
            raise NumericalError(
                f"{where}: non-finite {comp} for aircraft {label!r} at t={start_time_min + k * traj.dt:.2f} min"
                + (f" (candidate {b})" if tensor.shape[0] > 1 else "")
            )
