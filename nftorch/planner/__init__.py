"""The ground MPC of Tables 1-2: plan intermediate goals every T minutes, apply the first segment.

    planner = MPCPlanner(MPCConfig(seed=0), samples=300)   # or MPCConfig(search=SearchConfig(samples=300))
    result = planner.run(resolve_scenario("paper3"))          # RunResult
    plan, info = planner.plan(scenario, state_nm_kt)          # one MPC step

One MPC step (:meth:`MPCPlanner.plan`): draw ``search.samples`` goal sequences ``Theta`` from the
proposal ``g`` (candidate 0 is the previous plan shifted by one segment when ``search.warm_start``
is on), roll them out in batches over the horizon ``N T``, score them with the cost, repair or fall
back when none is feasible, run the annealing chain over the scores and apply the best candidate,
refined by gradient steps if ``refine`` is on (:mod:`~nftorch.planner.step` has the stages).
:meth:`MPCPlanner.run` applies the first segment of each plan to the aircraft (re-simulated in
float64 from the true state), until every aircraft is within ``Delta`` of its destination or
``max_minutes`` have passed.

Arrived aircraft leave the sector: they are frozen and removed from everyone's field, their rows in
``trajectory.csv`` end, and their cost terms are 0. If no candidate of a step is feasible, the step
*falls back* to the candidate with the smallest constraint violation (flagged in ``PlanInfo`` and
counted in ``RunResult.fallback_steps``), never a crash. If a non-finite value ever appears in
the executed closed loop, :meth:`MPCPlanner.run` raises :class:`~nftorch.errors.NumericalError`
naming the MPC step, the aircraft and the quantity, with the run so far (``complete=False``) as its
``partial`` attribute.

Modules: ``config`` (:class:`MPCConfig`, its groups, presets and flat options), ``prediction`` (the
step's :class:`StepContext`, the cached closed loops, candidate rollouts and hard costs over the
wind realisations), ``step`` (the stages of one step: start, search, repair, choose, fall back;
:class:`Plan`, :class:`PlanInfo`), ``refiner`` (the safeguarded
refinement, returning a :class:`RefinementResult`), ``runner`` (the closed loop with faults, noise,
the plant's wind, progress and interrupts; :class:`RunResult`), ``mpc`` (:class:`MPCPlanner`,
composing them).
"""

from .config import (DTYPES, OPTIONS, FallbackConfig, FaultsConfig, MPCConfig, RepairConfig, SearchConfig,
                     WindPlanning)
from .mpc import MPCPlanner
from .prediction import LoopCache, LoopKey, PinnedGoals, Predictor, StepContext, Unplanned, select_candidate
from .refiner import RefinementResult, Refiner
from .runner import RunResult, run_closed_loop
from .step import Candidates, Choice, Plan, PlanInfo, PlanStep, SampledStep, SearchStart, assemble_plan

__all__ = [
    "MPCConfig", "SearchConfig", "RepairConfig", "FallbackConfig", "FaultsConfig", "WindPlanning", "OPTIONS",
    "MPCPlanner", "Plan", "PlanInfo", "RunResult", "RefinementResult",
    "PlanStep", "SearchStart", "Candidates", "Choice", "SampledStep", "Refiner", "Predictor", "StepContext",
    "LoopCache", "LoopKey", "DTYPES", "Unplanned", "PinnedGoals", "assemble_plan", "run_closed_loop",
    "select_candidate",
]
