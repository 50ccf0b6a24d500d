"""The planner's settings: :class:`MPCConfig`, its groups and its presets.

``MPCConfig`` holds what every plan is (period ``T``, horizon ``N``, cost, goal domain, precision,
seed) and one nested config per concern, each with a docstring per field saying what it trades:

=================  ======================================================================
``search``         :class:`SearchConfig`: how a step draws and chooses its candidates
``repair``         :class:`RepairConfig`: what a step whose search cleared nothing tries next
``fallback``       :class:`FallbackConfig`: which plan a step that cleared nothing flies
``model``          :class:`~nftorch.simulation.ModelConfig`: the vehicle and its on-board loop
``refine``         :class:`~nftorch.refine.RefineConfig`: gradient refinement of the best plans
``faults``         :class:`FaultsConfig`: what the ground does about a faulty link or survey
``wind``           :class:`WindPlanning`: the wind the planner plans for
=================  ======================================================================

Flat options (:data:`OPTIONS`) name the settings one keyword each, for ``MPCPlanner(samples=30)``,
``MPCConfig.paper(samples=100)``, :meth:`MPCConfig.with_options`, the ``nftorch run`` flags and
campaign files written before the settings were grouped.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from enum import Enum
from typing import Any, Mapping

import torch

from ..costs import check_refinable, make_cost
from ..errors import ConfigError
from ..goals import GoalDomain
from ..modes import Acceptance, ChainBest, Repair, Select, coerce_modes
from ..refine import RefineConfig
from ..sampler import AnnealingSchedule
from ..simulation import ModelConfig
from ..wind import WindConfig

#: ``MPCConfig.dtype`` -> the dtype candidates are rolled out in
DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _check(name: str, value: Any, kind: type, ok, what: str) -> None:
    """ConfigError unless ``value`` is a ``kind`` (never a bool) for which ``ok(value)`` holds."""
    number = (int, float) if kind is float else kind
    if isinstance(value, bool) or not isinstance(value, number) or not ok(value):
        raise ConfigError(f"{name} must be {what}, got {value!r}")


def _positive(name, value, kind=float):
    _check(name, value, kind, lambda v: math.isfinite(v) and v > 0,
           f"a positive {'integer' if kind is int else 'number'}")


def _nonnegative(name, value, kind=float):
    _check(name, value, kind, lambda v: math.isfinite(v) and v >= 0,
           "an integer >= 0" if kind is int else "a finite number >= 0")


@dataclass(frozen=True)
class SearchConfig:
    """How one MPC step draws and chooses its candidates (Table 2, and the iterated local search).

    Attributes:
        samples: candidates per MPC step (``maxsteps`` of Table 2). More find better and more often
            feasible plans; plan time grows with them, and faster with the rounds they are drawn in
            (each round is a batched rollout). The default's 60 in 2 rounds (with ``escalate_rounds``)
            flies the dense traffic with about 0.1 point more extra path than 300 in 6 at about 0.4x
            the plan time (docs/model.md, MPC step 2); the paper preset draws Table 2's 300 in one round.
        proposal: the proposal ``g``: a registered name (``local``: redraw the aircraft in an
            encounter around the anchors; ``uniform``: Table 2's uniform draw), a learned-proposal
            checkpoint ``.pt``, or a proposal object.
        rounds: with an anchored proposal (``local``), the samples are drawn in this many rounds,
            each later round around the best candidates so far (an iterated local search). More
            rounds search deeper around the best plans and less widely; 1 draws all at once. Never
            more rounds than samples. A step with no aircraft in a predicted encounter draws nothing
            and flies the anchors (the warm start and the direct plans).
        anchors: how many of the best candidates so far each later round searches around (each
            aircraft's plan taken from one of them, so the best plans are also recombined). 1 only
            deepens the best; more keep alternatives alive.
        encounter_nm: an aircraft is redrawn by an anchored proposal when, under the warm start or a
            direct plan, it comes this close to another flying aircraft (or leaves the speed
            envelope). Larger redraws more aircraft (wider resolutions, a diluted search); smaller
            leaves distant conflicts to later steps.
        warm_start: candidate 0 is the previous plan shifted by one segment (at the first step the
            nominal plan: every goal at mid range on the bearing to the destination), so a step
            never does worse than keeping its plan.
        select: which candidate is applied (:class:`~nftorch.modes.Select`): ``candidate``, the
            lowest-cost one; ``chain``, the annealing chain's best state (Table 2). The same for a
            uniform ``g``; with a learned ``g`` the chain may reject the best proposal.
        acceptance: the chain's Metropolis-Hastings ratio (:class:`~nftorch.modes.Acceptance`).
        annealing: the schedule of the chain's exponent ``J``.
        chain_best: with ``select="chain"``, which chain state is its best
            (:class:`~nftorch.modes.ChainBest`). They differ when costs tie: under (12) every
            feasible candidate costs 1, and with ``first`` a feasible warm start always wins.
        verify: a cleared plan whose candidates are rolled out in float32 is rolled out again in
            float64, the plant's precision, before it is applied; if it loses separation (or leaves
            the envelope) there, the next cleared candidates are checked, best first, a search
            round's size at a time, up to this many in all
            (:meth:`~nftorch.planner.step.PlanStep.verify`). The float32 prediction and the float64
            flight of one plan can part by nm within a segment (the on-board backup's conflict test
            switches aircraft between two commands on rounding). The check costs one float64
            rollout of one candidate on most steps, and up to a float64 search round per 50
            candidates set aside on the dense steps where the best float32 plans do not hold in
            float64. 0: off (plans are flown as cleared in float32). No effect with
            ``dtype="float64"`` or with refinement.
        escalate_rounds: a step whose search rounds clear no plan draws up to this many more search
            rounds (each around the best candidates so far, as the later rounds), stopping at the first
            that clears one, before its repair; the repair's rounds then take their size. So the small
            default budget searches as the earlier default's 300 in 6 rounds did, but only on the steps
            that need it (docs/model.md, MPC step 2). 0: none.
        escalate_size: candidates per escalation round (and per repair round after one).
    """

    samples: int = 60
    proposal: Any = "local"
    rounds: int = 2
    anchors: int = 2
    encounter_nm: float = 40.0
    warm_start: bool = True
    select: Select = Select.CANDIDATE
    acceptance: Acceptance = Acceptance.CORRECT
    annealing: AnnealingSchedule = field(default_factory=AnnealingSchedule)
    chain_best: ChainBest = ChainBest.FIRST
    verify: int = 300
    escalate_rounds: int = 4
    escalate_size: int = 50

    def __post_init__(self) -> None:
        coerce_modes(self, select=Select, acceptance=Acceptance, chain_best=ChainBest)
        _positive("samples", self.samples, int)
        if self.samples > 1_000_000:
            raise ConfigError(f"samples must be at most 1e6, got {self.samples}")
        _positive("search rounds", self.rounds, int)
        _positive("search anchors", self.anchors, int)
        _positive("encounter_nm", self.encounter_nm)
        _nonnegative("search verify", self.verify, int)
        _nonnegative("search escalate_rounds", self.escalate_rounds, int)
        _positive("search escalate_size", self.escalate_size, int)
        if not isinstance(self.warm_start, bool):
            raise ConfigError(f"warm_start must be True or False, got {self.warm_start!r}")


@dataclass(frozen=True)
class RepairConfig:
    """What a step whose iterated search cleared no plan tries before it falls back.

    Attributes:
        rounds: up to this many more rounds, of the last search round's size, around the
            least-violating candidates; they stop at the first round with a feasible candidate. Each
            costs a search round's plan time on the steps that need it; 0 falls back at once.
        mode: how a repair round draws (:class:`~nftorch.modes.Repair`). ``search``: as the later
            search rounds. ``min-conflict``: every candidate is the least-violating candidate so far
            with the plan of a *single* aircraft redrawn, one of those that lose separation (or
            leave the envelope) in it (a min-conflicts local search). ``min-conflict-merge``: the
            same, and after each round one more candidate merges every aircraft's best redraw of
            the round (:func:`~nftorch.planner.step.recombine`), so a round can fix many aircraft.
        max_violation: the repair runs only when the least violation after the search is at most
            this (units of :func:`~nftorch.costs.constraint_violation`, 1e3 x nm-min of predicted
            intrusion). A step further from feasible falls back at once, saving the plan time of
            repairs that fail: on the tuning encounters every repair that started above ~3000 failed
            (docs/model.md). None repairs whatever the violation.
    """

    rounds: int = 6
    mode: Repair = Repair.MIN_CONFLICT
    max_violation: float | None = 3000.0

    def __post_init__(self) -> None:
        coerce_modes(self, "repair ", mode=Repair)
        _nonnegative("repair rounds", self.rounds, int)
        if self.max_violation is not None:
            _check("repair max_violation", self.max_violation, float, lambda v: v >= 0, "None or a number >= 0")


@dataclass(frozen=True)
class FallbackConfig:
    """Which plan a fallback step (no candidate cleared) flies.

    Attributes:
        tolerance: of the candidates whose violation is at most ``(1 + tolerance)`` times the least
            and whose predicted intrusion over the first segment (flown before the next plan) is no
            more than the least-violating candidate's, the one of lowest performance (the cost
            without its feasibility barrier; :func:`~nftorch.planner.step.fallback_choice`). Larger
            trades a little more predicted violation later in the horizon (replanned anyway) for a
            shorter route; 0 flies the least-violating candidate (the paper preset). A cost without
            a ``performance`` method always flies the least-violating candidate.
    """

    tolerance: float = 0.25

    def __post_init__(self) -> None:
        _nonnegative("fallback tolerance", self.tolerance)


@dataclass(frozen=True)
class FaultsConfig:
    """What the ground does about a faulty ground link or survey (``run(..., faults=...)``); no
    effect without faults.

    Attributes:
        link_aware: the ground knows which aircraft its uplink reaches (an acknowledged datalink)
            and predicts the others as they fly: their last received goals, then their destination,
            at the law's speed (:meth:`nftorch.faults.GroundLink.unplanned`), so the planned
            aircraft are cleared against where they really go. False predicts every aircraft flying
            the new plan (the paper preset).
        survey_margin_sigmas: under surveillance noise (``noise:...``), plans are cleared with every
            pair's separation widened by this many standard deviations of the error in their
            predicted relative position one period after the survey (each protected radius grows by
            ``n sigma_i / sqrt(2)``, :meth:`nftorch.faults.GroundLink.survey_error_nm`). Larger
            clears fewer plans and keeps the noisy aircraft further apart; 0 trusts the surveys (the
            paper preset).
    """

    link_aware: bool = True
    survey_margin_sigmas: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.link_aware, bool):
            raise ConfigError(f"link_aware must be True or False, got {self.link_aware!r}")
        _nonnegative("survey_margin_sigmas", self.survey_margin_sigmas)


@dataclass(frozen=True)
class WindPlanning:
    """The wind the planner plans for (the plant's wind is ``run(..., wind=...)``).

    Attributes:
        model: the wind statistics the candidates are rolled out in; None plans in calm air.
        samples: ``K`` wind realisations every candidate is evaluated under, in one batch, fixed
            per planner (seeded from ``seed``). More estimate the expected cost better, at ``K``
            times the rollout cost.
        quantile: None minimises the expected cost over the ``K`` realisations; a value in (0, 1]
            minimises that quantile of it (1 = the worst case), trading efficiency for robustness.
    """

    model: WindConfig | None = None
    samples: int = 1
    quantile: float | None = None

    def __post_init__(self) -> None:
        _check("wind samples", self.samples, int, lambda v: 1 <= v <= 256, "an integer in [1, 256]")
        if self.quantile is not None and not (0 < self.quantile <= 1):
            raise ConfigError(f"wind quantile must be in (0, 1] or None, got {self.quantile!r}")

    @property
    def active(self) -> bool:
        """Candidates are rolled out in a wind model (else calm air)."""
        return self.model is not None and not self.model.calm


@dataclass(frozen=True)
class MPCConfig:
    """Planner settings (the module docstring lists the groups).

    Attributes:
        sampling_time_min: ``T``, minutes between plans (each horizon segment lasts T). Shorter
            reacts sooner and plans more often.
        horizon: ``N``, segments per plan: how far ahead (``N T``) conflicts are seen, at a rollout
            cost linear in ``N``.
        cost: registered cost name (``feasibility`` (12), ``distance`` (13), ``straightness`` (14),
            ``straightness-reg``, ``detour``).
        domain: the compact goal domain the plans' goals are drawn in.
        turn_rate_limit_bank_deg: None, or candidates turning faster than a bank of this many
            degrees allows at the nominal 454 kt (``omega <= g tan(phi) / V``) are infeasible.
        max_minutes: time cap of :meth:`MPCPlanner.run`.
        announce_min: in a scenario with entries, how long before its entry the ground knows an
            aircraft's entry (minutes, its flight plan's notice): a step at time ``t`` plans for the
            aircraft in the air and those entering in ``(t, t + announce_min]``. Longer lets plans
            make room for an entering aircraft sooner, at the cost of more aircraft in each step's
            rollouts; 0 plans for an aircraft only once it is in the air. None: the horizon ``N T``,
            the furthest a plan can use it. No effect on a closed encounter.
        seed: seed of the planner's own ``torch.Generator``.
        dtype: ``float32`` or ``float64`` for the candidate rollouts (execution is float64);
            float32 is about twice as fast.
        search, repair, fallback, model, refine, faults, wind: the groups (module docstring).
    """

    sampling_time_min: float = 3.0
    horizon: int = 6
    cost: str = "detour"
    domain: GoalDomain = field(default_factory=GoalDomain)
    turn_rate_limit_bank_deg: float | None = None
    max_minutes: float = 240.0
    announce_min: float | None = None
    seed: int = 0
    dtype: str = "float32"
    search: SearchConfig = field(default_factory=SearchConfig)
    repair: RepairConfig = field(default_factory=RepairConfig)
    fallback: FallbackConfig = field(default_factory=FallbackConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    wind: WindPlanning = field(default_factory=WindPlanning)

    def __post_init__(self) -> None:
        for name, cls in GROUPS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        _positive("sampling_time_min", self.sampling_time_min)
        _positive("horizon", self.horizon, int)
        _positive("max_minutes", self.max_minutes)
        if self.announce_min is not None:
            _check("announce_min", self.announce_min, float, lambda v: math.isfinite(v) and v >= 0,
                   "None or a finite number of minutes >= 0")
        if self.horizon > 50:
            raise ConfigError(f"horizon must be at most 50 segments, got {self.horizon}")
        steps = self.sampling_time_min / self.model.dt_min
        if abs(steps - round(steps)) > 1e-9:
            raise ConfigError(
                f"sampling_time_min={self.sampling_time_min} must be a multiple of dt_min={self.model.dt_min}"
            )
        make_cost(self.cost)
        if self.refine.steps > 0:
            check_refinable(self.cost)
        if self.dtype not in DTYPES:
            raise ConfigError(f"dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.turn_rate_limit_bank_deg is not None and not (0 < self.turn_rate_limit_bank_deg < 80):
            raise ConfigError(f"turn_rate_limit_bank_deg must be in (0, 80), got {self.turn_rate_limit_bank_deg!r}")

    @classmethod
    def paper(cls, **options) -> "MPCConfig":
        """The paper's planner (``--preset paper``): cost (13), 300 samples of the uniform proposal ``g`` drawn in
        one round and Table 2's chain with its index range and the latest state on ties, no float64
        check of the cleared plan, no repair,
        the least-violating fallback, no fault handling, the goal domain without the extend rule,
        and :meth:`ModelConfig.paper`. ``options`` as :meth:`with_options`."""
        base = cls(cost="distance", domain=GoalDomain(extend=False), model=ModelConfig.paper(),
                   search=SearchConfig(samples=300, proposal="uniform", rounds=1, select=Select.CHAIN,
                                       chain_best=ChainBest.PAPER, verify=0, escalate_rounds=0),
                   repair=RepairConfig(rounds=0), fallback=FallbackConfig(tolerance=0.0),
                   faults=FaultsConfig(link_aware=False, survey_margin_sigmas=0.0))
        return base.with_options(**options)

    def with_options(self, **options) -> "MPCConfig":
        """This config with ``options`` changed: each a field of ``MPCConfig`` (a whole group
        included, ``search=SearchConfig(...)``) or a flat option of :data:`OPTIONS`
        (``samples=30``, ``repair_rounds=0``, ``link_aware=False``). Groups are applied before flat
        options, so ``with_options(search=s, samples=30)`` is ``s`` with 30 samples."""
        top = {f.name for f in fields(self)}
        unknown = sorted(k for k in options if k not in top and k not in OPTIONS)
        if unknown:
            raise ConfigError(f"unknown planner option(s): {', '.join(unknown)} "
                              f"(options: {', '.join(sorted(top | set(OPTIONS)))})")
        config = replace(self, **{k: v for k, v in options.items() if k in top})
        nested: dict[str, dict[str, Any]] = {}
        for name, value in options.items():
            if name not in top:
                group, leaf = OPTIONS[name].split(".")
                nested.setdefault(group, {})[leaf] = value
        if nested:
            config = replace(config, **{g: replace(getattr(config, g), **kw) for g, kw in nested.items()})
        return config

    @property
    def steps_per_segment(self) -> int:
        return round(self.sampling_time_min / self.model.dt_min)

    @property
    def announce_steps(self) -> int:
        """Substeps of notice of an entry (``announce_min``, default the horizon ``N T``)."""
        notice = self.horizon * self.sampling_time_min if self.announce_min is None else self.announce_min
        return round(notice / self.model.dt_min)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON values; the proposal by name (a path, or an object's ``name``)."""
        proposal = self.search.proposal
        d = _plain(asdict(replace(self, search=replace(self.search, proposal="uniform"))))
        if isinstance(proposal, (str, os.PathLike)):
            d["search"]["proposal"] = os.fspath(proposal)
        else:
            d["search"]["proposal"] = getattr(proposal, "name", "custom")
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "planner config") -> "MPCConfig":
        """An ``MPCConfig`` from JSON-style ``data``: any subset of its fields (groups and nested
        dataclasses as objects), or of the flat options (:data:`OPTIONS`), as campaign files
        written before the settings were grouped hold them."""
        return build_config(data, where)


