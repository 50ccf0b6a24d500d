"""The randomized optimiser of Table 2: an independence Metropolis-Hastings chain over ``Theta``.

Proposals ``Theta~ ~ g`` do not depend on the chain state, so all of one MPC step's proposals are
drawn and rolled out in one batch first; the chain then runs over their costs. With target
``pi(Theta) ~ C(Theta)^-J`` the acceptance probability is::

    "correct":  rho_k = min{1, (C_{k-1} / C~)^J_k * g(Theta_{k-1}) / g(Theta~)}
    "printed":  rho_k = min{1, (C_{k-1} / C~)^J_k * g(Theta~) / g(Theta_{k-1})}     (Table 2 as printed)

They agree for a uniform ``g`` (the paper's case); for a non-uniform ``g`` only "correct" leaves
``pi`` invariant (the printed ratio has the proposal ratio inverted). Computed in log space. Costs
of 0 and infinity are handled explicitly: when both ``C_{k-1}`` and ``C~`` are infinite (or both 0)
the cost ratio is taken as 1, so the chain still moves by the proposal ratio; an infinite ``C~``
against a finite ``C_{k-1}`` is never accepted, a finite one against an infinite one always.
``J_k`` follows an annealing schedule; ``J = 1`` constant reproduces Table 2.

The best *state of the chain* is returned, by one of two rules (``best=``, :data:`BEST_RULES`):

    "first":  the lowest cost among the states ``Theta_0 .. Theta_K``, the earliest on ties
              (``Theta_0`` is the planner's warm start)
    "paper":  Table 2's ``j : C_j = min{C_1, .., C_maxsteps}``: the lowest cost among the states
              after step 0, the *latest* on ties

They differ when costs tie. Under the feasibility cost (12) every feasible candidate costs 1: with
"first" a feasible warm start (state 0) always wins, so the planner repeats its first plan for as
long as it stays feasible; with "paper" the applied plan is the last feasible state the chain
visited. Under (13) ties only come from the chain staying at one candidate, which "latest" and
"earliest" resolve to the same candidate; there "paper" only drops state 0 from the range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from .errors import ConfigError
from .modes import Acceptance, AnnealingKind, ChainBest, coerce_modes


@dataclass(frozen=True)
class AnnealingSchedule:
    """Exponent ``J_k`` of the target ``C^-J`` at chain step ``k`` of ``K``.

    kind: ``"constant"`` (``J_k = j_start``), ``"linear"`` (``j_start`` -> ``j_end``) or
    ``"geometric"`` (``j_start (j_end / j_start)^(k/K)``).
    """

    kind: AnnealingKind = AnnealingKind.CONSTANT
    j_start: float = 1.0
    j_end: float = 1.0

    def __post_init__(self) -> None:
        coerce_modes(self, "annealing ", kind=AnnealingKind)
        for name in ("j_start", "j_end"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"annealing {name} must be a positive number, got {v!r}")

    def exponents(self, n_steps: int) -> np.ndarray:
        frac = np.arange(n_steps) / max(1, n_steps - 1)
        if self.kind == "constant":
            return np.full(n_steps, float(self.j_start))
        if self.kind == "linear":
            return self.j_start + (self.j_end - self.j_start) * frac
        return self.j_start * (self.j_end / self.j_start) ** frac


#: the rules ``annealing_sampler(best=...)`` knows (module docstring; :class:`~nftorch.modes.ChainBest`)
BEST_RULES = ChainBest.choices()


class ChainResult(NamedTuple):
    """states: ``(K,)`` index of the candidate the chain is at after each step (step 0 = ``Theta_0``);
    accepted: ``(K,)`` bool (step 0 counts as accepted); best: candidate index of the best chain
    state; acceptance_rate: accepted moves / proposed moves."""

    states: np.ndarray
    accepted: np.ndarray
    best: int
    acceptance_rate: float


def log_cost_ratio(c_prev: float, c_new: float) -> float:
    """``log(C_{k-1} / C~)`` with the conventions for 0 and inf (module docstring)."""
    if c_prev == c_new:  # covers inf/inf and 0/0
        return 0.0
    if math.isinf(c_new) or c_prev == 0.0:
        return -math.inf
    if math.isinf(c_prev) or c_new == 0.0:
        return math.inf
    return math.log(c_prev) - math.log(c_new)


def annealing_sampler(
    costs: torch.Tensor | np.ndarray,
    log_g: torch.Tensor | np.ndarray,
    generator: torch.Generator,
    schedule: AnnealingSchedule = AnnealingSchedule(),
    acceptance: Acceptance | str = Acceptance.CORRECT,
    best: ChainBest | str = ChainBest.FIRST,
) -> ChainResult:
    """Run the chain over candidates ``0..K-1`` in order; candidate 0 is ``Theta_0``.

    Args:
        costs: ``(K,)`` costs ``C >= 0`` (inf allowed) of the candidates.
        log_g: ``(K,)`` proposal log-densities of the candidates.
        generator: source of the acceptance uniforms.
        schedule: the annealing schedule of ``J``.
        acceptance: ``"correct"`` or ``"printed"``.
        best: which state is returned as ``best``, ``"first"`` or ``"paper"`` (module docstring).
    """
    acceptance = Acceptance.coerce(acceptance, "acceptance")
    best = ChainBest.coerce(best, "best")
    c = np.asarray(torch.as_tensor(costs).detach().cpu().double())
    lg = np.asarray(torch.as_tensor(log_g).detach().cpu().double())
    if c.ndim != 1 or c.shape != lg.shape or c.size == 0:
        raise ConfigError(f"costs and log_g must be equal-length 1-D, got {c.shape} and {lg.shape}")
    if np.isnan(c).any() or (c < 0).any():
        raise ConfigError("costs must be >= 0 (inf allowed) and not NaN")
    n = c.size
    j = schedule.exponents(n)
    log_u = np.log(torch.rand(n, generator=generator, dtype=torch.float64).numpy())
    sign = 1.0 if acceptance == "correct" else -1.0
    states = np.zeros(n, dtype=np.int64)
    accepted = np.zeros(n, dtype=bool)
    accepted[0] = True
    cur = 0
    for k in range(1, n):
        if not math.isfinite(lg[k]):  # outside the support of g: cannot have been proposed
            states[k] = cur
            continue
        ratio = log_cost_ratio(c[cur], c[k])
        cost_term = 0.0 if ratio == 0.0 else j[k] * ratio
        log_rho = cost_term + sign * (lg[cur] - lg[k])  # lg[cur] is finite: cur was accepted
        if log_rho >= 0 or log_u[k] < log_rho:
            cur = k
            accepted[k] = True
        states[k] = cur
    chain_costs = c[states]
    if best == "paper" and n > 1:  # states 1..K, the latest of the lowest
        tail = chain_costs[1:]
        pick = 1 + int(np.flatnonzero(tail == tail.min())[-1])
    else:  # states 0..K, the earliest of the lowest
        pick = int(np.argmin(chain_costs))
    return ChainResult(states, accepted, int(states[pick]), float(accepted[1:].mean()) if n > 1 else 0.0)
