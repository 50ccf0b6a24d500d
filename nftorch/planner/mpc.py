"""The planner's facade: :class:`MPCPlanner` composes the plan step, the refiner and the runner."""

from __future__ import annotations

import time
from typing import Sequence

import torch

from ..costs import CostContext, CostEval, make_cost
from ..errors import ConfigError
from ..faults import Fault
from ..modes import Select
from ..proposals import make_proposal
from ..rollout import ClosedLoop, Trajectory
from ..scenario import Scenario
from ..simulation import initial_state
from ..units import state_to_internal
from ..wind import WindConfig
from .config import MPCConfig
from .prediction import Announced, LoopCache, PlannedSubset, Predictor, StepContext, Unplanned, planned_subset
from .refiner import Refiner
from .runner import RunResult, run_closed_loop
from .step import Plan, PlanInfo, PlanStep, assemble_plan


class MPCPlanner:
    """The ground MPC with the randomized optimiser of Table 2 (see :mod:`nftorch.planner`).

    Attributes: ``config``; ``proposal`` and ``cost`` (built from it); ``generator``, the planner's
    own ``torch.Generator`` (seeded from ``config.seed`` unless one is given); ``dtype`` of the
    candidate rollouts.
    """

    def __init__(self, config: MPCConfig | None = None, *, generator: torch.Generator | None = None, **options):
        config = config or MPCConfig()
        if options:  # fields or flat options (MPCConfig.with_options): MPCPlanner(samples=30)
            config = config.with_options(**options)
        self.config = config
        self.proposal = make_proposal(config.search.proposal, config)  # a learned one refuses another planner
        if getattr(self.proposal, "needs_anchors", False) and config.search.select == Select.CHAIN:
            raise ConfigError(f"proposal {getattr(self.proposal, 'name', 'custom')!r} has no density for Table 2's "
                              "chain: use select='candidate'")
        self.cost = make_cost(config.cost)
        self.generator = generator or torch.Generator(device="cpu").manual_seed(config.seed)
        self._loops = LoopCache(config)
        self._predictor = Predictor(config, self.cost, self._loops)
        self.dtype = self._predictor.dtype
        self._step = PlanStep(config, self.proposal, self._predictor)
        self._refiner = Refiner(config.cost, config.refine, self._predictor)

    def context(self, scenario: Scenario, state: torch.Tensor | None = None, active: torch.Tensor | None = None,
                *, internal: bool = True, unplanned: Unplanned | None = None,
                margin_nm: torch.Tensor | None = None) -> StepContext:
        """The :class:`~nftorch.planner.prediction.StepContext` a step plans from (arguments as
        :meth:`plan`; ``state`` in internal units unless ``internal=False``)."""
        if state is None:
            state = initial_state(scenario, torch.float64)[0]
        elif not internal:
            state = state_to_internal(torch.as_tensor(state, dtype=torch.float64), scenario.workspace_radius_nm)
        return self._predictor.context(scenario, state, active, unplanned, margin_nm)

    def predict(self, scenario: Scenario, state: torch.Tensor, z: torch.Tensor,
                active: torch.Tensor | None = None) -> Trajectory:
        """Roll out candidates ``z`` ``(B, A, N, 2)`` from internal ``state`` ``(A, 4)`` over the horizon."""
        return self._predictor.predict(self.context(scenario, state, active), z)

    def evaluate(self, scenario: Scenario, state: torch.Tensor, z: torch.Tensor,
                 active: torch.Tensor | None = None) -> tuple[Trajectory, CostEval]:
        """Candidates' trajectories (``B * K`` with ``K`` wind realisations, candidate-major) and
        hard costs over the realisations: ``(Trajectory, CostEval (B,))``."""
        return self._predictor.evaluate(self.context(scenario, state, active), z)

    def closed_loop(self, scenario: Scenario, dtype: torch.dtype) -> ClosedLoop:
        """The calm-air closed loop of ``scenario`` in ``dtype`` (cached)."""
        return self._loops.calm(scenario, dtype)

    def cost_context(self, scenario: Scenario) -> CostContext:
        """The constraints and cost terms candidates of ``scenario`` are scored with (no faults)."""
        return self.context(scenario).costs

    def plan(
        self,
        scenario: Scenario,
        state: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
        previous: torch.Tensor | None = None,
        *,
        internal: bool = False,
        unplanned: Unplanned | None = None,
        margin_nm: torch.Tensor | None = None,
        announced: torch.Tensor | None = None,
    ) -> tuple[Plan, PlanInfo]:
        """Plan one MPC step: sample (:class:`~nftorch.planner.step.PlanStep`), refine where
        ``config.refine`` says (:meth:`~nftorch.planner.refiner.Refiner.wants`), assemble.

        In a scenario with entries (``enter_min``) the step plans on the aircraft it plans for alone,
        those in the air and those announced: their sub-scenario is planned as a scenario of its own
        and the plan is scattered back (:class:`~nftorch.planner.prediction.PlannedSubset`), so the
        plan is the one of those aircraft alone, and an aircraft not planned for has none (the
        nominal ``z``, its destination as its goals, predicted not flying). A closed encounter is
        planned on all its aircraft, arrived ones masked.

        Args:
            scenario: the scenario (destinations, radii, envelope, workspace).
            state: ``(A, 4)`` current states ``[x_nm, y_nm, heading_rad, speed_kt]`` (or internal
                units with ``internal=True``); default the scenario's initial state.
            active: ``(A,)`` bool, aircraft in the air (default all, or with ``announced`` all those not
                announced).
            previous: ``(A, N, 2)`` previous plan's ``z`` for the warm start.
            announced: ``(A,)`` integers, the entries the ground knows of (its flight plans): for
                each aircraft announced to enter, the substep from now it enters at (``> 0``;
                ``nftorch.simulation.entry_steps(scenario, dt_min)`` minus the substeps flown), 0 for
                the others. The step plans for the aircraft in the air and the announced ones, each of
                these from its entry on. The closed loop announces the entries within
                ``config.announce_min``.
            unplanned: aircraft this plan will not reach and the goals they fly instead
                (:class:`~nftorch.planner.prediction.Unplanned`; the closed loop passes them under
                link faults when ``config.faults.link_aware``): predicted as they fly, and only their
                separation from the others is checked.
            margin_nm: ``(A,)`` nm by which the constraint check widens each aircraft's protected
                radius (the closed loop passes it under surveillance noise:
                ``config.faults.survey_margin_sigmas``); a pair then needs ``r_i + r_j + m_i + m_j``.
        """
        if announced is not None:
            active = _announced(scenario, active, announced)
        if state is None:
            state = initial_state(scenario, torch.float64)[0]
        elif not internal:
            state = state_to_internal(torch.as_tensor(state, dtype=torch.float64), scenario.workspace_radius_nm)
        if state.shape != (scenario.n_aircraft, 4):
            raise ConfigError(f"state must be ({scenario.n_aircraft}, 4), got {tuple(state.shape)}")
        subset = planned_subset(scenario, active)
        if subset is None:
            return self._plan(scenario, state, active, previous, unplanned, margin_nm)
        if subset.scenario is None:  # no one to plan for
            return self._no_plan(scenario, subset, state)
        plan, info = self._plan(subset.scenario, *subset.gather(state, active, previous, unplanned, margin_nm))
        z, predicted = subset.scatter(plan.z, plan.predicted, state, _destinations(scenario))
        return Plan(z, predicted.goals_nm[0], torch.rad2deg(predicted.goals[0, :, :, 2]), predicted), info

    def _plan(self, scenario: Scenario, state: torch.Tensor, active, previous: torch.Tensor | None,
              unplanned: Unplanned | None, margin_nm: torch.Tensor | None) -> tuple[Plan, PlanInfo]:
        """One step planned on every aircraft of ``scenario`` (internal ``state``)."""
        ctx = self._predictor.context(scenario, state, active, unplanned, margin_nm)
        sampled = self._step.sample(ctx, previous, self.generator)
        refinement = self._refiner.refine(sampled) if self._refiner.wants(sampled) else None
        return assemble_plan(sampled, refinement)

    def _no_plan(self, scenario: Scenario, subset: PlannedSubset, state: torch.Tensor) -> tuple[Plan, PlanInfo]:
        """A step with no aircraft to plan for: no candidate is drawn or rolled out, and no aircraft has a plan."""
        started = time.perf_counter()
        cfg, dtype = self.config, self.dtype
        samples = cfg.horizon * cfg.steps_per_segment + 1
        empty = Trajectory(torch.zeros((1, 0, samples, 4), dtype=dtype),
                           torch.zeros((1, 0, samples - 1, 2), dtype=dtype),
                           torch.zeros((1, 0, samples), dtype=torch.bool), torch.zeros((1, 0, cfg.horizon, 3), dtype=dtype),
                           cfg.model.dt_min, cfg.steps_per_segment, scenario.workspace_radius_nm)
        z, predicted = subset.scatter(torch.zeros((0, cfg.horizon, 2), dtype=dtype), empty, state,
                                      _destinations(scenario))
        elapsed = time.perf_counter() - started
        info = PlanInfo(best_cost=0.0, best_index=0, cost_history=[], acceptance_rate=0.0, feasible_count=0,
                        fallback=False, rollout_time_s=0.0, chain_time_s=0.0, plan_time_s=elapsed, sampled_cost=0.0)
        return Plan(z, predicted.goals_nm[0], torch.rad2deg(predicted.goals[0, :, :, 2]), predicted), info

    def run(
        self,
        scenario: Scenario,
        progress: bool = False,
        faults: Sequence[Fault | str] = (),
        fault_seed: int = 0,
        wind: WindConfig | None = None,
        wind_seed: int = 0,
    ) -> RunResult:
        """Run the MPC closed loop on ``scenario`` (:func:`~nftorch.planner.runner.run_closed_loop`).

        Args:
            faults: ground-link / surveillance faults (:mod:`nftorch.faults`), as ``Fault`` objects
                or spec strings such as ``"link-loss:6-15"``.
            fault_seed: seed of the surveillance-noise generator (separate from the planner's).
            wind: the true wind the aircraft fly in (one realisation, seeded by ``wind_seed``);
                the planner only knows ``config.wind.model``.
        """
        return run_closed_loop(scenario, self.config, self.plan, self.closed_loop(scenario, torch.float64),
                               progress=progress, faults=faults, fault_seed=fault_seed, wind=wind,
                               wind_seed=wind_seed)


