"""The planner's model of the future: candidate rollouts over the horizon and their hard cost.

:class:`LoopCache` holds the closed loops (calm air, or the planner's wind model with its ``K``
realisations) of the most recent scenarios; :class:`Predictor` rolls candidates out in them and
scores them over the wind realisations, from the :class:`StepContext` each step plans from. The
aircraft a step plans for are those in the air and those announced to enter within the ground's
look-ahead (:class:`Announced`): an announced aircraft enters the candidates' rollouts at its entry.
A non-cooperative aircraft (``cooperative: false``) is predicted from its state at constant velocity,
whatever its candidate plan (it flies none), and only its separation from the others is checked.

In a scenario with entries, a step plans on the aircraft it plans for alone (:class:`PlannedSubset`):
their sub-scenario is planned as a scenario of its own and the plan scattered back, so a step's
rollouts carry the traffic in the air and announced, not every aircraft of the flow. A closed
encounter is planned on all its aircraft, arrived ones masked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from ..costs import CostContext, CostEval, separation_violation
from ..errors import ConfigError
from ..goals import ParamGoals
from ..rollout import ClosedLoop, Trajectory, fallback_flight, hold_speed, rollout
from ..scenario import Scenario
from ..simulation import build_closed_loop, filed_speeds_kt
from ..units import NOMINAL_SPEED_KT, bank_limited_turn_rate
from ..wind import WindField
from .config import DTYPES, MPCConfig


@dataclass(frozen=True)
class LoopKey:
    """A cached closed loop: the scenario (frozen, hashable: an ``id()`` could be reused after the
    object is freed), the dtype, and whether the loop flies the planner's wind model."""

    scenario: Scenario
    dtype: torch.dtype
    wind_model: bool = False


@dataclass(frozen=True)
class Announced:
    """The ground's picture of who is in the air at a step, with the entries flight plans announce
    (passed as a step's ``active``; :func:`~nftorch.planner.runner.run_closed_loop` builds it).

    flying: ``(A,)`` bool, the aircraft in the air now; entry_step: ``(A,)`` long, for each aircraft
    announced to enter within the look-ahead, the substep from now it enters at (``> 0``), else 0.
    The step plans for ``flying | entry_step > 0``; an announced aircraft is predicted from its entry
    state, from its entry on. An aircraft neither flying nor announced is not planned for: absent from
    the predictions and from every constraint.
    """

    flying: torch.Tensor
    entry_step: torch.Tensor

    @property
    def planned(self) -> torch.Tensor:
        """``(A,)`` bool: the aircraft the step plans for."""
        return self.flying | (self.entry_step > 0)


@dataclass(frozen=True)
class Unplanned:
    """Aircraft this step's plan does not reach, and what they fly instead (a lost or late ground
    link, :meth:`nftorch.faults.GroundLink.unplanned`).

    pinned: ``(A, N)`` bool, the segments an aircraft flies goals other than the plan's, and goals:
    ``(A, N, 3)`` those absolute goals (internal units): the candidates' rollouts fly them whatever
    their ``z``. unheld: ``(A,)`` bool, aircraft without a fresh plan this step: rolled out without the
    speed hold, and the constraints check only their separation from the others.
    """

    pinned: torch.Tensor
    goals: torch.Tensor
    unheld: torch.Tensor


@dataclass(frozen=True)
class PlannedSubset:
    """The aircraft a step of a scenario with entries plans for, as a scenario of their own.

    index: ``(P,)`` long, the planned aircraft (in the air or announced) in the scenario's order;
    scenario: the sub-scenario of those aircraft (everything per aircraft is theirs: start,
    destination, radius, speed, acceleration limit, cooperation, entry; the workspace, the envelope
    and the scenario's acceleration limit are the scenario's); n_aircraft: ``A``, the scenario's.
    :meth:`gather` takes a step's per-aircraft inputs to the sub-scenario, :meth:`scatter` the plan
    made on it back to the scenario: an aircraft not planned for has no plan (the nominal ``z``, the
    one its first plan is warm-started from; its destination as its goals; predicted frozen at its
    state and not flying)."""

    index: torch.Tensor
    scenario: Scenario
    n_aircraft: int

    def gather(self, state: torch.Tensor, active: "torch.Tensor | Announced", previous: torch.Tensor | None,
               unplanned: "Unplanned | None", margin_nm: torch.Tensor | None) -> tuple:
        """``(state, active, previous, unplanned, margin_nm)`` of the planned aircraft."""
        i = self.index
        if isinstance(active, Announced):
            active = Announced(active.flying[i], active.entry_step[i])
        else:
            active = active[i]
        if unplanned is not None:
            unplanned = Unplanned(unplanned.pinned[i], unplanned.goals[i], unplanned.unheld[i])
        return (state[i], active, None if previous is None else previous[i], unplanned,
                None if margin_nm is None else margin_nm[i])

    def scatter(self, z: torch.Tensor, predicted: Trajectory, state: torch.Tensor,
                destinations: torch.Tensor) -> tuple[torch.Tensor, Trajectory]:
        """The sub-scenario's plan ``z`` ``(P, N, 2)`` and ``predicted`` trajectory (one candidate) as the
        scenario's ``(A, N, 2)`` and ``(1, A, ...)``: the planned aircraft's rows theirs, the others'
        without a plan, at ``state`` ``(A, 4)`` (internal) with ``destinations`` ``(A, 3)`` (internal) as goals."""
        i, n = self.index, self.n_aircraft
        full_z = torch.full((n, *z.shape[1:]), NOMINAL_Z, dtype=z.dtype, device=z.device)
        full_z[i] = z
        return full_z, predicted.scatter(i, n, state, destinations)


