"""The modes of nftorch's settings, as enums that also accept their strings.

Every setting that chooses between a few named behaviours is one of these. A config field typed
with a mode accepts the enum member or its string (``Repair("min-conflict")``,
``RepairConfig(mode="min-conflict")``), compares equal to the string (``Repair.MIN_CONFLICT ==
"min-conflict"``) and is written to JSON as the string; a wrong string raises a
:class:`~nftorch.errors.ConfigError` that names the choices.
"""

from __future__ import annotations

from enum import Enum
from typing import Any, TypeVar

from .errors import ConfigError

M = TypeVar("M", bound="Mode")


class Mode(str, Enum):
    """Base of the modes: a ``str`` enum whose ``str()`` is its value."""

    def __str__(self) -> str:
        return self.value

    @classmethod
    def choices(cls) -> tuple[str, ...]:
        return tuple(m.value for m in cls)

    @classmethod
    def coerce(cls: type[M], value: Any, what: str) -> M:
        """``value`` (a member or its string) as a member; ConfigError naming ``what`` and the choices."""
        try:
            return cls(value)
        except ValueError:
            raise ConfigError(f"{what} must be one of {', '.join(cls.choices())}, got {value!r}") from None


class Acceptance(Mode):
    """The Metropolis-Hastings ratio of the annealing chain (:mod:`nftorch.sampler`): ``correct``
    divides by the proposal density, ``printed`` multiplies by it, as Table 2 is printed."""

    CORRECT = "correct"
    PRINTED = "printed"


class ChainBest(Mode):
    """Which state of the chain is its best: ``first``, the lowest cost among states ``0..K``
    (state 0 the warm start), earliest on ties; ``paper``, Table 2's ``min{C_1, .., C_K}``, latest
    on ties."""

    FIRST = "first"
    PAPER = "paper"


class Select(Mode):
    """Which candidate a step applies: ``chain``, the chain's best state (Table 2); ``candidate``,
    the lowest-cost candidate of the step (ties broken by violation)."""

    CHAIN = "chain"
    CANDIDATE = "candidate"


class Repair(Mode):
    """How repair rounds draw (:class:`~nftorch.planner.config.RepairConfig`)."""

    SEARCH = "search"
    MIN_CONFLICT = "min-conflict"
    MIN_CONFLICT_MERGE = "min-conflict-merge"


class AnnealingKind(Mode):
    """The shape of the annealing exponent ``J_k`` over the chain (:class:`~nftorch.sampler.AnnealingSchedule`)."""

    CONSTANT = "constant"
    LINEAR = "linear"
    GEOMETRIC = "geometric"


class GoalReference(Mode):
    """What the goal domain's bearing window is centred on (:class:`~nftorch.goals.GoalDomain`)."""

    DESTINATION = "destination"
    HEADING = "heading"


class Optimizer(Mode):
    """The optimiser of gradient refinement (:class:`~nftorch.refine.RefineConfig`)."""

    ADAM = "adam"
    LBFGS = "lbfgs"


class RefineWhen(Mode):
    """On which MPC steps gradient refinement runs (:class:`~nftorch.refine.RefineConfig`):
    ``always``; ``manoeuvre``, steps whose sampled plan manoeuvres (a detour or speed change of at
    least ``min_manoeuvre_nm`` summed over the aircraft) or that fall back; ``fallback``, only steps
    whose sampling cleared no plan."""

    ALWAYS = "always"
    MANOEUVRE = "manoeuvre"
    FALLBACK = "fallback"


class Coupling(Mode):
    """How the navigation field couples the obstacle terms (:class:`~nftorch.physics.field.FieldParams`):
    ``sensing``, each switched on smoothly within the sensing range (``tanh(beta / d_s^2)``);
    ``product``, the paper's plain product of eq. (6)."""

    SENSING = "sensing"
    PRODUCT = "product"


class PAxis(Mode):
    """The axis ``p_i`` of eqs. (9)-(11) is projected on (:class:`~nftorch.physics.control.ControlGains`):
    the current ``heading`` (the printed formula) or the ``desired`` orientation (the printed prose)."""

    HEADING = "heading"
    DESIRED = "desired"


class SpeedEnvelope(Mode):
    """When the vehicle holds the scenario's speed envelope (:class:`~nftorch.simulation.ModelConfig`):
    ``off``, never (the paper's vehicle, which the field may brake to a stop); ``cleared-plans``, while
    it flies a plan the ground cleared (without one, the field brakes and accelerates it freely);
    ``always``, in every mode, as an aircraft's autothrottle and flight envelope do."""

    OFF = "off"
    CLEARED_PLANS = "cleared-plans"
    ALWAYS = "always"


def coerce_modes(obj: Any, prefix: str = "", **modes: type[Mode]) -> None:
    """In a frozen dataclass's ``__post_init__``: replace each named field by its mode member
    (errors name the field as ``prefix + name``)."""
    for name, cls in modes.items():
        object.__setattr__(obj, name, cls.coerce(getattr(obj, name), prefix + name))
