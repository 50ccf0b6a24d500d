"""The ground MPC of Tables 1-2: plan intermediate goals every T minutes, apply the first segment.

    planner = MPCPlanner(MPCConfig(cost="distance", samples=300, seed=0))
    result = planner.run(resolve_scenario("paper3"))          # RunResult
    plan, info = planner.plan(scenario, state_nm_kt)          # one MPC step

One MPC step (:meth:`MPCPlanner.plan`): draw ``samples`` goal sequences ``Theta`` from the proposal
``g`` (candidate 0 is the previous plan shifted by one segment when ``warm_start`` is on), roll all
of them out in one batch over the horizon ``N T``, score them with the cost, run the annealing chain
over the scores and return the best chain state, refined by gradient steps if ``refine`` is on.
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

Modules: ``config`` (:class:`MPCConfig` and its presets), ``prediction`` (the cached closed loops,
candidate rollouts and hard costs over the wind realisations), ``step`` (sampling, evaluation,
chain and fallback of one step; :class:`Plan`, :class:`PlanInfo`), ``refiner`` (the safeguarded
refinement, returning a :class:`RefinementResult`), ``runner`` (the closed loop with faults, noise,
the plant's wind, progress and interrupts; :class:`RunResult`), ``mpc`` (:class:`MPCPlanner`,
composing them).
"""

from .config import DTYPES, MPCConfig
from .mpc import MPCPlanner
from .prediction import LoopCache, LoopKey, PinnedGoals, Predictor, Unplanned, select_candidate
from .refiner import RefinementResult, Refiner, _not_worse
from .runner import RunResult, run_closed_loop
from .step import Plan, PlanInfo, PlanStep, SampledStep, _direct_plan, _ranking, assemble_plan

_select = select_candidate

__all__ = [
    "MPCConfig", "MPCPlanner", "Plan", "PlanInfo", "RunResult", "RefinementResult",
    "PlanStep", "SampledStep", "Refiner", "Predictor", "LoopCache", "LoopKey", "DTYPES", "Unplanned", "PinnedGoals",
    "assemble_plan", "run_closed_loop", "select_candidate",
]