#: the ``z`` of every goal of the nominal plan (mid range, on the bearing to the destination): the first
#: step's warm start, and the ``z`` of an aircraft a step does not plan for
NOMINAL_Z = 0.5


def planned_subset(scenario: Scenario, active: "torch.Tensor | Announced | None") -> PlannedSubset | None:
    """The :class:`PlannedSubset` of a step of ``scenario`` told ``active`` (as
    :meth:`Predictor.context`), or None when the step plans on every aircraft: a closed encounter (no
    entries: its steps are planned as before, arrived aircraft masked), or every aircraft planned for."""
    if not scenario.has_entries or active is None:
        return None
    planned = active.planned if isinstance(active, Announced) else active
    if planned.shape != (scenario.n_aircraft,):
        raise ConfigError(f"active must be ({scenario.n_aircraft},), got {tuple(planned.shape)}")
    planned = planned.to(torch.bool)
    if bool(planned.all()):
        return None
    index = planned.nonzero().squeeze(-1)
    sub = scenario.subset(index) if index.numel() else None
    return PlannedSubset(index, sub, scenario.n_aircraft)


class PinnedGoals:
    """``goal_fn`` that replaces the goals of ``unplanned.pinned`` segments by ``unplanned.goals``."""

    def __init__(self, inner, unplanned: Unplanned):
        self.inner, self.unplanned = inner, unplanned

    def __call__(self, segment: int, state: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        goals = self.inner(segment, state, active)  # (B, A, 3)
        pinned = self.unplanned.goals[:, segment].to(goals).unsqueeze(0)
        mask = self.unplanned.pinned[:, segment].to(goals.device).view(1, -1, 1)
        return torch.where(mask, pinned, goals)


class LoopCache:
    """The closed loops of the most recent scenarios (at most ``max_entries``, oldest dropped first)."""

    max_entries = 8

    def __init__(self, config: MPCConfig):
        self.config = config
        self._loops: dict[LoopKey, ClosedLoop] = {}

    def __len__(self) -> int:
        return len(self._loops)

    def calm(self, scenario: Scenario, dtype: torch.dtype) -> ClosedLoop:
        """The on-board closed loop of ``scenario`` in calm air."""
        key = LoopKey(scenario, dtype)
        if key not in self._loops:
            self._insert(key, build_closed_loop(scenario, self.config.model, dtype))
        return self._loops[key]

    def with_wind_model(self, scenario: Scenario, dtype: torch.dtype) -> ClosedLoop:
        """That loop in the ``wind.samples`` realisations of the planner's ``wind.model`` (seeded from
        ``seed``, fixed per planner)."""
        cfg = self.config
        key = LoopKey(scenario, dtype, wind_model=True)
        if key not in self._loops:
            wind = WindField(cfg.wind.model, scenario.workspace_radius_nm, cfg.wind.samples, seed=cfg.seed + 7919,
                             dtype=dtype)
            self._insert(key, replace(self.calm(scenario, dtype), wind=wind))
        return self._loops[key]

    def _insert(self, key: LoopKey, loop: ClosedLoop) -> None:
        if len(self._loops) >= self.max_entries:
            self._loops.pop(next(iter(self._loops)))
        self._loops[key] = loop


@dataclass(frozen=True)
class StepContext:
    """Everything one MPC step plans from, fixed for the step (:meth:`Predictor.context`).

    scenario; state: ``(A, 4)`` the internal state planned from (float64); active: ``(A,)`` bool,
    the aircraft planned for (flying, or announced to enter); entry_step: ``(A,)`` long, the substep
    from now each announced aircraft enters at (``> 0``; 0 for the others), or None when none is; loop: the scenario's calm-air closed loop in the planner's dtype (its
    destinations and radii are the proposals'); costs: the constraints and cost terms every
    candidate is scored with (each protected radius widened by the step's survey margin, the
    unplanned aircraft's constraints relaxed); unplanned: the aircraft this step's plan does not
    reach, or None.
    """

    scenario: Scenario
    state: torch.Tensor
    active: torch.Tensor
    loop: ClosedLoop
    costs: CostContext
    unplanned: Unplanned | None = None
    entry_step: torch.Tensor | None = None


class Predictor:
    """Rolls candidates ``z`` out over the horizon in the planner's dtype and model, and scores them.

    With a wind model, every candidate is rolled out under ``K = wind.samples`` realisations
    (candidate-major: rows ``b K .. b K + K - 1`` of a trajectory are candidate ``b``), and its
    scores are gathered over them by three rules, each named for what it is for:
    :meth:`cost_over_winds` (the cost the search minimises: the expected value, or
    ``wind.quantile`` of it), :meth:`all_over_winds` (a candidate is feasible only if it is under
    every realisation) and :meth:`mean_over_winds` (violations and intrusions, which rank the
    infeasible candidates, are averaged).
    """

    def __init__(self, config: MPCConfig, cost, loops: LoopCache):
        self.config = config
        self.cost = cost
        self.loops = loops
        self.dtype = DTYPES[config.dtype]
        #: candidates fly the planner's wind model (else calm air)
        self.windy = config.wind.active
        #: wind realisations every candidate is rolled out under
        self.k_wind = config.wind.samples if self.windy else 1

    def context(self, scenario: Scenario, state: torch.Tensor, active: torch.Tensor | Announced | None = None,
                unplanned: Unplanned | None = None, margin_nm: torch.Tensor | None = None) -> StepContext:
        """The :class:`StepContext` of a step planned from internal ``state`` ``(A, 4)``: ``active``, the
        flying aircraft (``(A,)`` bool, default all), or :class:`Announced` with the entries the ground
        knows of; ``unplanned`` aircraft flown to their own goals, each protected radius widened by
        ``margin_nm`` ``(A,)``."""
        if state.shape != (scenario.n_aircraft, 4):
            raise ConfigError(f"state must be ({scenario.n_aircraft}, 4), got {tuple(state.shape)}")
        entry_step = None
        if isinstance(active, Announced):
            if bool((active.entry_step > 0).any()):
                entry_step = active.entry_step
            active = active.planned
        if active is None:
            active = torch.ones(scenario.n_aircraft, dtype=torch.bool)
        limit = None
        if self.config.turn_rate_limit_bank_deg is not None:
            limit = bank_limited_turn_rate(self.config.turn_rate_limit_bank_deg, NOMINAL_SPEED_KT)
        dest = scenario.destinations(dtype=self.dtype)[:, :2]
        radii = scenario.radii(dtype=self.dtype)
        if margin_nm is not None:
            radii = radii + margin_nm.to(radii)
        filed = filed_speeds_kt(scenario, dtype=self.dtype) if self.config.model.filed_speed else None
        unchecked = None if unplanned is None else unplanned.unheld  # only their separation is checked
        own = None
        if not all(a.cooperative for a in scenario.aircraft):  # nor is a non-cooperative aircraft's plan,
            own = ~scenario.cooperative_mask()  # nor the separation of two of them
            unchecked = own if unchecked is None else unchecked | own
        costs = CostContext(dest, radii, scenario.speed_limits_kt, turn_rate_limit=limit,
                            unplanned=unchecked, filed_speeds_kt=filed, uncommanded=own)
        return StepContext(scenario, state, active, self.loops.calm(scenario, self.dtype), costs, unplanned,
                           entry_step)

    def loop(self, ctx: StepContext, held: bool = True, plain_field: bool = False,
             dtype: torch.dtype | None = None) -> ClosedLoop:
        """The loop candidates are rolled out in: the planner's wind model, if any; with
        ``held=False`` as a fallback step flies them (:func:`~nftorch.rollout.fallback_flight`: no
        speed hold, the model's fallback field unless ``plain_field``); in ``dtype`` (default the
        planner's)."""
        dtype = dtype or self.dtype
        if self.windy:
            loop = self.loops.with_wind_model(ctx.scenario, dtype)
        else:
            loop = ctx.loop if dtype == self.dtype else self.loops.calm(ctx.scenario, dtype)
        if loop.own_route is not None:  # non-cooperative aircraft: predicted from their state, constant velocity
            loop = replace(loop, own_route_constant=True)
        return loop if held else fallback_flight(loop, plain_field)

    def has_fallback_field(self, ctx: StepContext) -> bool:
        """Whether a fallback step flies a field of its own (``ModelConfig.fallback_heading_goal_range``)."""
        return ctx.loop.fallback_field is not None

    def holds_speed(self, ctx: StepContext) -> bool:
        """True if the aircraft hold the speed envelope while they fly a cleared plan."""
        return ctx.loop.speed_range is not None

    def predict(self, ctx: StepContext, z: torch.Tensor, held: bool = True, plain_field: bool = False,
                dtype: torch.dtype | None = None) -> Trajectory:
        """Roll out candidates ``z`` ``(B, A, N, 2)`` from the step's state over the horizon
        (``held``, ``plain_field``, ``dtype``: as :meth:`loop`)."""
        dtype = dtype or self.dtype
        loop = self.loop(ctx, held, plain_field, dtype)
        cfg = self.config
        k = self.k_wind
        z = z.to(dtype) if k == 1 else z.to(dtype).repeat_interleave(k, 0)  # candidate-major
        x0 = ctx.state.to(dtype).unsqueeze(0).expand(z.shape[0], -1, -1)
        act = ctx.active.unsqueeze(0).expand(z.shape[0], -1)
        goals = ParamGoals(z, loop, cfg.domain)
        if ctx.unplanned is not None:  # flown as on board: their own goals, the law's speed
            loop, goals = hold_speed(loop, ~ctx.unplanned.unheld), PinnedGoals(goals, ctx.unplanned)
        return rollout(loop, x0, goals, cfg.horizon, cfg.steps_per_segment, act, entry_step=ctx.entry_step)

    def evaluate(self, ctx: StepContext, z: torch.Tensor, held: bool = True, plain_field: bool = False,
                 dtype: torch.dtype | None = None) -> tuple[Trajectory, CostEval]:
        """Candidates' trajectories (``B * K``, candidate-major) and hard costs over the
        realisations (``B``), rolled out in ``dtype`` (default the planner's)."""
        traj = self.predict(ctx, z, held, plain_field, dtype)
        return traj, self.hard_cost(traj, ctx.costs)

    def hard_cost(self, traj: Trajectory, costs: CostContext) -> CostEval:
        """The hard cost of predicted trajectories over the wind realisations; a candidate with a
        non-finite rollout under any realisation is infeasible, at infinite cost and violation."""
        ev = self.cost(traj, costs)
        if self.k_wind > 1:
            ev = type(ev)(self.cost_over_winds(ev.value), self.all_over_winds(ev.feasible),
                          self.mean_over_winds(ev.violation))
        finite = self.all_over_winds(torch.isfinite(traj.states).flatten(1).all(-1))
        if not bool(finite.all()):
            inf = torch.full_like(ev.value, math.inf)
            ev = type(ev)(torch.where(finite, ev.value, inf), ev.feasible & finite,
                          torch.where(finite, ev.violation, inf))
        return ev

    def leading_separation(self, traj: Trajectory, costs: CostContext, segments: int) -> torch.Tensor:
        """``(B,)`` the predicted intrusion alone (:func:`~nftorch.costs.separation_violation`) over the
        first ``segments`` segments, averaged over the wind realisations."""
        return self.mean_over_winds(separation_violation(traj.head(segments * traj.steps_per_segment), costs))

    def cost_over_winds(self, values: torch.Tensor) -> torch.Tensor:
        """``(B * K,)`` per-realisation costs -> ``(B,)`` the cost the search minimises: their expected
        value, or their ``wind.quantile``."""
        k = self.k_wind
        if k == 1:
            return values
        v = values.view(-1, k)
        if self.config.wind.quantile is None:
            return v.mean(1)
        return torch.quantile(v, self.config.wind.quantile, dim=1, interpolation="higher")  # no inf - inf

    def mean_over_winds(self, values: torch.Tensor) -> torch.Tensor:
        """``(B * K,)`` -> ``(B,)`` the mean over the realisations (violations and intrusions)."""
        return values if self.k_wind == 1 else values.view(-1, self.k_wind).mean(1)

    def all_over_winds(self, flags: torch.Tensor) -> torch.Tensor:
        """``(B * K,)`` bool -> ``(B,)``: true under every realisation (feasibility)."""
        return flags if self.k_wind == 1 else flags.view(-1, self.k_wind).all(1)


def select_candidate(traj: Trajectory, index: int) -> Trajectory:
    """Row ``index`` of ``traj`` as a detached one-candidate trajectory."""
    sl = slice(index, index + 1)
    return Trajectory(
        states=traj.states[sl].detach().clone(),
        inputs=traj.inputs[sl].detach().clone(),
        active=traj.active[sl].clone(),
        goals=traj.goals[sl].detach().clone(),
        dt=traj.dt,
        steps_per_segment=traj.steps_per_segment,
        length_scale_nm=traj.length_scale_nm,
    )
