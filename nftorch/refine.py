"""Gradient refinement: backpropagate a softened cost through the differentiable rollout.

After the annealing sampler, the ``top_k`` best sampled goal sequences are refined by a few
optimiser steps on a smooth surrogate of the hard cost, batched over the ``top_k``. The goals stay
in the compact domain by reparameterisation, ``z = sigmoid(w)``. The step is *safeguarded*: every
refined plan is scored with the hard cost and replaces its sampled origin only if it is not worse,
so refinement can never make an MPC step's plan worse under the true cost.

Softened costs (``soft_cost``), with temperatures in :class:`SoftCostTemps`::

    envelope     sum over flying substeps of  w_u * hinge_tau_u(lo - u) + w_u * hinge_tau_u(u - hi)   (kt min)
    separation   sum over flying pairs/substeps  w_sep * hinge_tau_d(r_i + r_j + margin - d_ij)       (nm min)
    turn rate    w_omega * hinge(|omega| - limit)                                   (if a limit is set)
    (12)         1 + barrier
    (13)         sum_i D(i) + barrier
    (14)         sum_i D(i) (prod_j absh_tau(dtheta_ij) (+ eps))^(1/N) + barrier

``hinge_tau`` is the Huber hinge: 0 for ``x <= 0``, ``x^2 / (2 tau)`` up to ``tau``, ``x - tau/2``
beyond: C1 and *exactly zero inside the constraint set*, so the surrogate equals the hard cost on
feasible trajectories that keep a margin (the finite barrier replaces the infinity elsewhere).
``absh_tau`` is the Huber absolute value, equal to ``|x|`` for ``|x| >= tau``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Callable

import torch

from .costs import CostContext, CostEval, DetourCost, detours_nm, final_distances_nm, heading_changes
from .errors import ConfigError
from .rollout import Trajectory


@dataclass(frozen=True)
class SoftCostTemps:
    """Temperatures and weights of the softened costs.

    tau_speed_kt: hinge width of the envelope penalty; w_speed: weight per kt-minute.
    tau_sep_nm / margin_nm / w_sep: separation hinge width, extra margin beyond r_i + r_j, weight
    per nm-minute. tau_theta_rad: Huber width of |dtheta|. w_turn: weight per rad-minute over the
    turn-rate limit.
    """

    tau_speed_kt: float = 5.0
    w_speed: float = 10.0
    tau_sep_nm: float = 1.0
    margin_nm: float = 1.0
    w_sep: float = 1000.0
    tau_theta_rad: float = math.radians(0.5)
    w_turn: float = 1000.0


@dataclass(frozen=True)
class RefineConfig:
    """Refinement settings (``steps = 0`` disables refinement).

    steps: optimiser steps; lr: learning rate in the unconstrained ``w = logit(z)`` space;
    top_k: how many of the best sampled candidates are refined (batched); optimizer: ``adam`` or
    ``lbfgs``; temps: the surrogate's temperatures.
    """

    steps: int = 0
    lr: float = 0.3
    top_k: int = 4
    optimizer: str = "adam"
    temps: SoftCostTemps = field(default_factory=SoftCostTemps)

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or not (0 <= self.steps <= 10_000):
            raise ConfigError(f"refine steps must be an integer in [0, 10000], got {self.steps!r}")
        if isinstance(self.top_k, bool) or not isinstance(self.top_k, int) or self.top_k < 1:
            raise ConfigError(f"refine top_k must be a positive integer, got {self.top_k!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and 0 < self.lr <= 100):
            raise ConfigError(f"refine lr must be in (0, 100], got {self.lr!r}")
        if self.optimizer not in ("adam", "lbfgs"):
            raise ConfigError(f"refine optimizer must be 'adam' or 'lbfgs', got {self.optimizer!r}")


def hinge(x: torch.Tensor, tau: float) -> torch.Tensor:
    """Huber hinge: 0 for x <= 0, x^2/(2 tau) on (0, tau), x - tau/2 beyond (C1)."""
    pos = x.clamp_min(0.0)
    return torch.where(pos < tau, pos * pos / (2.0 * tau), pos - 0.5 * tau)


def huber_abs(x: torch.Tensor, tau: float) -> torch.Tensor:
    """Huber absolute value: |x| for |x| >= tau, x^2/(2 tau) + tau/2 inside (C1, >= tau/2)."""
    a = x.abs()
    return torch.where(a >= tau, a, x * x / (2.0 * tau) + 0.5 * tau)


def soft_barrier(traj: Trajectory, ctx: CostContext, temps: SoftCostTemps) -> torch.Tensor:
    """``(B,)`` smooth constraint penalty, exactly 0 on trajectories feasible with margin."""
    flying = traj.active[:, :, :-1]
    speed = traj.speeds_kt[:, :, 1:]
    lo, hi = ctx.speed_limits_kt
    pen = hinge(lo - speed, temps.tau_speed_kt) + hinge(speed - hi, temps.tau_speed_kt)
    total = temps.w_speed * torch.where(flying, pen, torch.zeros_like(pen)).sum((1, 2)) * traj.dt
    if ctx.turn_rate_limit is not None:
        over = hinge(traj.inputs[..., 1].abs() - ctx.turn_rate_limit, 1e-3)
        total = total + temps.w_turn * torch.where(flying, over, torch.zeros_like(over)).sum((1, 2)) * traj.dt
    n = traj.states.shape[1]
    if ctx.check_separation and n > 1:
        pos = traj.positions_nm[:, :, 1:]
        dist2 = (pos.unsqueeze(2) - pos.unsqueeze(1)).square().sum(-1)  # (B, A, A, K)
        eye = torch.eye(n, dtype=torch.bool, device=pos.device).unsqueeze(-1)
        dist = torch.sqrt(torch.where(eye, torch.ones_like(dist2), dist2).clamp_min(1e-12))
        limit = (ctx.radii_nm.unsqueeze(0) + ctx.radii_nm.unsqueeze(1)).to(dist).unsqueeze(-1) + temps.margin_nm
        both = flying.unsqueeze(2) & flying.unsqueeze(1) & ~eye
        pen = hinge(limit - dist, temps.tau_sep_nm)
        total = total + temps.w_sep * torch.where(both, pen, torch.zeros_like(pen)).sum((1, 2, 3)) * traj.dt / 2
    return total


def _soft_feasibility(traj, ctx, temps):
    return torch.ones(traj.states.shape[0], dtype=traj.states.dtype, device=traj.states.device)


def _soft_distance(traj, ctx, temps):
    return final_distances_nm(traj, ctx).sum(-1)


def _soft_straightness(eps_theta: float):
    def perf(traj, ctx, temps):
        dtheta = huber_abs(heading_changes(traj), temps.tau_theta_rad) + eps_theta
        geo = torch.exp(torch.log(dtheta).mean(-1))
        return (final_distances_nm(traj, ctx) * geo).sum(-1)

    return perf


#: cost name -> smooth performance term of its surrogate (the barrier is added to all)
SOFT_PERFORMANCE: dict[str, Callable[[Trajectory, CostContext, SoftCostTemps], torch.Tensor]] = {
    "feasibility": _soft_feasibility,
    "distance": _soft_distance,
    "straightness": _soft_straightness(0.0),
    "straightness-reg": _soft_straightness(math.radians(1.0)),
    "detour": lambda traj, ctx, temps: (final_distances_nm(traj, ctx).sum(-1)
                                        + DetourCost.detour_weight * detours_nm(traj, ctx).sum(-1)),
}


def soft_cost(name: str, traj: Trajectory, ctx: CostContext, temps: SoftCostTemps = SoftCostTemps()) -> torch.Tensor:
    """``(B,)`` the softened version of cost ``name``: smooth performance plus finite barrier."""
    try:
        perf = SOFT_PERFORMANCE[name]
    except KeyError:
        raise ConfigError(f"cost {name!r} has no softened surrogate; add one to SOFT_PERFORMANCE") from None
    return perf(traj, ctx, temps) + soft_barrier(traj, ctx, temps)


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
        better = (value < self.value) | ((value == self.value) & (violation < self.violation))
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
