"""Gradient refinement: backpropagate a softened cost through the differentiable rollout.

After the annealing sampler, the ``top_k`` best sampled goal sequences are refined by a few
optimiser steps on a smooth surrogate of the hard cost, batched over the ``top_k``. The goals stay
in the compact domain by reparameterisation, ``z = sigmoid(w)``. The step is *safeguarded*: every
refined plan is scored with the hard cost and replaces its sampled origin only if it is not worse,
so refinement can never make an MPC step's plan worse under the true cost.

The softened costs (``soft_cost``, ``soft_barrier``, ``SoftCostTemps``) live beside the costs
they soften, in :mod:`nftorch.costs` (each cost's ``soft_performance``); they are re-exported here.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Callable

import torch

from .costs import better as ranks_better
from .costs import CostEval, SoftCostTemps, hinge, huber_abs, soft_barrier, soft_cost  # noqa: F401 - re-exported
from .errors import ConfigError
from .modes import Optimizer, RefineWhen, coerce_modes


@dataclass(frozen=True)
class RefineConfig:
    """Gradient refinement of each step's best sampled plans (``steps = 0`` disables it).

    Attributes:
        steps: optimiser steps on the softened cost per MPC step; each costs a forward and a backward
            rollout of ``top_k`` plans. 0: off.
        lr: learning rate in the unconstrained ``w = logit(z)`` space: larger moves the goals
            further per step, and overshoots more.
        top_k: how many of the best sampled candidates are refined, in one batch: more start points,
            at a proportional cost.
        optimizer: ``adam`` or ``lbfgs`` (:class:`~nftorch.modes.Optimizer`).
        temps: the softened cost's temperatures and weights.
        when: on which steps it runs (:class:`~nftorch.modes.RefineWhen`): ``always``;
            ``manoeuvre``, where the sampled plan turns or changes speed (at least
            ``min_manoeuvre_nm`` of detour plus speed change over the horizon, summed over the
            aircraft: :func:`~nftorch.costs.detours_nm`, :func:`~nftorch.costs.speed_changes_nm`) or
            the step falls back; ``fallback``, only where sampling cleared no plan. A step with no
            manoeuvre flies its anchors, which refinement rarely improves, at a forward and backward
            rollout per optimiser step.
        min_manoeuvre_nm: the ``manoeuvre`` threshold.
    """

    steps: int = 0
    lr: float = 0.3
    top_k: int = 4
    optimizer: Optimizer = Optimizer.ADAM
    temps: SoftCostTemps = field(default_factory=SoftCostTemps)
    when: RefineWhen = RefineWhen.ALWAYS
    min_manoeuvre_nm: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or not (0 <= self.steps <= 10_000):
            raise ConfigError(f"refine steps must be an integer in [0, 10000], got {self.steps!r}")
        if isinstance(self.top_k, bool) or not isinstance(self.top_k, int) or self.top_k < 1:
            raise ConfigError(f"refine top_k must be a positive integer, got {self.top_k!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and 0 < self.lr <= 100):
            raise ConfigError(f"refine lr must be in (0, 100], got {self.lr!r}")
        if not (isinstance(self.min_manoeuvre_nm, (int, float)) and not isinstance(self.min_manoeuvre_nm, bool)
                and math.isfinite(self.min_manoeuvre_nm) and self.min_manoeuvre_nm >= 0):
            raise ConfigError(f"refine min_manoeuvre_nm must be a non-negative number, got {self.min_manoeuvre_nm!r}")
        coerce_modes(self, "refine ", optimizer=Optimizer, when=RefineWhen)


@dataclass
class BestIterates:
    """Per candidate, the best iterate under the hard cost, among those strictly better than the start.

    "Better" is lower cost, ties broken by lower violation. z: ``(B, A, N, 2)``; value, violation:
    ``(B,)`` its hard cost; evaluation: ``(B,)`` the objective evaluation it came from, -1 where no
    iterate beat the start (``z`` is then the start). values: the hard cost of every candidate at
    every evaluation, ``(E, B)``.
    """

    z: torch.Tensor
    value: torch.Tensor
    violation: torch.Tensor
    evaluation: torch.Tensor
    values: torch.Tensor

    @classmethod
    def start(cls, z0: torch.Tensor, value: torch.Tensor, violation: torch.Tensor) -> "BestIterates":
        n = z0.shape[0]
        return cls(z0.detach().clone(), value.clone(), violation.clone(), torch.full((n,), -1, dtype=torch.long),
                   torch.empty(0, n, dtype=value.dtype))

    @property
    def improved(self) -> torch.Tensor:
        """``(B,)`` bool: some iterate of the candidate beat its start."""
        return self.evaluation >= 0

    def update(self, z: torch.Tensor, value: torch.Tensor, violation: torch.Tensor) -> None:
        """Record the iterates ``z`` of the next evaluation and their hard cost."""
        better = ranks_better(value, violation, self.value, self.violation)
        self.z[better] = z[better]
        self.value[better], self.violation[better] = value[better], violation[better]
        self.evaluation[better] = self.values.shape[0]
        self.values = torch.cat((self.values, value.detach().unsqueeze(0).to(self.values)))


@dataclass(frozen=True)
class RefineInfo:
    """What :func:`refine` returns; unpacks as ``z, history = refine(...)``.

    z: ``(B, A, N, 2)`` the refined goal parameters (detached). history: the mean objective at
    each objective evaluation. nonfinite_grads: gradient entries that were NaN or infinite and
    were zeroed before the optimiser step, summed over all evaluations (0 in a healthy run).
    best: with a hard cost (``start`` given), the best iterate of each candidate under it.
    """

    z: torch.Tensor
    history: list[float]
    nonfinite_grads: int = 0
    best: BestIterates | None = None

    def __iter__(self):
        return iter((self.z, self.history))


def refine(
    z0: torch.Tensor,
    objective: Callable[[torch.Tensor], torch.Tensor | tuple[torch.Tensor, CostEval]],
    config: RefineConfig,
    start: CostEval | None = None,
) -> RefineInfo:
    """Minimise ``objective(z) (B,)`` from ``z0`` ``(B, A, N, 2)`` over the open unit cube.

    Returns a :class:`RefineInfo` (refined ``z``, history of the mean objective per evaluation,
    count of zeroed non-finite gradient entries). NaN or infinite gradient entries are zeroed so
    that one bad candidate cannot stop the others; a call that zeroed any warns once
    (``RuntimeWarning``).

    With ``start``, the hard cost of ``z0`` (only ``value`` and ``violation`` are read), the objective
    returns ``(surrogate (B,), hard cost of the same iterates)`` and ``RefineInfo.best`` holds, per
    candidate, the best iterate under the hard cost that beat the start.
    """
    eps = 1e-4
    w = torch.logit(z0.detach().clamp(eps, 1 - eps)).clone().requires_grad_(True)
    history: list[float] = []
    zeroed = 0
    best = None if start is None else BestIterates.start(z0, start.value, start.violation)

    def evaluate() -> torch.Tensor:
        nonlocal zeroed
        opt.zero_grad(set_to_none=True)
        z = torch.sigmoid(w)
        if best is None:
            loss = objective(z)
        else:
            loss, hard = objective(z)
            with torch.no_grad():
                best.update(z.detach(), hard.value, hard.violation)
        total = loss.sum()
        history.append(float(total.detach()) / loss.numel())
        total.backward()
        if w.grad is not None:
            zeroed += int((~torch.isfinite(w.grad)).sum())
            w.grad.nan_to_num_(0.0, 0.0, 0.0)
        return total

    if config.optimizer == "adam":
        opt = torch.optim.Adam([w], lr=config.lr)
        for _ in range(config.steps):
            evaluate()
            opt.step()
    else:
        opt = torch.optim.LBFGS([w], lr=config.lr, max_iter=config.steps, line_search_fn="strong_wolfe")
        opt.step(evaluate)
    if zeroed:
        warnings.warn(f"refine: zeroed {zeroed} non-finite gradient entries over {len(history)} objective "
                      f"evaluations of {w.shape[0]} candidate(s)", RuntimeWarning, stacklevel=2)
    return RefineInfo(torch.sigmoid(w).detach(), history, zeroed, best)
