"""One MPC step without refinement: sample candidates, evaluate them, run the chain, fall back.

:meth:`PlanStep.sample` draws ``samples`` goal sequences ``Theta`` from the proposal ``g``
(candidate 0 is the previous plan shifted by one segment when ``warm_start`` is on; for proposals
that need anchors, the anchors are the first candidates, and the samples are drawn in
``search_rounds`` rounds, each later round around the best candidates so far), rolls each round out
in one batch, scores them,
runs the annealing chain over the scores and picks the best (the chain's or the lowest-cost
candidate). A search that found nothing feasible runs up to ``repair_rounds`` more rounds
(``repair="min-conflict"``: each candidate the least-violating one with a single conflicting
aircraft's plan redrawn; ``"min-conflict-merge"``: then one candidate merging every aircraft's
best redraw). If no candidate is feasible, the step *falls back*: to the candidate with the smallest
constraint violation, or with ``fallback_tolerance > 0`` to the cheapest of those within that
tolerance of it (:func:`fallback_choice`). The result, a :class:`SampledStep`, goes to the refiner (if refinement is on)
and then to :func:`assemble_plan`, which builds the :class:`Plan` and its :class:`PlanInfo`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Any

import torch

from ..costs import CostEval, aircraft_violation
from ..physics.geometry import pairwise_distances
from ..errors import ConfigError
from ..proposals import LocalProposal, PlanContext
from ..rollout import Trajectory
from ..sampler import ChainResult, annealing_sampler
from ..scenario import Scenario
from ..simulation import initial_state
from ..units import state_to_internal
from .config import MPCConfig
from .prediction import Predictor, select_candidate


@dataclass
class Plan:
    """One MPC step's chosen goal sequence (interface units).

    z: ``(A, N, 2)`` goal parameters; goals_nm: ``(A, N, 2)`` and goal_headings_deg: ``(A, N)``
    as predicted by the rollout of the chosen candidate; predicted: that candidate's trajectory.
    """

    z: torch.Tensor
    goals_nm: torch.Tensor
    goal_headings_deg: torch.Tensor
    predicted: Trajectory


@dataclass
class PlanInfo:
    """Diagnostics of one MPC step.

    ``best_index``: the candidate the applied plan is (or, when ``refined``, was refined from);
    ``sampled_cost``: the cost of the best sampled candidate before refinement; ``nonfinite_grads``:
    gradient entries refinement found NaN or infinite and zeroed (it warns when there are any);
    ``speed_hold``: the plan is flown with the vehicle's speed hold (False on a fallback step of a
    model with ``speed_saturation``: the candidates were re-scored without it, see :class:`PlanStep`,
    and the aircraft fly the law's speed); ``cleared_segments``: None if the plan is feasible over the
    whole horizon, else the leading segments it is feasible over (``MPCConfig.clear_segments``);
    ``plain_field``: a fallback step flown in the plain field instead of the model's fallback field
    (``ModelConfig.fallback_heading_goal_range``), because its plan there was predicted to lose
    separation within the first segment."""

    best_cost: float
    best_index: int
    cost_history: list[float]
    acceptance_rate: float
    feasible_count: int
    fallback: bool
    rollout_time_s: float
    chain_time_s: float
    plan_time_s: float
    sampled_cost: float = math.nan
    refined: bool = False
    refine_time_s: float = 0.0
    nonfinite_grads: int = 0
    speed_hold: bool = True
    cleared_segments: int | None = None
    plain_field: bool = False

    def to_dict(self, history: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if not history:
            d.pop("cost_history")
        return d


@dataclass
class SampledStep:
    """The sampled half of one MPC step.

    state, active: the internal ``(A, 4)`` state planned from and the ``(A,)`` flying aircraft;
    z: ``(B, A, N, 2)`` the candidates; trajectory: their rollouts (``B * k_wind`` rows,
    candidate-major); evaluation: their hard costs ``(B,)`` (non-finite rollouts infeasible);
    chain: the annealing chain over the costs; best: the chosen candidate; fallback: no candidate
    was feasible, ``best`` has the smallest violation; held: the trajectories are flown with the
    vehicle's speed hold; cleared_segments: None if ``best`` is feasible over the whole horizon (or
    the step fell back), else the leading segments it is feasible over (``MPCConfig.clear_segments``);
    plain_field: a fallback step whose trajectories are in the plain field, not the model's fallback
    field (its plan there lost separation within the first segment).
    ``*_at``: ``time.perf_counter()`` marks.
    """

    state: torch.Tensor
    active: torch.Tensor
    z: torch.Tensor
    trajectory: Trajectory
    evaluation: CostEval
    k_wind: int
    chain: ChainResult
    best: int
    feasible_count: int
    fallback: bool
    started_at: float
    rolled_out_at: float
    chained_at: float
    held: bool = True
    cleared_segments: int | None = None
    plain_field: bool = False

    def candidate(self, index: int) -> Trajectory:
        """Candidate ``index``'s rollout under wind realisation 0 (the one whose goals are uplinked)."""
        return select_candidate(self.trajectory, index * self.k_wind)