def _plain(value: Any) -> Any:
    """``asdict`` output with modes as their strings."""
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    return value


#: ``MPCConfig`` field -> its group class
GROUPS: dict[str, type] = {"search": SearchConfig, "repair": RepairConfig, "fallback": FallbackConfig,
                           "model": ModelConfig, "refine": RefineConfig, "faults": FaultsConfig,
                           "wind": WindPlanning}

#: flat option -> ``group.field``: the one mapping from a keyword (``MPCPlanner(samples=30)``, a
#: ``nftorch run`` flag, a campaign file written before the settings were grouped) to its setting.
#: Every leaf of the groups is here (tests/test_config.py checks it), so none can be missed.
OPTIONS: dict[str, str] = {
    # search (the names MPCConfig's fields had before the grouping)
    "samples": "search.samples",
    "proposal": "search.proposal",
    "search_rounds": "search.rounds",
    "round_anchors": "search.anchors",
    "encounter_distance_nm": "search.encounter_nm",
    "warm_start": "search.warm_start",
    "select": "search.select",
    "acceptance": "search.acceptance",
    "annealing": "search.annealing",
    "chain_best": "search.chain_best",
    "verify": "search.verify",
    "escalate_rounds": "search.escalate_rounds",
    "escalate_size": "search.escalate_size",
    # repair
    "repair_rounds": "repair.rounds",
    "repair_mode": "repair.mode",
    "repair_max_violation": "repair.max_violation",
    # fallback
    "fallback_tolerance": "fallback.tolerance",
    # faults
    "link_aware": "faults.link_aware",
    "survey_margin_sigmas": "faults.survey_margin_sigmas",
    # wind
    "wind_model": "wind.model",
    "wind_samples": "wind.samples",
    "wind_quantile": "wind.quantile",
    # refine
    "refine_steps": "refine.steps",
    "refine_lr": "refine.lr",
    "refine_top_k": "refine.top_k",
    "refine_optimizer": "refine.optimizer",
    "refine_temps": "refine.temps",
    "refine_when": "refine.when",
    "refine_min_manoeuvre_nm": "refine.min_manoeuvre_nm",
    # the vehicle and its on-board loop
    "law": "model.law",
    "gains": "model.gains",
    "field": "model.field",
    "dt_min": "model.dt_min",
    "arrival_radius_nm": "model.arrival_radius_nm",
    "bank_limit_deg": "model.bank_limit_deg",
    "speed_envelope": "model.speed_envelope",
    "accel_limit_kt_s": "model.accel_limit_kt_s",
    "fallback_heading_goal_range": "model.fallback_heading_goal_range",
    "terminal_range_nm": "model.terminal_range_nm",
    "filed_speed": "model.filed_speed",
}

