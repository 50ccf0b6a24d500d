"""The planner's settings: :class:`MPCConfig` and its presets."""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch

from ..costs import check_refinable, make_cost
from ..errors import ConfigError
from ..goals import GoalDomain
from ..refine import RefineConfig
from ..sampler import BEST_RULES, AnnealingSchedule
from ..simulation import ModelConfig
from ..wind import WindConfig

#: ``MPCConfig.dtype`` -> the dtype candidates are rolled out in
DTYPES = {"float32": torch.float32, "float64": torch.float64}
#: how repair rounds draw (``MPCConfig.repair``)
REPAIRS = ("search", "min-conflict", "min-conflict-merge")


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
        chain_best: with ``select="chain"``, which chain state is the best (``sampler.BEST_RULES``):
            ``"first"`` the lowest cost among states ``0..K`` (state 0 the warm start), earliest on
            ties; ``"paper"`` Table 2's ``min{C_1, .., C_maxsteps}``, latest on ties. They differ
            when costs tie: under (12) every feasible candidate costs 1, and with ``"first"`` a
            feasible warm start always wins. ``paper()`` uses ``"paper"``.
        encounter_distance_nm: for proposals that perturb only the aircraft in an encounter
            (``"local"``): an aircraft is involved when, under the warm start or the direct plan,
            it comes this close to another flying aircraft (or leaves the speed envelope).
        direct_ranges: the direct plans such a proposal starts from besides the warm start: straight
            at the destination with every goal at these points ``z_range`` of the range domain
            (different speeds on the direct route).
        search_rounds: for such proposals, the ``samples`` are drawn in this many rounds (an
            iterated local search): round 1 around the anchors, every later round around the
            ``round_anchors`` best candidates so far (each aircraft's plan taken from one of them,
            so the best plans are also recombined). Other proposals draw in one round; never more
            rounds than ``samples``. In a step where no aircraft is in a predicted encounter, such a
            proposal draws nothing: the candidates are the anchors alone (the warm start and the
            direct plans), so a conflict-free plan is exactly direct and costs a few rollouts.
        round_anchors: how many of the best candidates so far the later rounds search around.
        repair_rounds: when such a search (more than one round) ends without a feasible candidate,
            up to this many more rounds of the last round's size, around the least-violating
            candidates, before the step falls back; they stop at the first round with a feasible
            candidate. A step that found a feasible candidate is unchanged.
        repair: how the repair rounds draw. ``"search"``: as the later search rounds (every involved
            aircraft may be redrawn, around the ``round_anchors`` best candidates). ``"min-conflict"``:
            every candidate is the least-violating candidate so far with the plan of a *single*
            aircraft redrawn, one of those that lose separation (or leave the envelope) in it, so
            the search over all the conflicting aircraft's plans at once becomes many searches over
            one aircraft's plan (a min-conflicts local search). ``"min-conflict-merge"``: the same, and
            after each round one more candidate merges, for every aircraft, its best redraw of the
            round if it lowered the violation (:func:`~nftorch.planner.step.recombine`), so a round
            can fix many aircraft.
        repair_min_gain: None, or the repair stops early, after a round that lowered the least
            violation so far by no more than this fraction of it (a stalled repair: the step then
            falls back without running the remaining rounds; 0 stops at a round that did not lower
            it at all). None runs up to ``repair_rounds``.
        repair_max_violation: the repair runs only when the least violation after the search is at
            most this (units of :func:`~nftorch.costs.constraint_violation`, 1e3 x nm-min of
            predicted intrusion): a step further from feasible falls back at once. On the tuning
            encounters every repair that started above ~3000 failed (docs/model.md), so the default
            3000 skips the hopeless repairs only. None repairs whatever the violation.
        repair_polish: after repair rounds that found a feasible candidate, this many ordinary
            search rounds around the best candidates (the repair minimises the violation, not the
            cost, so its first feasible plan may be a long detour).
        clear_segments: None, or when no candidate is feasible over the whole horizon, the step
            applies the least-violating of those feasible over its first ``clear_segments``
            segments (flown with the speed hold; the rest of the horizon is replanned at the next
            steps) before it falls back. Such steps are ``RunResult.partial_steps``.
        fallback_tolerance: which candidate a fallback step (no feasible candidate) flies: of those
            whose violation is at most ``(1 + fallback_tolerance)`` times the least and whose
            predicted intrusion over the first segment (flown before the next plan) is no more than
            the least-violating candidate's, the one of lowest performance (the cost without its
            feasibility barrier, e.g. (13) plus the detour term;
            :func:`~nftorch.planner.step.fallback_choice`): later predicted conflicts are replanned,
            the next three minutes are not. 0 flies the least-violating candidate (the paper
            preset). A cost without a ``performance`` method always flies the least-violating
            candidate. docs/model.md has the measurements.
        link_aware: under ground-link faults (``run(..., faults=...)``), the ground knows which
            aircraft its uplink reaches (an acknowledged datalink) and predicts the others as they
            fly: their last received goals, then their destination, at the law's speed
            (:meth:`nftorch.faults.GroundLink.unplanned`), so the planned aircraft are cleared
            against where they really go. Off: every aircraft is predicted flying the new plan (the
            paper preset). No effect without faults.
        survey_margin_sigmas: under a surveillance-noise fault (``noise:...``), the ground clears
            its plans with every pair's separation widened by this many standard deviations of the
            error in their relative predicted position one sampling period after the survey, so
            that a plan it clears, which the aircraft fly with the speed hold, keeps 5 nm from
            where they really are. Each aircraft's protected radius grows by ``n sigma_i /
            sqrt(2)``, ``sigma_i`` the error in its own predicted position
            (:meth:`nftorch.faults.GroundLink.survey_error_nm`: the survey's position error and
            what its heading and speed errors add over ``T`` at 454 kt): exact for two equally
            noisy aircraft (independent errors: ``sqrt(2) sigma``), 0.71 of it when only one is.
            0 clears on the surveys as if they were exact (the paper preset). No effect without
            noise.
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
    search_rounds: int = 6
    round_anchors: int = 2
    repair_rounds: int = 6
    repair: str = "min-conflict"
    repair_polish: int = 0
    repair_min_gain: float | None = None
    repair_max_violation: float | None = 3000.0
    clear_segments: int | None = None
    chain_best: str = "first"
    fallback_tolerance: float = 0.25
    link_aware: bool = True
    survey_margin_sigmas: float = 1.0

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
        positive("search_rounds", int)
        positive("round_anchors", int)
        if isinstance(self.repair_rounds, bool) or not isinstance(self.repair_rounds, int) or self.repair_rounds < 0:
            raise ConfigError(f"repair_rounds must be an integer >= 0, got {self.repair_rounds!r}")
        if isinstance(self.repair_polish, bool) or not isinstance(self.repair_polish, int) or self.repair_polish < 0:
            raise ConfigError(f"repair_polish must be an integer >= 0, got {self.repair_polish!r}")

        def optional_number(name, ok, what):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not ok(v)):
                raise ConfigError(f"{name} must be None or {what}, got {v!r}")

        optional_number("repair_min_gain", lambda v: 0.0 <= v < 1.0, "in [0, 1)")
        optional_number("repair_max_violation", lambda v: v >= 0, "a number >= 0")
        def nonnegative(name):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")

        nonnegative("fallback_tolerance")
        nonnegative("survey_margin_sigmas")
        if not isinstance(self.link_aware, bool):
            raise ConfigError(f"link_aware must be True or False, got {self.link_aware!r}")
        if self.repair not in REPAIRS:
            raise ConfigError(f"repair must be one of {REPAIRS}, got {self.repair!r}")
        if self.clear_segments is not None and (isinstance(self.clear_segments, bool) or not isinstance(
                self.clear_segments, int) or not 1 <= self.clear_segments <= self.horizon):
            raise ConfigError(f"clear_segments must be None or an integer in [1, horizon={self.horizon}], "
                              f"got {self.clear_segments!r}")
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
        if self.refine.steps > 0:
            check_refinable(self.cost)
        if self.select not in ("chain", "candidate"):
            raise ConfigError(f"select must be 'chain' or 'candidate', got {self.select!r}")
        if self.chain_best not in BEST_RULES:
            raise ConfigError(f"chain_best must be one of {BEST_RULES}, got {self.chain_best!r}")
        if self.acceptance not in ("correct", "printed"):
            raise ConfigError(f"acceptance must be 'correct' or 'printed', got {self.acceptance!r}")
        if self.dtype not in DTYPES:
            raise ConfigError(f"dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")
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
        """The paper's planner (``--preset paper``): cost (13), the uniform proposal ``g`` drawn in
        one round and Table 2's chain with its index range and the latest state on ties
        (``chain_best="paper"``), the goal domain without the extend rule, and :meth:`ModelConfig.paper`."""
        base = cls(cost="distance", proposal="uniform", select="chain", chain_best="paper",
                   domain=GoalDomain(extend=False), model=ModelConfig.paper(), search_rounds=1, repair_rounds=0,
                   fallback_tolerance=0.0, link_aware=False, survey_margin_sigmas=0.0)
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
