"""One MPC step without refinement, in stages over one candidate accumulator.

:meth:`PlanStep.sample` reads top to bottom:

1. :meth:`~PlanStep.start`: the warm start (the previous plan shifted by one segment), and for an
   anchored proposal (``local``) its anchors (the warm start and the direct plans) and the
   aircraft in a predicted encounter under them;
2. :meth:`~PlanStep.search`: ``search.samples`` candidates drawn from the proposal ``g`` in
   ``search.rounds`` rounds, each rolled out in one batch and scored into the step's
   :class:`Candidates`; round 0 around the anchors, every later round around the best so far;
3. :meth:`~PlanStep.escalate`: if nothing is feasible, up to ``search.escalate_rounds`` more search
   rounds of ``search.escalate_size``, until one clears a plan;
   :meth:`~PlanStep.repair`: if still nothing is feasible, up to ``repair.rounds`` more rounds
   (``min-conflict``: each candidate the least-violating one with a single conflicting aircraft's
   plan redrawn);
4. :meth:`~PlanStep.choose`: the annealing chain over the costs (Table 2), and the applied
   candidate, the chain's best or the lowest-cost one;
5. :meth:`~PlanStep.fall_back`: if no candidate is feasible, the step *falls back*: the
   candidates are re-scored as flown without the speed hold, and the step flies the cheapest of
   those within ``fallback.tolerance`` of the least violation (:func:`fallback_choice`);
6. :meth:`~PlanStep.verify`: a cleared plan rolled out in float32 is re-predicted in float64, the
   plant's precision, and replaced by the next feasible candidate if it loses separation there
   (``search.verify``).

The result, a :class:`SampledStep`, goes to the refiner (if refinement is on) and then to
:func:`assemble_plan`, which builds the :class:`Plan` and its :class:`PlanInfo`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Any

import torch

from ..costs import CostEval, aircraft_violation, ranking
from ..modes import Repair, Select
from ..physics.geometry import masked_pairwise_distances
from ..proposals import LocalProposal, PlanContext
from ..rollout import Trajectory
from ..sampler import ChainResult, annealing_sampler
from .config import MPCConfig
from .prediction import NOMINAL_Z, Predictor, StepContext, select_candidate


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
    ``verified``: the applied plan's prediction (and its uplinked goals) is its float64 re-prediction
    (``search.verify``); ``verify_rejected``: cleared candidates set aside before it because their
    float64 re-prediction was infeasible (all of those checked when none passed);
    ``speed_hold``: the plan is flown with the vehicle's speed hold (False on a fallback step of a
    model whose speed envelope is held on cleared plans only: the candidates were re-scored without it, see :class:`PlanStep`,
    and the aircraft fly the law's speed); ``plain_field``: a fallback step flown in the plain field instead of the model's fallback field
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
    plain_field: bool = False
    verified: bool = False
    verify_rejected: int = 0

    def to_dict(self, history: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if not history:
            d.pop("cost_history")
        return d


@dataclass
class SearchStart:
    """Where a step's search starts: ``context``, what the proposal conditions on (its anchors, the
    warm start then the direct plans, and the involved aircraft, for an anchored proposal);
    ``shifted`` ``(A, N, 2)``, the warm start (the previous plan shifted by one segment, at the first
    step the nominal plan); ``sizes``, the candidates of each search round."""

    context: PlanContext
    shifted: torch.Tensor
    sizes: list[int]


class Candidates:
    """The step's candidates so far, in the order drawn (search rounds, then repair rounds):
    ``z`` ``(n, A, N, 2)``, ``log_g`` ``(n,)``, their rollouts (``n * K`` rows, candidate-major)
    and hard costs ``(n,)``; kept per :meth:`add`, each of the four joined on its own first use
    after an :meth:`add` (ranking between rounds joins the costs, not the rollouts)."""

    def __init__(self, k_wind: int):
        self.k_wind = k_wind
        self._parts: list[tuple[torch.Tensor, torch.Tensor, Trajectory, CostEval]] = []
        self._joined: dict[int, Any] = {}

    def __len__(self) -> int:
        return sum(z.shape[0] for z, *_ in self._parts)

    def add(self, z: torch.Tensor, log_g: torch.Tensor, traj: Trajectory, ev: CostEval) -> CostEval:
        self._parts.append((z, log_g, traj, ev))
        self._joined = {}
        return ev

    def _join(self, k: int):
        """Part ``k`` (z, log_g, trajectory, evaluation) of every :meth:`add`, joined."""
        if k not in self._joined:
            self._joined[k] = (_cat, _cat, _cat_trajectories, _cat_evals)[k]([part[k] for part in self._parts])
        return self._joined[k]

    @property
    def z(self) -> torch.Tensor:
        return self._join(0)

    @property
    def log_g(self) -> torch.Tensor:
        return self._join(1)

    @property
    def trajectory(self) -> Trajectory:
        return self._join(2)

    @property
    def evaluation(self) -> CostEval:
        return self._join(3)

    @property
    def rounds(self) -> list[slice]:
        """The candidates each :meth:`add` brought, in order (a search or repair round, or a merge)."""
        out, start = [], 0
        for z, *_ in self._parts:
            out.append(slice(start, start + z.shape[0]))
            start += z.shape[0]
        return out

    @property
    def any_feasible(self) -> bool:
        return any(bool(ev.feasible.any()) for *_, ev in self._parts)

    @property
    def least_violation(self) -> float:
        return min(float(ev.violation.min()) for *_, ev in self._parts)

    def ranking(self) -> list[int]:
        """Candidate indices, best first (:func:`~nftorch.costs.ranking`)."""
        return ranking(self.evaluation)

    def rows(self, index: int) -> list[Trajectory]:
        """Candidate ``index``'s rollouts, one per wind realisation."""
        row = index * self.k_wind
        for *_, traj, _ in self._parts:
            if row < traj.states.shape[0]:
                break
            row -= traj.states.shape[0]
        return [select_candidate(traj, row + w) for w in range(self.k_wind)]