#: the keys every vehicle nftorch has written has (``ModelConfig.to_dict``): a model object with all of
#: them is a whole vehicle as a run wrote it, not a partial one a user wrote
WRITTEN_MODEL_KEYS = ("law", "gains", "field", "dt_min", "arrival_radius_nm", "bank_limit_deg")
#: vehicle fields added since the first files were written, with the value a whole vehicle written
#: before them had (issue 33): such a file reads as the vehicle that flew it, not as today's default
MODEL_FIELDS_SINCE = {"accel_limit_kt_s": None, "filed_speed": False}

#: the search fields every planner nftorch has written has, grouped (``search``) and as the flat
#: options of the files written before the grouping: a search with all of them is a whole one as a run
#: wrote it
WRITTEN_SEARCH_KEYS = ("samples", "proposal", "rounds", "anchors", "encounter_nm", "warm_start", "select",
                       "acceptance", "annealing", "chain_best")
WRITTEN_FLAT_SEARCH_KEYS = ("samples", "proposal", "search_rounds", "round_anchors", "encounter_distance_nm",
                            "warm_start", "select", "acceptance", "annealing", "chain_best")
#: search fields added since, with the value a whole search written before them had (issue 33): such a
#: file reads as the planner that flew it (no float64 check of the cleared plan, no escalation)
SEARCH_FIELDS_SINCE = {"verify": 0, "escalate_rounds": 0}

