"""The ground MPC of Tables 1-2: plan intermediate goals every T minutes, apply the first segment.

    planner = MPCPlanner(MPCConfig(cost="distance", samples=300, seed=0))
    result = planner.run(resolve_scenario("paper3"))          # RunResult
    plan, info = planner.plan(scenario, state_nm_kt)          # one MPC step

One MPC step (:meth:`MPCPlanner.plan`): draw ``samples`` goal sequences ``Theta`` from the proposal
``g`` (candidate 0 is the previous plan shifted by one segment when ``warm_start`` is on), roll all
of them out in one batch over the horizon ``N T``, score them with the cost, run the annealing chain
over the scores and return the best chain state. :meth:`MPCPlanner.run` applies the first segment
of each plan to the aircraft (re-simulated in float64 from the true state), until every aircraft
is within ``Delta`` of its destination or ``max_minutes`` have passed.

Arrived aircraft leave the sector: they are frozen and removed from everyone's field, their rows in
``trajectory.csv`` end, and their cost terms are 0. If no candidate of a step is feasible, the step
*falls back* to the candidate with the smallest constraint violation (flagged in ``PlanInfo`` and
counted in ``RunResult.fallback_steps``), never a crash. If a non-finite value ever appears in
the executed closed loop, :meth:`MPCPlanner.run` raises :class:`~nftorch.errors.NumericalError`
naming the MPC step, the aircraft and the quantity, with the run so far (``complete=False``) as its
``partial`` attribute.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Sequence

import torch

from .costs import CostContext, make_cost
from .errors import ConfigError, NumericalError
from .faults import Fault, GroundLink, parse_fault
from .goals import GoalDomain, ParamGoals
from .metrics import Metrics, compute_metrics
from .proposals import PlanContext, make_proposal
from .refine import RefineConfig, refine, soft_cost
from .rollout import ClosedLoop, Trajectory, check_finite, rollout
from .sampler import AnnealingSchedule, annealing_sampler
from .scenario import Scenario
from .simulation import ModelConfig, build_closed_loop, concat_trajectories, initial_state
from .units import bank_limited_turn_rate, state_to_internal
from .wind import WindConfig, WindField

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


@dataclass(frozen=True)
class MPCConfig:
    """Planner settings.

    Attributes:
        sampling_time_min: ``T``, minutes between plans (each horizon segment lasts T).
        horizon: ``N``, segments per plan.
        samples: proposals per MPC step (``maxsteps`` of Table 2).
        cost: registered cost name (``feasibility`` (12), ``distance`` (13), ``straightness`` (14),
            ``straightness-reg``).
        proposal: registered proposal name (``uniform``) or a proposal object.
        acceptance: ``correct`` or ``printed`` Metropolis-Hastings ratio (see sampler).
        annealing: the schedule of the exponent ``J``.
        warm_start: candidate 0 of each step is the previous best plan shifted by one segment (at
            the first step, the nominal plan: every goal at mid range on the bearing to the
            destination).
        domain: the compact goal domain.
        turn_rate_limit_bank_deg: if set, a bank-limited turn-rate constraint (omega <= g tan(phi)/V
            at the nominal 454 kt) makes candidates that exceed it infeasible.
        max_minutes: time cap of :meth:`MPCPlanner.run`.
        seed: seed of the planner's own ``torch.Generator``.
        dtype: ``float32`` or ``float64`` for the candidate rollouts (execution is float64).
        model: the on-board closed loop (field, law, gains, dt, Delta).
        refine: gradient refinement of the best sampled plans (off with ``steps = 0``).
        wind_model: the wind statistics the planner assumes (None: calm air, today's planner).
        wind_samples: ``K`` wind realisations every candidate is evaluated under, in one batch
            (the sampler's expected-value mode); fixed per planner (seeded from ``seed``).
        wind_quantile: None to minimise the expected cost over the ``K`` realisations, or a
            quantile in (0, 1] of it (1 = worst case).
        select: ``"chain"`` applies the lowest-cost state of the chain (Table 2); ``"candidate"``
            the lowest-cost proposal of the step. Identical for a uniform ``g``; with a learned
            ``g`` the chain may reject the best proposal.
        encounter_distance_nm: for proposals that perturb only the aircraft in an encounter
            (``"local"``): an aircraft is involved when, under the warm start or the direct plan,
            it comes this close to another flying aircraft (or leaves the speed envelope).
        direct_ranges: the direct plans such a proposal starts from besides the warm start: straight
            at the destination with every goal at these points ``z_range`` of the range domain
            (different speeds on the direct route).
    """

    sampling_time_min: float = 3.0
    horizon: int = 6
    samples: int = 300
    cost: str = "detour"
    proposal: Any = "local"
    acceptance: str = "correct"
    annealing: AnnealingSchedule = field(default_factory=AnnealingSchedule)
    warm_start: bool = True
    domain: GoalDomain = field(default_factory=GoalDomain)
    turn_rate_limit_bank_deg: float | None = None
    max_minutes: float = 240.0
    seed: int = 0
    dtype: str = "float32"
    model: ModelConfig = field(default_factory=ModelConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    wind_model: WindConfig | None = None
    wind_samples: int = 1
    wind_quantile: float | None = None
    select: str = "candidate"
    encounter_distance_nm: float = 40.0
    direct_ranges: tuple[float, ...] = (1.0, 0.85, 0.7)

    def __post_init__(self) -> None:
        def positive(name, kind=(int, float)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, kind) or not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive {'integer' if kind is int else 'number'}, got {v!r}")

        positive("sampling_time_min")
        positive("horizon", int)
        positive("samples", int)
        positive("max_minutes")
        positive("encounter_distance_nm")
        if not self.direct_ranges or not all(isinstance(r, (int, float)) and 0 <= r <= 1 for r in self.direct_ranges):
            raise ConfigError(f"direct_ranges must be a non-empty tuple of numbers in [0, 1], got {self.direct_ranges!r}")
        if self.horizon > 50:
            raise ConfigError(f"horizon must be at most 50 segments, got {self.horizon}")
        if self.samples > 1_000_000:
            raise ConfigError(f"samples must be at most 1e6, got {self.samples}")
        steps = self.sampling_time_min / self.model.dt_min
        if abs(steps - round(steps)) > 1e-9:
            raise ConfigError(
                f"sampling_time_min={self.sampling_time_min} must be a multiple of dt_min={self.model.dt_min}"
            )
        make_cost(self.cost)
        if self.select not in ("chain", "candidate"):
            raise ConfigError(f"select must be 'chain' or 'candidate', got {self.select!r}")
        if self.acceptance not in ("correct", "printed"):
            raise ConfigError(f"acceptance must be 'correct' or 'printed', got {self.acceptance!r}")
        if self.dtype not in _DTYPES:
            raise ConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {self.dtype!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if isinstance(self.wind_samples, bool) or not isinstance(self.wind_samples, int) or not 1 <= self.wind_samples <= 256:
            raise ConfigError(f"wind_samples must be an integer in [1, 256], got {self.wind_samples!r}")
        if self.wind_quantile is not None and not (0 < self.wind_quantile <= 1):
            raise ConfigError(f"wind_quantile must be in (0, 1] or None, got {self.wind_quantile!r}")
        if self.turn_rate_limit_bank_deg is not None and not (0 < self.turn_rate_limit_bank_deg < 80):
            raise ConfigError(f"turn_rate_limit_bank_deg must be in (0, 80), got {self.turn_rate_limit_bank_deg!r}")

    @classmethod
    def paper(cls, **overrides) -> "MPCConfig":
        """The paper's planner (``--preset paper``): cost (13), the uniform proposal ``g`` and
        Table 2's chain, the goal domain without the extend rule, and :meth:`ModelConfig.paper`."""
        base = cls(cost="distance", proposal="uniform", select="chain", domain=GoalDomain(extend=False),
                   model=ModelConfig.paper())
        try:
            return replace(base, **overrides)
        except TypeError as exc:
            raise ConfigError(f"unknown planner option: {exc}") from None

    @property
    def steps_per_segment(self) -> int:
        return round(self.sampling_time_min / self.model.dt_min)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(replace(self, proposal="uniform"))
        if isinstance(self.proposal, (str, os.PathLike)):
            d["proposal"] = os.fspath(self.proposal)
        else:
            d["proposal"] = getattr(self.proposal, "name", "custom")
        return d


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
    gradient entries refinement found NaN or infinite and zeroed (it warns when there are any)."""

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

    def to_dict(self, history: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if not history:
            d.pop("cost_history")
        return d


@dataclass
class RunResult:
    """A closed-loop MPC run."""

    scenario: Scenario
    config: MPCConfig
    trajectory: Trajectory
    metrics: Metrics
    applied_goals_nm: torch.Tensor  # (A, steps, 3) [x_nm, y_nm, theta_d rad] applied each MPC step
    plan_infos: list[PlanInfo]
    plan_time_s: float
    complete: bool = True
    applied_z: torch.Tensor | None = None  # (steps, A, N, 2) the chosen plan's z at every MPC step
    faults: dict | None = None  # fault specs and per-step uplink events (nftorch.faults)
    error: str | None = None  # why the run stopped early (a NumericalError), if it did
    wind: dict | None = None  # the plant's wind (config and seed), if any

    def step_states(self) -> torch.Tensor:
        """``(steps, A, 4)`` internal states the MPC planned from at each step."""
        idx = torch.arange(self.mpc_steps) * self.config.steps_per_segment
        return self.trajectory.states[0, :, idx].transpose(0, 1)

    def step_active(self) -> torch.Tensor:
        """``(steps, A)`` which aircraft were flying at each MPC step."""
        idx = torch.arange(self.mpc_steps) * self.config.steps_per_segment
        return self.trajectory.active[0, :, idx].transpose(0, 1)

    @property
    def mpc_steps(self) -> int:
        return len(self.plan_infos)

    @property
    def fallback_steps(self) -> list[int]:
        return [k for k, info in enumerate(self.plan_infos) if info.fallback]

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario.to_dict(),
            "mode": "mpc",
            "complete": self.complete,
            **({"error": self.error} if self.error else {}),
            "planner": self.config.to_dict(),
            "mpc_steps": self.mpc_steps,
            "plan_time_s": self.plan_time_s,
            "fallback_steps": self.fallback_steps,
            "metrics": self.metrics.to_dict(),
            "steps": [info.to_dict() for info in self.plan_infos],
            **({"faults": self.faults} if self.faults is not None else {}),
            **({"wind": self.wind} if self.wind is not None else {}),
        }


class MPCPlanner:
    """The ground MPC with the randomized optimiser of Table 2 (see the module docstring)."""

    def __init__(self, config: MPCConfig | None = None, *, generator: torch.Generator | None = None, **overrides):
        config = config or MPCConfig()
        if overrides:
            try:
                config = replace(config, **overrides)
            except TypeError as exc:
                raise ConfigError(f"unknown planner option: {exc}") from None
        self.config = config
        self.proposal = make_proposal(config.proposal)
        if getattr(self.proposal, "needs_anchors", False) and config.select == "chain":
            raise ConfigError(f"proposal {getattr(self.proposal, 'name', 'custom')!r} has no density for Table 2's "
                              "chain: use select='candidate'")
        self.cost = make_cost(config.cost)
        self.generator = generator or torch.Generator(device="cpu").manual_seed(config.seed)
        self.dtype = _DTYPES[config.dtype]
        self._loops: dict[tuple[Scenario, torch.dtype], ClosedLoop] = {}

    # -- helpers -------------------------------------------------------------------------------
    def _loop(self, scenario: Scenario, dtype: torch.dtype) -> ClosedLoop:
        # keyed on the (frozen, hashable) scenario itself: an id() could be reused after the object is
        # freed; only the most recent few scenarios are kept
        key = (scenario, dtype)
        if key not in self._loops:
            if len(self._loops) >= 8:
                self._loops.pop(next(iter(self._loops)))
            loop = build_closed_loop(scenario, self.config.model, dtype)
            self._loops[key] = loop
        return self._loops[key]

    def _prediction_loop(self, scenario: Scenario) -> ClosedLoop:
        """The loop candidates are rolled out in: the planner's wind model, if any."""
        loop = self._loop(scenario, self.dtype)
        cfg = self.config
        if cfg.wind_model is None or cfg.wind_model.calm:
            return loop
        key = ("wind", scenario)
        if key not in self._loops:
            wind = WindField(cfg.wind_model, scenario.workspace_radius_nm, cfg.wind_samples, seed=cfg.seed + 7919,
                             dtype=self.dtype)
            self._loops[key] = replace(loop, wind=wind)
        return self._loops[key]

    @property
    def _k_wind(self) -> int:
        cfg = self.config
        return 1 if cfg.wind_model is None or cfg.wind_model.calm else cfg.wind_samples

    def _aggregate(self, values: torch.Tensor) -> torch.Tensor:
        """``(B * K,)`` per-realisation values -> ``(B,)`` expected value (or quantile) over ``K``."""
        k = self._k_wind
        if k == 1:
            return values
        v = values.view(-1, k)
        if self.config.wind_quantile is None:
            return v.mean(1)
        return torch.quantile(v, self.config.wind_quantile, dim=1, interpolation="higher")  # no inf - inf

    def _cost_context(self, scenario: Scenario) -> CostContext:
        limit = None
        if self.config.turn_rate_limit_bank_deg is not None:
            limit = bank_limited_turn_rate(self.config.turn_rate_limit_bank_deg, 454.0)
        dest = scenario.destinations(dtype=self.dtype)[:, :2]
        return CostContext(dest, scenario.radii(dtype=self.dtype),
                           scenario.speed_limits_kt, turn_rate_limit=limit)

    def predict(self, scenario: Scenario, state: torch.Tensor, z: torch.Tensor, active: torch.Tensor | None = None) -> Trajectory:
        """Roll out candidates ``z`` ``(B, A, N, 2)`` from internal ``state`` ``(A, 4)`` over the horizon."""
        loop = self._prediction_loop(scenario)
        cfg = self.config
        k = self._k_wind
        z = z.to(self.dtype) if k == 1 else z.to(self.dtype).repeat_interleave(k, 0)  # candidate-major
        x0 = state.to(self.dtype).unsqueeze(0).expand(z.shape[0], -1, -1)
        act = None if active is None else active.unsqueeze(0).expand(z.shape[0], -1)
        return rollout(loop, x0, ParamGoals(z, loop, cfg.domain), cfg.horizon, cfg.steps_per_segment, act)

    def evaluate(self, scenario: Scenario, state: torch.Tensor, z: torch.Tensor, active: torch.Tensor | None = None):
        """Candidates' trajectories (``B * K`` with ``K`` wind realisations, candidate-major) and
        hard costs aggregated over the realisations: ``(Trajectory, CostEval (B,))``."""
        traj = self.predict(scenario, state, z, active)
        return traj, self._hard_cost(traj, self._cost_context(scenario))

    def _hard_cost(self, traj: Trajectory, ctx: CostContext):
        """The hard cost of predicted trajectories, aggregated over the wind realisations."""
        ev = self.cost(traj, ctx)
        if self._k_wind > 1:
            k = self._k_wind
            ev = type(ev)(self._aggregate(ev.value), ev.feasible.view(-1, k).all(1), ev.violation.view(-1, k).mean(1))
        return ev

    def _refine(self, scenario, state, active, z, traj, ev, best):
        """Safeguarded refinement of the ``top_k`` best candidates; returns (z, traj, value, refined,
        index of the sampled candidate the returned plan starts from, zeroed non-finite gradients)."""
        cfg = self.config.refine
        ctx = self._cost_context(scenario)
        order = _ranking(ev.value, ev.violation)
        top = order[: min(cfg.top_k, len(order))]
        n = len(top)
        # the best iterate of each candidate under the hard cost (strictly better than its start)
        best_z = z[top].detach().clone()
        best_value, best_violation = ev.value[top].clone(), ev.violation[top].clone()
        improved = torch.zeros(n, dtype=torch.bool)

        def objective(zz):
            traj_ = self.predict(scenario, state, zz, active)
            with torch.no_grad():
                hard = self._hard_cost(traj_, ctx)
                better = (hard.value < best_value) | ((hard.value == best_value) & (hard.violation < best_violation))
                best_z[better] = zz.detach()[better]
                best_value[better], best_violation[better] = hard.value[better], hard.violation[better]
                improved.logical_or_(better)
            return self._aggregate(soft_cost(self.config.cost, traj_, ctx, cfg.temps))

        result = refine(z[top], objective, cfg)
        refined_z, bad = result.z, result.nonfinite_grads
        # candidates: the last iterates, then the best earlier iterates that improved on their start
        cand = torch.cat([refined_z, best_z[improved]])
        origin = list(range(n)) + improved.nonzero().flatten().tolist()
        with torch.no_grad():
            r_traj, r_ev = self.evaluate(scenario, state, cand, active)
        # each refined plan replaces its sampled origin only if it is not worse under the hard cost
        keep = [k for k in range(len(origin)) if _not_worse(r_ev, k, ev, int(top[origin[k]]))]
        if keep:
            k = min(keep, key=lambda i: (float(r_ev.value[i]), float(r_ev.violation[i])))
            if _not_worse(r_ev, k, ev, best):
                return cand[k], _select(r_traj, k * self._k_wind), float(r_ev.value[k]), True, int(top[origin[k]]), bad
        return z[best], _select(traj, best * self._k_wind), float(ev.value[best]), False, best, bad

    def _involved(self, scenario: Scenario, state: torch.Tensor, active: torch.Tensor,
                  anchors: torch.Tensor) -> torch.Tensor:
        """``(A,)`` bool: aircraft that, under any of the ``anchors`` ``(M, A, N, 2)``, come within
        ``encounter_distance_nm`` of another flying aircraft or leave the speed envelope."""
        traj = self.predict(scenario, state, anchors, active)
        pos = traj.positions_nm  # (M*K, A, T, 2)
        flying = traj.active
        d = torch.linalg.vector_norm(pos.unsqueeze(2) - pos.unsqueeze(1), dim=-1)  # (M, A, A, T)
        both = flying.unsqueeze(2) & flying.unsqueeze(1)
        eye = torch.eye(scenario.n_aircraft, dtype=torch.bool).unsqueeze(-1)
        d = torch.where(both & ~eye, d, torch.full_like(d, math.inf))
        close = (d.amin(-1) < self.config.encounter_distance_nm).any(-1)  # (M, A)
        lo, hi = scenario.speed_limits_kt
        speed = traj.speeds_kt
        outside = (((speed < lo) | (speed > hi)) & flying).any(-1)
        return (close | outside).any(0) & active

    # -- one MPC step --------------------------------------------------------------------------
    def plan(
        self,
        scenario: Scenario,
        state: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
        previous: torch.Tensor | None = None,
        *,
        internal: bool = False,
    ) -> tuple[Plan, PlanInfo]:
        """Plan one MPC step.

        Args:
            scenario: the scenario (destinations, radii, envelope, workspace).
            state: ``(A, 4)`` current states ``[x_nm, y_nm, heading_rad, speed_kt]`` (or internal
                units with ``internal=True``); default the scenario's initial state.
            active: ``(A,)`` bool, aircraft still flying (default all).
            previous: ``(A, N, 2)`` previous plan's ``z`` for the warm start.
        """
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
        loop = self._loop(scenario, self.dtype)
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
                context.involved = self._involved(scenario, state, active, context.anchors)
            z, log_g = self.proposal.sample(context, cfg.samples, self.generator)
            if context.anchors is not None:  # the anchors themselves are the first candidates
                m = min(context.anchors.shape[0], cfg.samples)
                z = torch.cat((context.anchors[:m].to(z), z[m:]), 0)
                log_g = torch.cat((self.proposal.log_prob(context, z[:m]).to(log_g), log_g[m:]))
            elif cfg.warm_start:
                z = torch.cat((shifted.unsqueeze(0).to(z), z[1:]), 0)
                log_g = torch.cat((self.proposal.log_prob(context, shifted.unsqueeze(0).to(z)).to(log_g), log_g[1:]))
            traj, ev = self.evaluate(scenario, state, z, active)
            finite = torch.isfinite(traj.states).flatten(1).all(-1).view(-1, self._k_wind).all(1)
            if not bool(finite.all()):  # a non-finite candidate is an infeasible candidate
                inf = torch.full_like(ev.value, math.inf)
                ev = type(ev)(torch.where(finite, ev.value, inf), ev.feasible & finite,
                              torch.where(finite, ev.violation, inf))
            t_roll = time.perf_counter()
            chain = annealing_sampler(ev.value, log_g, self.generator, cfg.annealing, cfg.acceptance)
            feasible_count = int(ev.feasible.sum())
            best = chain.best if cfg.select == "chain" else _ranking(ev.value, ev.violation)[0]
            fallback = feasible_count == 0
            if fallback:
                best = int(torch.argmin(ev.violation))
            t_chain = time.perf_counter()
        values = ev.value.double().cpu().numpy()
        sampled = best
        nonfinite = 0
        if cfg.refine.steps > 0:
            chosen_z, chosen, best_cost, refined, best, nonfinite = self._refine(scenario, state, active, z, traj, ev,
                                                                                best)
        else:
            # realisation 0 of the chosen candidate gives the uplinked (absolute) goals
            chosen_z, chosen, best_cost, refined = z[best], _select(traj, best * self._k_wind), float(values[best]), False
        t_refine = time.perf_counter()
        info = PlanInfo(
            best_cost=best_cost,
            best_index=best,
            cost_history=[float(v) for v in values[chain.states]],
            acceptance_rate=chain.acceptance_rate,
            feasible_count=feasible_count,
            fallback=fallback and not (refined and math.isfinite(best_cost)),
            rollout_time_s=t_roll - started,
            chain_time_s=t_chain - t_roll,
            plan_time_s=t_refine - started,
            sampled_cost=float(values[sampled]),
            refined=refined,
            refine_time_s=t_refine - t_chain,
            nonfinite_grads=nonfinite,
        )
        plan = Plan(
            z=chosen_z.detach().clone(),
            goals_nm=chosen.goals_nm[0],
            goal_headings_deg=torch.rad2deg(chosen.goals[0, :, :, 2]),
            predicted=chosen,
        )
        return plan, info

    # -- the closed loop of Table 2 --------------------------------------------------------------
    def run(
        self,
        scenario: Scenario,
        progress: bool = False,
        faults: Sequence[Fault | str] = (),
        fault_seed: int = 0,
        wind: WindConfig | None = None,
        wind_seed: int = 0,
    ) -> RunResult:
        """Run the MPC closed loop on ``scenario`` (see the module docstring).

        Args:
            faults: ground-link / surveillance faults (:mod:`nftorch.faults`), as ``Fault`` objects
                or spec strings such as ``"link-loss:6-15"``.
            fault_seed: seed of the surveillance-noise generator (separate from the planner's).
            wind: the true wind the aircraft fly in (one realisation, seeded by ``wind_seed``);
                the planner only knows ``config.wind_model``.
        """
        cfg = self.config
        started = time.perf_counter()
        faults = tuple(parse_fault(f) if isinstance(f, str) else f for f in faults)
        link = GroundLink(faults, scenario.ids, cfg.horizon)
        noise_gen = torch.Generator().manual_seed(fault_seed)
        plant = self._loop(scenario, torch.float64)
        if wind is not None and not wind.calm:
            plant = replace(plant, wind=WindField(wind, scenario.workspace_radius_nm, 1, seed=wind_seed))
        state = initial_state(scenario, torch.float64)[0]
        active = torch.ones(scenario.n_aircraft, dtype=torch.bool)
        max_steps = math.ceil(cfg.max_minutes / cfg.sampling_time_min)
        parts: list[Trajectory] = []
        infos: list[PlanInfo] = []
        zs: list[torch.Tensor] = []
        previous = None
        complete = True
        numerical: NumericalError | None = None
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=max_steps, desc=f"MPC {scenario.name}", unit="step", leave=False)
        try:
            for step in range(max_steps):
                if not active.any():
                    break
                t_min = step * cfg.sampling_time_min
                surveyed = link.perceive(state, t_min, scenario.workspace_radius_nm, noise_gen) if faults else state
                plan, info = self.plan(scenario, surveyed, active, previous, internal=True)
                previous = plan.z
                goals_now = link.deliver(step, t_min, plan.predicted.goals[0].to(torch.float64), plant.destinations)
                with torch.inference_mode():
                    part = rollout(plant, state.unsqueeze(0), goals_now[None, :, None, :], 1,
                                   cfg.steps_per_segment, active.unsqueeze(0))
                try:
                    check_finite(part, scenario.ids, where=f"MPC step {step}", start_time_min=t_min)
                except NumericalError as exc:
                    numerical = exc
                    break
                infos.append(info)
                zs.append(plan.z)
                parts.append(part)
                state, active = part.states[0, :, -1], part.active[0, :, -1]
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(cost=f"{info.best_cost:.1f}", flying=int(active.sum()))
        except KeyboardInterrupt:
            complete = False
            if not parts:
                raise
        finally:
            if bar is not None:
                bar.close()
        if numerical is not None and not parts:
            raise numerical
        traj = concat_trajectories(parts)
        metrics = compute_metrics(traj, scenario.ids, scenario.radii(dtype=torch.float64),
                                  scenario.speed_limits_kt, scenario.direct_distance_nm(),
                                  destinations_nm=scenario.destinations(dtype=torch.float64)[:, :2])
        metrics.wall_time_s = time.perf_counter() - started
        goals = traj.goals[0]  # (A, steps, 3) the goals actually flown
        goals = torch.cat((goals[..., :2] * scenario.workspace_radius_nm, goals[..., 2:]), -1)
        result = RunResult(scenario, cfg, traj, metrics, goals, infos, sum(i.plan_time_s for i in infos),
                           complete and numerical is None, applied_z=torch.stack(zs),
                           faults=link.record() if faults else None,
                           wind=None if wind is None else {"config": asdict(wind), "seed": wind_seed},
                           error=None if numerical is None else str(numerical))
        if numerical is not None:
            numerical.partial = result  # the run up to the last finite step, for the caller to save
            raise numerical
        return result


def _direct_plan(shape: tuple[int, int, int], z_range: float, dtype: torch.dtype) -> torch.Tensor:
    """``(A, N, 2)`` a direct plan: every goal at ``z_range`` of the range domain, on the bearing to
    the destination (with capture, straight through it)."""
    z = torch.full(shape, 0.5, dtype=dtype)
    z[..., 0] = z_range
    return z


def _select(traj: Trajectory, index: int) -> Trajectory:
    """Candidate ``index`` of ``traj`` as a detached one-candidate trajectory."""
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


def _ranking(value: torch.Tensor, violation: torch.Tensor) -> list[int]:
    """Candidate indices, best first: by cost, ties (and infinities) broken by violation."""
    keys = list(zip(value.double().tolist(), violation.double().tolist()))
    return sorted(range(len(keys)), key=keys.__getitem__)


def _not_worse(ev_a, i: int, ev_b, j: int) -> bool:
    """Is candidate ``i`` of ``ev_a`` not worse than ``j`` of ``ev_b`` (cost, then violation)?"""
    va, vb = float(ev_a.value[i]), float(ev_b.value[j])
    if va != vb:
        return va < vb
    return float(ev_a.violation[i]) <= float(ev_b.violation[j])