@dataclass
class Choice:
    """The candidate a step applies, and how: ``best``; ``fallback``, no candidate was feasible
    (``best`` is the fallback choice); ``feasible_count``; ``trajectory`` and ``evaluation``, the
    candidates' rollouts and hard costs as the choice was made on them; ``held``, flown with the
    vehicle's speed hold; ``plain_field``, a fallback step flown in the plain field, not the model's
    fallback field (its plan there lost separation within the first segment); ``verified``, the
    chosen candidate's float64 rollout (:meth:`PlanStep.verify`), else None; ``rejected``, the
    cleared candidates its float64 check set aside."""

    best: int
    fallback: bool
    feasible_count: int
    trajectory: Trajectory
    evaluation: CostEval
    held: bool = True
    plain_field: bool = False
    verified: Trajectory | None = None
    rejected: int = 0


@dataclass
class SampledStep:
    """The sampled half of one MPC step.

    context: the :class:`~nftorch.planner.prediction.StepContext` planned from; z: ``(B, A, N, 2)``
    the candidates; trajectory, evaluation: their rollouts (``B * k_wind`` rows, candidate-major)
    and hard costs ``(B,)`` as the step's choice was made on them (re-scored unheld, or in the plain
    field, on a fallback step); chain: the annealing chain over the search's costs; best: the chosen
    candidate; fallback: no candidate was feasible, ``best`` is the fallback choice; held: flown with
    the vehicle's speed hold; plain_field: a fallback step flown in the plain field; verified: the
    chosen candidate's float64 rollout (wind realisation 0) when :meth:`PlanStep.verify`
    checked it, else None; rejected: the cleared candidates that check set aside. ``*_at``:
    ``time.perf_counter()`` marks.
    """

    context: StepContext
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
    plain_field: bool = False
    verified: Trajectory | None = None
    rejected: int = 0

    @property
    def state(self) -> torch.Tensor:
        return self.context.state

    @property
    def active(self) -> torch.Tensor:
        return self.context.active

    def candidate(self, index: int) -> Trajectory:
        """Candidate ``index``'s rollout under wind realisation 0 (the one whose goals are uplinked)."""
        return select_candidate(self.trajectory, index * self.k_wind)