class PlanStep:
    """Sampling, evaluation, chain and fallback of one MPC step (see the module docstring)."""

    def __init__(self, config: MPCConfig, proposal, predictor: Predictor):
        self.config = config
        self.proposal = proposal
        self.predictor = predictor
        self.dtype = predictor.dtype

    def sample(
        self,
        scenario: Scenario,
        state: torch.Tensor | None,
        active: torch.Tensor | None,
        previous: torch.Tensor | None,
        generator: torch.Generator,
        *,
        internal: bool = False,
    ) -> SampledStep:
        """Arguments as :meth:`MPCPlanner.plan`; draws from ``generator``."""
        cfg = self.config
        started = time.perf_counter()
        if state is None:
            state = initial_state(scenario, torch.float64)[0]
        elif not internal:
            state = state_to_internal(torch.as_tensor(state, dtype=torch.float64), scenario.workspace_radius_nm)
        if state.shape != (scenario.n_aircraft, 4):
            raise ConfigError(f"state must be ({scenario.n_aircraft}, 4), got {tuple(state.shape)}")
        if active is None:
            active = torch.ones(scenario.n_aircraft, dtype=torch.bool)
        loop = self.predictor.loops.calm(scenario, self.dtype)
        context = PlanContext(state.to(self.dtype), active, loop.destinations, loop.radii, cfg.horizon,
                              scenario.workspace_radius_nm)
        with torch.inference_mode():
            shape = (scenario.n_aircraft, cfg.horizon, 2)
            if previous is None:  # first step: the nominal plan, straight at the destination at mid range
                shifted = torch.full(shape, 0.5, dtype=self.dtype)
            else:
                shifted = torch.cat((previous[:, 1:], previous[:, -1:]), 1).to(self.dtype)
            if getattr(self.proposal, "needs_anchors", False):  # warm start (if on), then the direct plans
                context.anchors = torch.stack(([shifted] if cfg.warm_start else [])
                                              + [_direct_plan(shape, r, self.dtype) for r in cfg.direct_ranges])
                context.involved = self.involved(scenario, state, active, context.anchors)
            if context.involved is not None and not bool(context.involved.any()):
                # nothing to resolve: no aircraft in a predicted encounter under any anchor, so the
                # candidates are the anchors alone (the warm start and the direct plans)
                sizes = [context.anchors.shape[0]]
            else:  # later rounds only where there is something to resolve
                rounds = min(cfg.search_rounds, cfg.samples) if context.involved is not None else 1
                sizes = [cfg.samples // rounds + (1 if r < cfg.samples % rounds else 0) for r in range(rounds)]
            zs, logs, trajs, evs = [], [], [], []  # per round: (n_r, A, N, 2), (n_r,), rollouts, costs
            k = self.predictor.k_wind

            def evaluate(z: torch.Tensor, log_g: torch.Tensor) -> CostEval:
                traj, ev = self.predictor.evaluate(scenario, state, z, active)
                finite = torch.isfinite(traj.states).flatten(1).all(-1).view(-1, k).all(1)
                if not bool(finite.all()):  # a non-finite candidate is an infeasible candidate
                    inf = torch.full_like(ev.value, math.inf)
                    ev = type(ev)(torch.where(finite, ev.value, inf), ev.feasible & finite,
                                  torch.where(finite, ev.violation, inf))
                zs.append(z), logs.append(log_g), trajs.append(traj), evs.append(ev)
                return ev

            def search_round(r: int, n_r: int, repair: bool = False) -> None:
                proposal, ctx, anchor = self.proposal, context, None
                if r > 0:  # later rounds search around the best candidates so far
                    z_all, ev_all = _cat(zs), _cat_evals(evs)
                    top = _ranking(ev_all.value, ev_all.violation)[: cfg.round_anchors]
                    context.anchors = z_all[top]
                    if repair and cfg.repair.startswith("min-conflict"):
                        conflicting = self.conflicting(scenario, trajs, top[0]) & active
                        if bool(conflicting.any()):  # else (a non-finite rollout): a plain repair round
                            proposal, anchor = _SINGLE_REDRAW, (z_all[top[0]], ev_all.violation[top[0]])
                            ctx = replace(context, anchors=z_all[top[:1]], involved=conflicting)
                z, log_g = proposal.sample(ctx, n_r, generator)
                if r == 0 and context.anchors is not None:  # the anchors themselves are the first candidates
                    m = min(context.anchors.shape[0], n_r)
                    z = torch.cat((context.anchors[:m].to(z), z[m:]), 0)
                    log_g = torch.cat((self.proposal.log_prob(context, z[:m]).to(log_g), log_g[m:]))
                elif r == 0 and cfg.warm_start:
                    z = torch.cat((shifted.unsqueeze(0).to(z), z[1:]), 0)
                    log_g = torch.cat((self.proposal.log_prob(context, shifted.unsqueeze(0).to(z)).to(log_g), log_g[1:]))
                ev = evaluate(z, log_g)
                if anchor is not None and cfg.repair == "min-conflict-merge":  # each aircraft's best redraw at once
                    merged = recombine(anchor[0].to(z), anchor[1], z, ev.violation)
                    if merged is not None:
                        evaluate(merged.unsqueeze(0), log_g[:1])

            for r, n_r in enumerate(sizes):
                search_round(r, n_r)
            if len(sizes) > 1:  # an iterated search that found nothing feasible searches on before it falls back
                for _ in range(cfg.repair_rounds):
                    if any(bool(e.feasible.any()) for e in evs):
                        break
                    before = min(float(e.violation.min()) for e in evs)
                    if cfg.repair_max_violation is not None and before > cfg.repair_max_violation:
                        break  # hopeless (the least violation only falls, so this can stop the first round only)
                    search_round(len(sizes), sizes[-1], repair=True)
                    after = min(float(e.violation.min()) for e in evs)
                    if cfg.repair_min_gain is not None and after >= (1.0 - cfg.repair_min_gain) * before:
                        break  # stalled: the round lowered the least violation by no more than the gain
                if len(evs) > len(sizes) and any(bool(e.feasible.any()) for e in evs):  # a repair found one
                    for _ in range(cfg.repair_polish):  # ordinary rounds around the repaired plan
                        search_round(len(sizes), sizes[-1])
            z, log_g, traj, ev = _cat(zs), _cat(logs), _cat_trajectories(trajs), _cat_evals(evs)
            rolled_out = time.perf_counter()
            chain = annealing_sampler(ev.value, log_g, generator, cfg.annealing, cfg.acceptance, cfg.chain_best)
            feasible_count = int(ev.feasible.sum())
            best = chain.best if cfg.select == "chain" else _ranking(ev.value, ev.violation)[0]
            fallback = feasible_count == 0
            held, cleared = True, None
            if fallback and cfg.clear_segments is not None and cfg.clear_segments < cfg.horizon:
                # no candidate clears the whole horizon: take the least-violating one of those that
                # clear its first segments (they are flown, with the hold; the rest is replanned)
                lead = self.predictor.leading_violation(traj, self.predictor.cost_context(scenario), cfg.clear_segments)
                if bool((lead == 0).any()):
                    best = int(torch.argmin(torch.where(lead == 0, ev.violation, torch.full_like(ev.violation, math.inf))))
                    fallback, cleared = False, cfg.clear_segments
            if fallback and self.predictor.holds_speed(scenario):
                # no cleared plan, so no speed hold: the candidates are re-scored as the aircraft would
                # fly them, braking below the envelope where the field brakes (the paper's vehicle)
                traj, ev = self.predictor.evaluate(scenario, state, z, active, held=False)
                held = False
                if bool(ev.feasible.any()):
                    fallback, best = False, _ranking(ev.value, ev.violation)[0]
                    feasible_count = int(ev.feasible.sum())
            plain_field = False
            if fallback:
                best, lead = self._fallback_choice(scenario, traj, ev)
                if not held and lead > 0 and self.predictor.has_fallback_field(scenario):
                    # in the fallback field the chosen plan loses separation before the next plan:
                    # this step is flown in the plain field, whose avoidance is the stronger
                    traj, ev = self.predictor.evaluate(scenario, state, z, active, held=False, plain_field=True)
                    plain_field = True
                    if bool(ev.feasible.any()):
                        fallback, best = False, _ranking(ev.value, ev.violation)[0]
                        feasible_count = int(ev.feasible.sum())
                    else:
                        best, _ = self._fallback_choice(scenario, traj, ev)
            chained = time.perf_counter()
        return SampledStep(state, active, z, traj, ev, k, chain, best, feasible_count, fallback,
                           started, rolled_out, chained, held, cleared, plain_field)

    def _fallback_choice(self, scenario: Scenario, traj: Trajectory, ev: CostEval) -> tuple[int, float]:
        """The candidate a fallback step flies (:func:`fallback_choice`, or the least-violating one),
        and the intrusion it predicts over the first segment, the part flown before the next plan."""
        ctx = self.predictor.cost_context(scenario)
        lead = self.predictor.leading_separation(traj, ctx, 1)
        performance = getattr(self.predictor.cost, "performance", None)
        if self.config.fallback_tolerance > 0 and performance is not None:
            best = fallback_choice(ev.violation, lead, self.predictor.aggregate(performance(traj, ctx)),
                                   self.config.fallback_tolerance)
        else:
            best = int(torch.argmin(ev.violation))
        return best, float(lead[best])

    def conflicting(self, scenario: Scenario, trajs: list[Trajectory], index: int) -> torch.Tensor:
        """``(A,)`` bool: the aircraft that violate a constraint (lose separation, leave the envelope)
        in candidate ``index`` of the rounds' rollouts ``trajs``, under any wind realisation."""
        k = self.predictor.k_wind
        row = index * k
        for traj in trajs:
            if row < traj.states.shape[0]:
                break
            row -= traj.states.shape[0]
        ctx = self.predictor.cost_context(scenario)
        shares = torch.stack([aircraft_violation(select_candidate(traj, row + w), ctx)[0] for w in range(k)])
        return (shares > 0).any(0)

    def involved(self, scenario: Scenario, state: torch.Tensor, active: torch.Tensor,
                 anchors: torch.Tensor) -> torch.Tensor:
        """``(A,)`` bool: aircraft that, under any of the ``anchors`` ``(M, A, N, 2)``, come within
        ``encounter_distance_nm`` of another flying aircraft or leave the speed envelope."""
        traj = self.predictor.predict(scenario, state, anchors, active)
        pos = traj.positions_nm  # (M*K, A, T, 2)
        flying = traj.active
        d = pairwise_distances(pos[..., 0], pos[..., 1])  # (M, A, A, T)
        both = flying.unsqueeze(2) & flying.unsqueeze(1)
        eye = torch.eye(scenario.n_aircraft, dtype=torch.bool).unsqueeze(-1)
        d = torch.where(both & ~eye, d, torch.full_like(d, math.inf))
        close = (d.amin(-1) < self.config.encounter_distance_nm).any(-1)  # (M, A)
        lo, hi = scenario.speed_limits_kt
        speed = traj.speeds_kt
        outside = (((speed < lo) | (speed > hi)) & flying).any(-1)
        return (close | outside).any(0) & active


def assemble_plan(sampled: SampledStep, refinement=None) -> tuple[Plan, PlanInfo]:
    """The step's :class:`Plan` and :class:`PlanInfo`: the sampled best, or the refiner's
    :class:`~nftorch.planner.refiner.RefinementResult` when refinement ran."""
    values = sampled.evaluation.value.double().cpu().numpy()
    if refinement is None:
        z, chosen, cost = sampled.z[sampled.best], sampled.candidate(sampled.best), float(values[sampled.best])
        index, refined, nonfinite = sampled.best, False, 0
    else:
        z, chosen, cost = refinement.z, refinement.trajectory, refinement.cost
        index, refined, nonfinite = refinement.origin, refinement.refined, refinement.nonfinite_grads
    finished = time.perf_counter()
    info = PlanInfo(
        best_cost=cost,
        best_index=index,
        cost_history=[float(v) for v in values[sampled.chain.states]],
        acceptance_rate=sampled.chain.acceptance_rate,
        feasible_count=sampled.feasible_count,
        fallback=sampled.fallback and not (refined and math.isfinite(cost)),
        rollout_time_s=sampled.rolled_out_at - sampled.started_at,
        chain_time_s=sampled.chained_at - sampled.rolled_out_at,
        plan_time_s=finished - sampled.started_at,
        sampled_cost=float(values[sampled.best]),
        refined=refined,
        refine_time_s=finished - sampled.chained_at,
        nonfinite_grads=nonfinite,
        speed_hold=sampled.held,
        cleared_segments=sampled.cleared_segments,
        plain_field=sampled.plain_field,
    )
    plan = Plan(
        z=z.detach().clone(),
        goals_nm=chosen.goals_nm[0],
        goal_headings_deg=torch.rad2deg(chosen.goals[0, :, :, 2]),
        predicted=chosen,
    )
    return plan, info


def recombine(anchor: torch.Tensor, anchor_violation: torch.Tensor, z: torch.Tensor,
              violation: torch.Tensor) -> torch.Tensor | None:
    """The min-conflict round's merge: ``anchor`` ``(A, N, 2)`` with, for every aircraft, its plan
    from the least-violating of the candidates ``z`` ``(n, A, N, 2)`` (each ``anchor`` with at most
    one aircraft's plan changed) that changed it and violate less than the anchor. None unless at
    least two aircraft improve (one alone is that candidate itself)."""
    changed = (z != anchor).flatten(2).any(-1)  # (n, A)
    better = changed & (violation < anchor_violation).unsqueeze(-1)
    inf = torch.tensor(math.inf, dtype=violation.dtype, device=violation.device)
    v = torch.where(better, violation.unsqueeze(-1), inf)
    row = v.argmin(0)  # (A,)
    take = torch.isfinite(v.amin(0))
    if int(take.sum()) < 2:
        return None
    a = torch.arange(anchor.shape[0], device=anchor.device)
    return torch.where(take[:, None, None], z[row, a], anchor)


#: the min-conflict repair's draw: one involved aircraft's plan redrawn per candidate, nothing else
_SINGLE_REDRAW = LocalProposal(p_involved=0.0, p_other=0.0)


def fallback_choice(violation: torch.Tensor, separation: torch.Tensor, performance: torch.Tensor,
                    tolerance: float) -> int:
    """The candidate a fallback step flies (all arguments ``(B,)``): of those whose total
    ``violation`` is at most ``(1 + tolerance)`` times the least and whose ``separation`` violation
    (the planner passes the intrusion predicted over the first segment, the part flown before the
    next plan) is no more than the least-violating candidate's, the one of lowest ``performance``
    (the first on ties; a non-finite performance never wins). ``tolerance = 0``: the least-violating
    candidate (the first of them), as is the case when no performance is finite."""
    least = int(torch.argmin(violation))
    within = (violation <= violation[least] * (1.0 + tolerance)) & (separation <= separation[least])
    perf = torch.where(within & torch.isfinite(performance), performance, torch.full_like(performance, math.inf))
    return int(torch.argmin(perf)) if bool(torch.isfinite(perf).any()) else least


def _direct_plan(shape: tuple[int, int, int], z_range: float, dtype: torch.dtype) -> torch.Tensor:
    """``(A, N, 2)`` a direct plan: every goal at ``z_range`` of the range domain, on the bearing to
    the destination (with capture, straight through it)."""
    z = torch.full(shape, 0.5, dtype=dtype)
    z[..., 0] = z_range
    return z


def _ranking(value: torch.Tensor, violation: torch.Tensor) -> list[int]:
    """Candidate indices, best first: by cost, ties (and infinities) broken by violation."""
    keys = list(zip(value.double().tolist(), violation.double().tolist()))
    return sorted(range(len(keys)), key=keys.__getitem__)


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    """Per-round tensors joined along the candidate dimension (a single round as it is)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def _cat_evals(evs: list[CostEval]) -> CostEval:
    return evs[0] if len(evs) == 1 else type(evs[0])(*(torch.cat(parts) for parts in zip(*evs)))


def _cat_trajectories(trajs: list[Trajectory]) -> Trajectory:
    """Candidate batches of one horizon joined along the batch dimension (a single batch as it is)."""
    if len(trajs) == 1:
        return trajs[0]
    t = trajs[0]
    return Trajectory(torch.cat([x.states for x in trajs]), torch.cat([x.inputs for x in trajs]),
                      torch.cat([x.active for x in trajs]), torch.cat([x.goals for x in trajs]),
                      t.dt, t.steps_per_segment, t.length_scale_nm)