#: flat options of grouped-away settings that no longer exist, with the only value they may hold in
#: an old campaign file (the value they had whenever a committed result was made)
RETIRED = {"repair_min_gain": None, "repair_polish": 0, "clear_segments": None, "direct_ranges": [1.0, 0.85, 0.7]}


def build_config(data: Mapping[str, Any], where: str = "planner config") -> MPCConfig:
    """:meth:`MPCConfig.from_dict` (which see)."""
    from ..jsonconfig import build_dataclass

    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: must be a JSON object, got {type(data).__name__}")
    data = dict(data)
    if isinstance(data.get("repair"), str):  # the flat name of the repair mode before the grouping
        data["repair_mode"] = data.pop("repair")
    for name, inert in RETIRED.items():
        if name in data:
            value = data.pop(name)
            if value != inert and not (isinstance(value, (list, tuple)) and list(value) == inert):
                raise ConfigError(f"{where}: {name} no longer exists; {value!r} is not its old default {inert!r}")
    model = data.get("model")
    if isinstance(model, Mapping) and "speed_saturation" in model:  # the envelope's bool before the modes
        model = dict(model)
        data["model"] = {**model, "speed_envelope": "cleared-plans" if model.pop("speed_saturation") else "off"}
        del data["model"]["speed_saturation"]
    model = data.get("model")
    if isinstance(model, Mapping) and all(k in model for k in WRITTEN_MODEL_KEYS):  # a whole vehicle, as written
        data["model"] = {**MODEL_FIELDS_SINCE, **model}
    search = data.get("search")
    if isinstance(search, Mapping) and all(k in search for k in WRITTEN_SEARCH_KEYS):  # a whole search, as written
        data["search"] = {**SEARCH_FIELDS_SINCE, **search}
    elif search is None and all(k in data for k in WRITTEN_FLAT_SEARCH_KEYS):  # the same, before the grouping
        data = {**SEARCH_FIELDS_SINCE, **data}
    top = {f.name for f in fields(MPCConfig)}
    grouped = {k: v for k, v in data.items() if k in top}
    flat = {k: v for k, v in data.items() if k not in top}
    unknown = sorted(k for k in flat if k not in OPTIONS)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)} "
                          f"(fields: {', '.join(sorted(top))}; flat options: {', '.join(OPTIONS)})")
    for name, value in flat.items():
        group, leaf = OPTIONS[name].split(".")
        section = grouped.setdefault(group, {})
        if is_dataclass(section):
            section = grouped[group] = asdict(section)
        section[leaf] = value
    return build_dataclass(MPCConfig, grouped, where)