class PlanStep:
    """One MPC step without refinement, in stages (see the module docstring):
    :meth:`start` -> :meth:`search` -> :meth:`escalate` -> :meth:`repair` -> :meth:`choose` -> :meth:`fall_back` ->
    :meth:`verify`."""

    def __init__(self, config: MPCConfig, proposal, predictor: Predictor):
        self.config = config
        self.proposal = proposal
        # the min-conflict repair's draw: the proposal's own single-aircraft kernel if it has one (a
        # learned redraw kernel), else the local proposal's with only the forced redraw
        single = getattr(proposal, "single_redraw", None)
        self.single_redraw = single() if callable(single) else _SINGLE_REDRAW
        self.predictor = predictor
        self.dtype = predictor.dtype

    def sample(self, ctx: StepContext, previous: torch.Tensor | None, generator: torch.Generator) -> SampledStep:
        """The step planned from ``ctx``, warm-started from ``previous`` ``(A, N, 2)`` (or None);
        draws from ``generator``."""
        started = time.perf_counter()
        with torch.inference_mode():
            start = self.start(ctx, previous)
            candidates = Candidates(self.predictor.k_wind)
            self.search(ctx, start, candidates, generator)
            if len(start.sizes) > 1:  # an iterated search that found nothing feasible searches on
                start = self.escalate(ctx, start, candidates, generator)
                self.repair(ctx, start, candidates, generator)
            rolled_out = time.perf_counter()
            chain, choice = self.choose(candidates, generator)
            if choice.fallback:
                choice = self.fall_back(ctx, candidates, choice)
            if not choice.fallback:
                choice = self.verify(ctx, candidates, choice)
            chained = time.perf_counter()
        return SampledStep(ctx, candidates.z, choice.trajectory, choice.evaluation, self.predictor.k_wind, chain,
                           choice.best, choice.feasible_count, choice.fallback, started, rolled_out, chained,
                           choice.held, choice.plain_field, choice.verified, choice.rejected)

    def start(self, ctx: StepContext, previous: torch.Tensor | None) -> SearchStart:
        """The warm start, the proposal's context (with its anchors and involved aircraft, for an
        anchored proposal) and the size of each search round. With an anchored proposal and no
        aircraft in a predicted encounter, the one round is the anchors alone."""
        search = self.config.search
        shape = (ctx.scenario.n_aircraft, self.config.horizon, 2)
        if previous is None:  # first step: the nominal plan, straight at the destination at mid range
            shifted = torch.full(shape, NOMINAL_Z, dtype=self.dtype)
        else:
            shifted = torch.cat((previous[:, 1:], previous[:, -1:]), 1).to(self.dtype)
        context = PlanContext(ctx.state.to(self.dtype), ctx.active, ctx.loop.destinations, ctx.loop.radii,
                              self.config.horizon, ctx.scenario.workspace_radius_nm)
        if getattr(self.proposal, "needs_anchors", False):  # warm start (if on), then the direct plans
            context.anchors = torch.stack(([shifted] if search.warm_start else [])
                                          + [_direct_plan(shape, r, self.dtype) for r in DIRECT_RANGES])
            context.involved = self.involved(ctx, context.anchors)
            if not bool(context.involved.any()):  # nothing to resolve: the anchors alone
                return SearchStart(context, shifted, [context.anchors.shape[0]])
            rounds = min(search.rounds, search.samples)
        else:
            rounds = 1
        n = search.samples
        return SearchStart(context, shifted, [n // rounds + (1 if r < n % rounds else 0) for r in range(rounds)])

    def search(self, ctx: StepContext, start: SearchStart, candidates: Candidates,
               generator: torch.Generator) -> None:
        """The search rounds: round 0 draws around the anchors and its first candidates are the
        anchors themselves (or the warm start); each later round draws around the
        ``search.anchors`` best candidates so far."""
        first = start.context
        for r, n_r in enumerate(start.sizes):
            if r == 0:
                z, log_g = self.proposal.sample(first, n_r, generator)
                if first.anchors is not None:  # the anchors themselves are the first candidates
                    m = min(first.anchors.shape[0], n_r)
                    z = torch.cat((first.anchors[:m].to(z), z[m:]), 0)
                    log_g = torch.cat((self.proposal.log_prob(first, z[:m]).to(log_g), log_g[m:]))
                elif self.config.search.warm_start:
                    warm = start.shifted.unsqueeze(0).to(z)
                    z = torch.cat((warm, z[1:]), 0)
                    log_g = torch.cat((self.proposal.log_prob(first, warm).to(log_g), log_g[1:]))
            else:
                top = candidates.ranking()[: self.config.search.anchors]
                z, log_g = self.proposal.sample(replace(first, anchors=candidates.z[top]), n_r, generator)
            candidates.add(z, log_g, *self.predictor.evaluate(ctx, z))

    def escalate(self, ctx: StepContext, start: SearchStart, candidates: Candidates,
                 generator: torch.Generator) -> SearchStart:
        """A step whose search rounds cleared no plan: up to ``search.escalate_rounds`` more rounds of
        ``search.escalate_size``, each drawn around the ``search.anchors`` best candidates so far as the
        later search rounds are, stopping at the first that clears a plan. Returns ``start`` with the
        rounds drawn added to its sizes (so the repair's rounds take their size)."""
        search = self.config.search
        drawn = []
        for _ in range(search.escalate_rounds):
            if candidates.any_feasible:
                break
            top = candidates.ranking()[: search.anchors]
            z, log_g = self.proposal.sample(replace(start.context, anchors=candidates.z[top]), search.escalate_size,
                                            generator)
            candidates.add(z, log_g, *self.predictor.evaluate(ctx, z))
            drawn.append(search.escalate_size)
        return replace(start, sizes=start.sizes + drawn) if drawn else start

    def repair(self, ctx: StepContext, start: SearchStart, candidates: Candidates,
               generator: torch.Generator) -> None:
        """Up to ``repair.rounds`` more rounds of the last search round's size while no candidate is
        feasible, unless the least violation exceeds ``repair.max_violation`` (:class:`RepairConfig`)."""
        cfg = self.config.repair
        min_conflict = cfg.mode in (Repair.MIN_CONFLICT, Repair.MIN_CONFLICT_MERGE)
        for _ in range(cfg.rounds):
            if candidates.any_feasible:
                break
            if cfg.max_violation is not None and candidates.least_violation > cfg.max_violation:
                break  # hopeless (the least violation only falls, so this can stop the first round only)
            top = candidates.ranking()[: self.config.search.anchors]
            z_all, violation = candidates.z, candidates.evaluation.violation
            proposal, context, anchor = self.proposal, replace(start.context, anchors=z_all[top]), None
            if min_conflict:
                conflicting = self.conflicting(ctx, candidates, top[0]) & ctx.active
                if bool(conflicting.any()):  # else (a non-finite rollout): a plain repair round
                    proposal, anchor = self.single_redraw, (z_all[top[0]], violation[top[0]])
                    context = replace(context, anchors=z_all[top[:1]], involved=conflicting)
            z, log_g = proposal.sample(context, start.sizes[-1], generator)
            ev = candidates.add(z, log_g, *self.predictor.evaluate(ctx, z))
            if anchor is not None and cfg.mode == Repair.MIN_CONFLICT_MERGE:  # each aircraft's best redraw at once
                merged = recombine(anchor[0].to(z), anchor[1], z, ev.violation)
                if merged is not None:
                    candidates.add(merged.unsqueeze(0), log_g[:1], *self.predictor.evaluate(ctx, merged.unsqueeze(0)))

    def choose(self, candidates: Candidates, generator: torch.Generator) -> tuple[ChainResult, Choice]:
        """The annealing chain over the candidates' costs (Table 2) and the applied candidate: the
        chain's best, or the lowest-cost candidate (``search.select``)."""
        search = self.config.search
        ev = candidates.evaluation
        chain = annealing_sampler(ev.value, candidates.log_g, generator, search.annealing, search.acceptance,
                                  search.chain_best)
        feasible = int(ev.feasible.sum())
        best = chain.best if search.select == Select.CHAIN else candidates.ranking()[0]
        return chain, Choice(best, feasible == 0, feasible, candidates.trajectory, ev)

    def fall_back(self, ctx: StepContext, candidates: Candidates, choice: Choice) -> Choice:
        """A step with no cleared plan. Without a cleared plan there is no speed hold, so the
        candidates are re-scored as the aircraft would fly them (braking below the envelope where
        the field brakes); if one is feasible so, it is flown. Else the step flies
        :meth:`fallback_choice`, in the plain field instead of the model's fallback field when that
        choice is predicted to lose separation within the first segment."""
        z = candidates.z
        held, traj, ev = True, choice.trajectory, choice.evaluation
        if self.predictor.holds_speed(ctx):
            traj, ev = self.predictor.evaluate(ctx, z, held=False)
            held = False
            if bool(ev.feasible.any()):
                return Choice(ranking(ev)[0], False, int(ev.feasible.sum()), traj, ev, held=False)
        best, lead = self.fallback_choice(ctx, traj, ev)
        if held or lead <= 0 or not self.predictor.has_fallback_field(ctx):
            return Choice(best, True, choice.feasible_count, traj, ev, held=held)
        traj, ev = self.predictor.evaluate(ctx, z, held=False, plain_field=True)
        if bool(ev.feasible.any()):
            return Choice(ranking(ev)[0], False, int(ev.feasible.sum()), traj, ev, held=False, plain_field=True)
        best, _ = self.fallback_choice(ctx, traj, ev)
        return Choice(best, True, choice.feasible_count, traj, ev, held=False, plain_field=True)

    def verify(self, ctx: StepContext, candidates: Candidates, choice: Choice) -> Choice:
        """A cleared step's plan checked in float64, the precision the plant flies it in
        (``search.verify``; nothing to do when candidates are rolled out in float64 or refinement is
        on). With the on-board backup in the loop, a float32 prediction and the float64 flight of the
        same plan can part by nm within one segment (the backup's conflict test switches an aircraft
        between its law's and its escape's commands on rounding), so a plan cleared in float32 may be
        flown through a loss of separation. The chosen candidate is rolled out again in float64, as
        the step flies it (held or not, in its field); if that prediction loses separation or leaves
        the envelope, the next cleared candidates (best first, a search round's size at a time, at
        most ``search.verify`` in all) are checked, and the step applies the first feasible one in
        float64; if none is, the first whose float64 prediction keeps separation over the first
        segment (the part flown before the next plan); if none does, the choice as it was. The
        applied candidate's float64 rollout is its prediction and gives the uplinked goals, so the
        first segment is flown as checked."""
        limit = self.config.search.verify
        if limit == 0 or self.dtype == torch.float64 or self.config.refine.steps > 0:
            return choice
        feasible = choice.evaluation.feasible
        order = [choice.best] + [i for i in ranking(choice.evaluation) if i != choice.best and bool(feasible[i])]
        order = order[:limit]
        k = self.predictor.k_wind
        first_segment = None  # (index, rows) of the first candidate clear over the first segment
        checked = 0
        size = -(-self.config.search.samples // self.config.search.rounds)  # a search round's size
        # the choice alone (it usually passes), then the others best first, a search round's size at once
        batches = [order[:1]] + [order[i : i + size] for i in range(1, len(order), size)]
        for batch in batches:
            traj, ev = self.predictor.evaluate(ctx, candidates.z[batch], held=choice.held,
                                               plain_field=choice.plain_field, dtype=torch.float64)
            lead = self.predictor.leading_separation(traj, ctx.costs, 1)
            for r, index in enumerate(batch):
                if bool(ev.feasible[r]):
                    return replace(choice, best=index, verified=_rows(traj, r, k), rejected=checked)
                checked += 1
                if first_segment is None and float(lead[r]) <= 0:
                    first_segment = (index, _rows(traj, r, k))
        if first_segment is not None:
            return replace(choice, best=first_segment[0], verified=first_segment[1], rejected=checked)
        return replace(choice, rejected=checked)

    def fallback_choice(self, ctx: StepContext, traj: Trajectory, ev: CostEval) -> tuple[int, float]:
        """The candidate a fallback step flies (:func:`fallback_choice`, or the least-violating one),
        and the intrusion it predicts over the first segment, the part flown before the next plan."""
        lead = self.predictor.leading_separation(traj, ctx.costs, 1)
        performance = getattr(self.predictor.cost, "performance", None)
        tolerance = self.config.fallback.tolerance
        if tolerance > 0 and performance is not None:
            best = fallback_choice(ev.violation, lead, self.predictor.cost_over_winds(performance(traj, ctx.costs)),
                                   tolerance)
        else:
            best = int(torch.argmin(ev.violation))
        return best, float(lead[best])

    def conflicting(self, ctx: StepContext, candidates: Candidates, index: int) -> torch.Tensor:
        """``(A,)`` bool: the aircraft that violate a constraint (lose separation, leave the envelope)
        in candidate ``index``, under any wind realisation."""
        shares = torch.stack([aircraft_violation(row, ctx.costs)[0] for row in candidates.rows(index)])
        return (shares > 0).any(0)

    def involved(self, ctx: StepContext, anchors: torch.Tensor) -> torch.Tensor:
        """``(A,)`` bool: aircraft that, under any of the ``anchors`` ``(M, A, N, 2)``, come within
        ``search.encounter_nm`` of another flying aircraft or leave the speed envelope."""
        traj = self.predictor.predict(ctx, anchors)
        pos = traj.positions_nm  # (M*K, A, T, 2)
        flying = traj.active
        d = masked_pairwise_distances(pos[..., 0], pos[..., 1], flying)  # (M*K, A, A, T)
        close = (d.amin(-1) < self.config.search.encounter_nm).any(-1)  # (M, A)
        lo, hi = ctx.scenario.speed_limits_kt
        speed = traj.speeds_kt
        outside = (((speed < lo) | (speed > hi)) & flying).any(-1)
        return (close | outside).any(0) & ctx.active


def assemble_plan(sampled: SampledStep, refinement=None) -> tuple[Plan, PlanInfo]:
    """The step's :class:`Plan` and :class:`PlanInfo`: the sampled best, or the refiner's
    :class:`~nftorch.planner.refiner.RefinementResult` when refinement ran."""
    values = sampled.evaluation.value.double().cpu().numpy()
    if refinement is None:
        chosen = sampled.candidate(sampled.best) if sampled.verified is None else sampled.verified
        z, cost = sampled.z[sampled.best], float(values[sampled.best])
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
        plain_field=sampled.plain_field,
        verified=sampled.verified is not None and refinement is None,
        verify_rejected=sampled.rejected,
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


#: the direct plans an anchored proposal starts from besides the warm start: straight at the
#: destination with every goal at these fractions of the range domain (different speeds on the
#: direct route; with capture, straight through the destination)
DIRECT_RANGES = (1.0, 0.85, 0.7)


def _direct_plan(shape: tuple[int, int, int], z_range: float, dtype: torch.dtype) -> torch.Tensor:
    """``(A, N, 2)`` a direct plan: every goal at ``z_range`` of the range domain, on the bearing to
    the destination (with capture, straight through it)."""
    z = torch.full(shape, 0.5, dtype=dtype)
    z[..., 0] = z_range
    return z


def _rows(traj: Trajectory, candidate: int, k_wind: int) -> Trajectory:
    """Candidate ``candidate``'s realisation 0 of ``traj`` (``k_wind`` rows a candidate) as a
    one-candidate trajectory: the one whose goals are uplinked."""
    return select_candidate(traj, candidate * k_wind)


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