def _announced(scenario: Scenario, active: torch.Tensor | Announced | None, announced: torch.Tensor) -> Announced:
    """The :class:`~nftorch.planner.prediction.Announced` of :meth:`MPCPlanner.plan`'s ``active`` and
    ``announced``."""
    n = scenario.n_aircraft
    if isinstance(active, Announced):
        raise ConfigError("plan: give the announced entries either as announced= or in an Announced active, not both")
    announced = torch.as_tensor(announced)
    if announced.shape != (n,) or announced.dtype.is_floating_point or announced.dtype == torch.bool:
        raise ConfigError(f"announced must be an integer ({n},) tensor of entry substeps, "
                          f"got {announced.dtype} {tuple(announced.shape)}")
    if bool((announced < 0).any()):
        raise ConfigError("announced entry substeps must be >= 0 (0: not announced)")
    flying = announced == 0 if active is None else torch.as_tensor(active, dtype=torch.bool)
    if bool((flying & (announced > 0)).any()):
        raise ConfigError("an aircraft in the air (active) cannot be announced to enter")
    return Announced(flying, announced.to(torch.long))


def _destinations(scenario: Scenario) -> torch.Tensor:
    """``(A, 3)`` internal destinations ``[x, y, theta_d]`` (float64), as the scenario's closed loop has them."""
    dest = scenario.destinations(dtype=torch.float64)
    return torch.cat((dest[:, :2] / scenario.workspace_radius_nm, dest[:, 2:]), -1)
