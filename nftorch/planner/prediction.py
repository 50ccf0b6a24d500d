"""The planner's model of the future: candidate rollouts over the horizon and their hard cost.

:class:`LoopCache` holds the closed loops (calm air, or the planner's wind model with its ``K``
realisations) of the most recent scenarios; :class:`Predictor` rolls candidates out in them and
scores them, aggregating over the wind realisations (expected value or a quantile).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, replace

import torch

from ..costs import CostContext, CostEval, constraint_violation, separation_violation
from ..goals import ParamGoals
from ..rollout import ClosedLoop, Trajectory, fallback_flight, hold_speed, rollout
from ..scenario import Scenario
from ..simulation import build_closed_loop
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
        """That loop in the ``wind_samples`` realisations of the planner's ``wind_model`` (seeded from
        ``seed``, fixed per planner)."""
        cfg = self.config
        key = LoopKey(scenario, dtype, wind_model=True)
        if key not in self._loops:
            wind = WindField(cfg.wind_model, scenario.workspace_radius_nm, cfg.wind_samples, seed=cfg.seed + 7919,
                             dtype=dtype)
            self._insert(key, replace(self.calm(scenario, dtype), wind=wind))
        return self._loops[key]

    def _insert(self, key: LoopKey, loop: ClosedLoop) -> None:
        if len(self._loops) >= self.max_entries:
            self._loops.pop(next(iter(self._loops)))
        self._loops[key] = loop


class Predictor:
    """Rolls candidates ``z`` out over the horizon in the planner's dtype and model, and scores them.

    With a wind model, every candidate is rolled out under ``K = wind_samples`` realisations
    (candidate-major: rows ``b K .. b K + K - 1`` of a trajectory are candidate ``b``) and its
    costs are aggregated over them.
    """

    def __init__(self, config: MPCConfig, cost, loops: LoopCache):
        self.config = config
        self.cost = cost
        self.loops = loops
        self.dtype = DTYPES[config.dtype]
        #: candidates fly the planner's wind model (else calm air)
        self.windy = not (config.wind_model is None or config.wind_model.calm)
        #: wind realisations every candidate is rolled out under
        self.k_wind = config.wind_samples if self.windy else 1
        #: aircraft the step being planned does not reach (:meth:`link_state`), or None
        self.unplanned: Unplanned | None = None
        #: ``(A,)`` nm the step being planned widens each protected radius by (:meth:`link_state`), or None
        self.margin_nm: torch.Tensor | None = None

    @contextmanager
    def link_state(self, unplanned: Unplanned | None = None, margin_nm: torch.Tensor | None = None):
        """Within the block, predictions fly ``unplanned`` aircraft to their own goals, and the
        constraint check widens each aircraft's protected radius by ``margin_nm`` ``(A,)``."""
        previous = self.unplanned, self.margin_nm
        self.unplanned, self.margin_nm = unplanned, margin_nm
        try:
            yield self
        finally:
            self.unplanned, self.margin_nm = previous

    def loop(self, scenario: Scenario, held: bool = True, plain_field: bool = False) -> ClosedLoop:
        """The loop candidates are rolled out in: the planner's wind model, if any; with
        ``held=False`` as a fallback step flies them (:func:`~nftorch.rollout.fallback_flight`: no
        speed hold, the model's fallback field unless ``plain_field``)."""
        loop = self.loops.with_wind_model(scenario, self.dtype) if self.windy else self.loops.calm(scenario, self.dtype)
        return loop if held else fallback_flight(loop, plain_field)

    def has_fallback_field(self, scenario: Scenario) -> bool:
        """Whether a fallback step flies a field of its own (``ModelConfig.fallback_heading_goal_range``)."""
        return self.loops.calm(scenario, self.dtype).fallback_field is not None

    def holds_speed(self, scenario: Scenario) -> bool:
        """True if the aircraft hold the speed envelope while they fly a cleared plan."""
        return self.loops.calm(scenario, self.dtype).speed_range is not None

    def cost_context(self, scenario: Scenario) -> CostContext:
        limit = None
        if self.config.turn_rate_limit_bank_deg is not None:
            limit = bank_limited_turn_rate(self.config.turn_rate_limit_bank_deg, NOMINAL_SPEED_KT)
        dest = scenario.destinations(dtype=self.dtype)[:, :2]
        radii = scenario.radii(dtype=self.dtype)
        if self.margin_nm is not None:
            radii = radii + self.margin_nm.to(radii)
        return CostContext(dest, radii, scenario.speed_limits_kt, turn_rate_limit=limit,
                           unplanned=None if self.unplanned is None else self.unplanned.unheld)

    def predict(self, scenario: Scenario, state: torch.Tensor, z: torch.Tensor,
                active: torch.Tensor | None = None, held: bool = True, plain_field: bool = False) -> Trajectory:
        """Roll out candidates ``z`` ``(B, A, N, 2)`` from internal ``state`` ``(A, 4)`` over the horizon
        (``held``, ``plain_field``: as :meth:`loop`)."""
        loop = self.loop(scenario, held, plain_field)
        cfg = self.config
        k = self.k_wind
        z = z.to(self.dtype) if k == 1 else z.to(self.dtype).repeat_interleave(k, 0)  # candidate-major
        x0 = state.to(self.dtype).unsqueeze(0).expand(z.shape[0], -1, -1)
        act = None if active is None else active.unsqueeze(0).expand(z.shape[0], -1)
        goals = ParamGoals(z, loop, cfg.domain)
        if self.unplanned is not None:  # flown as on board: their own goals, the law's speed
            loop, goals = hold_speed(loop, ~self.unplanned.unheld), PinnedGoals(goals, self.unplanned)
        return rollout(loop, x0, goals, cfg.horizon, cfg.steps_per_segment, act)

    def evaluate(self, scenario: Scenario, state: torch.Tensor, z: torch.Tensor,
                 active: torch.Tensor | None = None, held: bool = True,
                 plain_field: bool = False) -> tuple[Trajectory, CostEval]:
        """Candidates' trajectories (``B * K``, candidate-major) and hard costs aggregated over the
        realisations (``B``)."""
        traj = self.predict(scenario, state, z, active, held, plain_field)
        return traj, self.hard_cost(traj, self.cost_context(scenario))

    def hard_cost(self, traj: Trajectory, ctx: CostContext) -> CostEval:
        """The hard cost of predicted trajectories, aggregated over the wind realisations."""
        ev = self.cost(traj, ctx)
        if self.k_wind > 1:
            k = self.k_wind
            ev = type(ev)(self.aggregate(ev.value), ev.feasible.view(-1, k).all(1), ev.violation.view(-1, k).mean(1))
        return ev

    def leading_violation(self, traj: Trajectory, ctx: CostContext, segments: int) -> torch.Tensor:
        """``(B,)`` the constraint violation over the first ``segments`` segments of the horizon only
        (0 exactly when every wind realisation is feasible there)."""
        v = constraint_violation(traj.head(segments * traj.steps_per_segment), ctx)
        return v if self.k_wind == 1 else v.view(-1, self.k_wind).amax(1)

    def leading_separation(self, traj: Trajectory, ctx: CostContext, segments: int) -> torch.Tensor:
        """``(B,)`` the predicted intrusion alone (:func:`~nftorch.costs.separation_violation`) over the
        first ``segments`` segments, averaged over the wind realisations as :meth:`hard_cost` averages
        the violation."""
        v = separation_violation(traj.head(segments * traj.steps_per_segment), ctx)
        return v if self.k_wind == 1 else v.view(-1, self.k_wind).mean(1)

    def aggregate(self, values: torch.Tensor) -> torch.Tensor:
        """``(B * K,)`` per-realisation values -> ``(B,)`` expected value (or quantile) over ``K``."""
        k = self.k_wind
        if k == 1:
            return values
        v = values.view(-1, k)
        if self.config.wind_quantile is None:
            return v.mean(1)
        return torch.quantile(v, self.config.wind_quantile, dim=1, interpolation="higher")  # no inf - inf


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
