"""Safeguarded gradient refinement of one MPC step's best sampled candidates.

:meth:`Refiner.refine` refines the ``top_k`` best sampled candidates by :func:`nftorch.refine.refine`
on the softened cost, each iterate rolled out as the step is flown (on a fallback step without the
speed hold, in its field: ``SampledStep.held``, ``SampledStep.plain_field``). Its objective returns the surrogate and the hard cost of each iterate, so
``refine`` keeps, per candidate, the best iterate under the hard cost. The plans considered are the
last iterates and those best earlier iterates that beat their start; each is re-scored with the hard
cost and may replace the step's plan only if it is not worse than its sampled origin and than the
step's sampled best (cost first, then violation). Refinement therefore never makes the plan worse
under the hard cost. The outcome is a typed :class:`RefinementResult`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..costs import CostEval, better, detours_nm, ranking, speed_changes_nm
from ..modes import RefineWhen
from ..refine import RefineConfig, refine, soft_cost
from ..rollout import Trajectory
from .prediction import Predictor, select_candidate
from .step import SampledStep


@dataclass(frozen=True)
class RefinementResult:
    """What refining one MPC step gave.

    z: ``(A, N, 2)`` the plan to apply; trajectory: its predicted rollout (wind realisation 0);
    cost, violation: its hard cost. start_cost, start_violation: the hard cost of the step's sampled
    best, which the plan is never worse than. refined: the plan is a refined iterate (else it is the
    sampled best, unchanged). origin: the sampled candidate the plan is, or was refined from.
    candidates: the sampled candidates that were refined, best first. best_iteration: the objective
    evaluation whose iterate the plan is; ``len(cost_history)`` for a last iterate (the optimiser's
    final point, scored only by the safeguard), -1 when not refined. cost_history: the mean surrogate
    cost over the refined candidates at each evaluation. hard_history: ``(E + 1, len(candidates))``
    the hard cost of each refined candidate's iterate at each evaluation, then of its last iterate.
    nonfinite_grads: gradient entries that were NaN or infinite and were zeroed.
    """

    z: torch.Tensor
    trajectory: Trajectory
    cost: float
    violation: float
    start_cost: float
    start_violation: float
    refined: bool
    origin: int
    candidates: list[int]
    best_iteration: int
    cost_history: list[float]
    hard_history: torch.Tensor
    nonfinite_grads: int


class Refiner:
    """Refines a :class:`~nftorch.planner.step.SampledStep` (see the module docstring)."""

    def __init__(self, cost_name: str, config: RefineConfig, predictor: Predictor):
        self.cost_name = cost_name
        self.config = config
        self.predictor = predictor

    def wants(self, sampled: SampledStep) -> bool:
        """Does ``sampled`` get refined (``config.steps > 0`` and ``config.when``)?"""
        cfg = self.config
        if cfg.steps == 0:
            return False
        if cfg.when == RefineWhen.ALWAYS or sampled.fallback:
            return True
        if cfg.when == RefineWhen.FALLBACK:
            return False
        return manoeuvre_nm(sampled) >= cfg.min_manoeuvre_nm

    def refine(self, sampled: SampledStep) -> RefinementResult:
        cfg = self.config
        predictor = self.predictor
        step, ev, best = sampled.context, sampled.evaluation, sampled.best
        ctx = step.costs
        top = ranking(ev)[: cfg.top_k]
        n = len(top)
        # predicted as the step is flown: without the speed hold on a fallback step, in its field
        flown = dict(held=sampled.held, plain_field=sampled.plain_field)

        def objective(z: torch.Tensor) -> tuple[torch.Tensor, CostEval]:
            traj = predictor.predict(step, z, **flown)
            with torch.no_grad():
                hard = predictor.hard_cost(traj, ctx)
            return predictor.cost_over_winds(soft_cost(self.cost_name, traj, ctx, cfg.temps)), hard

        start = CostEval(ev.value[top], ev.feasible[top], ev.violation[top])
        info = refine(sampled.z[top], objective, cfg, start=start)
        tracked = info.best
        improved = tracked.improved
        # the plans considered: the last iterates, then the best earlier iterates that beat their start
        plans = torch.cat([info.z, tracked.z[improved]])
        origin = list(range(n)) + improved.nonzero().flatten().tolist()
        iteration = [len(info.history)] * n + tracked.evaluation[improved].tolist()
        with torch.no_grad():
            r_traj, r_ev = predictor.evaluate(step, plans, **flown)
        hard_history = torch.cat((tracked.values, r_ev.value[:n].detach().unsqueeze(0).to(tracked.values)))
        common = dict(start_cost=float(ev.value[best]), start_violation=float(ev.violation[best]),
                      candidates=list(top), cost_history=info.history, hard_history=hard_history,
                      nonfinite_grads=info.nonfinite_grads)
        # each plan may replace its sampled origin only if it is not worse under the hard cost
        keep = [k for k in range(len(origin)) if _not_worse(r_ev, k, ev, int(top[origin[k]]))]
        if keep:
            kept = set(keep)
            k = next(i for i in ranking(r_ev) if i in kept)
            if _not_worse(r_ev, k, ev, best):
                return RefinementResult(plans[k], select_candidate(r_traj, k * predictor.k_wind),
                                        float(r_ev.value[k]), float(r_ev.violation[k]), refined=True,
                                        origin=int(top[origin[k]]), best_iteration=iteration[k], **common)
        return RefinementResult(sampled.z[best], sampled.candidate(best), float(ev.value[best]),
                                float(ev.violation[best]), refined=False, origin=best, best_iteration=-1, **common)


def manoeuvre_nm(sampled: SampledStep) -> float:
    """The sampled plan's detour plus speed change over the horizon, summed over the aircraft (nm)."""
    traj, ctx = sampled.candidate(sampled.best), sampled.context.costs
    return float((detours_nm(traj, ctx) + speed_changes_nm(traj, ctx)).sum())


def _not_worse(ev_a: CostEval, i: int, ev_b: CostEval, j: int) -> bool:
    """Is candidate ``i`` of ``ev_a`` not worse than ``j`` of ``ev_b`` (:func:`~nftorch.costs.better`)?"""
    return not bool(better(float(ev_b.value[j]), float(ev_b.violation[j]), float(ev_a.value[i]), float(ev_a.violation[i])))
