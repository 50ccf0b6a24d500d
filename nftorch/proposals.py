"""Proposal densities ``g(Theta)`` over the unit-cube goal parameters ``z`` ``(A, N, 2)``.

A proposal draws ``n`` independent candidates for the current planning context and returns the
log-density of each under itself; the annealing sampler needs ``log g`` for the acceptance ratio.
The registry ``PROPOSALS`` maps a name to a class; a new proposal is a class plus a line.
:class:`DefensiveMixture` mixes any proposal with the uniform one, ``g = (1 - w) g_base + w``, so
``g >= w`` everywhere on the cube (the chain can still reach every point, and importance ratios
stay bounded). A checkpoint path (``str``/``Path`` ending in ``.pt``) is a learned proposal
(:mod:`nftorch.learned_proposal`) mixed that way.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Protocol

import torch

from .errors import ConfigError


@dataclass
class PlanContext:
    """What a proposal may condition on: the state the MPC step plans from (internal units).

    Attributes:
        state: ``(A, 4)`` current states; active: ``(A,)`` bool; destinations: ``(A, 3)``;
        radii: ``(A,)``; horizon: ``N``; length_scale_nm: ``R``.
    """

    state: torch.Tensor
    active: torch.Tensor
    destinations: torch.Tensor
    radii: torch.Tensor
    horizon: int
    length_scale_nm: float


class Proposal(Protocol):
    name: str

    def sample(self, context: PlanContext, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` candidates ``z`` ``(n, A, N, 2)`` in ``[0, 1]`` and their ``log g`` ``(n,)``."""

    def log_prob(self, context: PlanContext, z: torch.Tensor) -> torch.Tensor:
        """``log g(z)`` ``(n,)`` of given candidates."""


class UniformProposal:
    """The paper's ``g``: every parameter uniform on ``[0, 1]`` (density 1, ``log g = 0``)."""

    name = "uniform"

    def sample(self, context: PlanContext, n: int, generator: torch.Generator):
        a = context.state.shape[0]
        dtype, device = context.state.dtype, context.state.device
        z = torch.rand(n, a, context.horizon, 2, generator=generator, dtype=dtype, device=device)
        return z, torch.zeros(n, dtype=dtype, device=device)

    def log_prob(self, context: PlanContext, z: torch.Tensor) -> torch.Tensor:
        inside = ((z >= 0) & (z <= 1)).flatten(1).all(-1)
        zero = torch.zeros(z.shape[0], dtype=z.dtype, device=z.device)
        return torch.where(inside, zero, torch.full_like(zero, float("-inf")))


class DefensiveMixture:
    """``g(z) = (1 - w) g_base(z) + w`` on the unit cube: per candidate, with probability ``w`` all of
    ``z`` is uniform, else it is drawn from ``base``; ``log g = logaddexp(log(1-w) + log g_base, log w)``.

    Args:
        base: a proposal (``sample``/``log_prob``).
        uniform_weight: ``w`` in ``[0, 1]`` (``1``: the uniform proposal, ``0``: ``base`` alone).
    """

    def __init__(self, base: Proposal, uniform_weight: float = 0.2):
        if isinstance(uniform_weight, bool) or not isinstance(uniform_weight, (int, float)) \
                or not 0.0 <= uniform_weight <= 1.0:
            raise ConfigError(f"uniform_weight must be in [0, 1], got {uniform_weight!r}")
        self.base, self.uniform_weight = base, float(uniform_weight)
        self.name = f"{getattr(base, 'name', 'custom')}+uniform({self.uniform_weight:g})"

    def sample(self, context: PlanContext, n: int, generator: torch.Generator):
        pick = torch.rand(n, generator=generator, dtype=torch.float64) < self.uniform_weight  # uniform rows
        n_uni = int(pick.sum())
        z_base, log_base = self.base.sample(context, n - n_uni, generator)
        z_uni, _ = UniformProposal().sample(context, n_uni, generator)
        z_uni = z_uni.to(z_base)
        z = z_base.new_empty((n,) + tuple(z_base.shape[1:]))
        lb = torch.empty(n, dtype=torch.float64, device=z.device)
        dev_pick = pick.to(z.device)
        z[~dev_pick], z[dev_pick] = z_base, z_uni
        lb[~dev_pick] = log_base.double()
        if n_uni:
            lb[dev_pick] = self.base.log_prob(context, z_uni).double()
        return z, self._mix(lb).to(z.dtype)

    def _mix(self, log_base: torch.Tensor) -> torch.Tensor:
        w = self.uniform_weight
        log_w = math.log(w) if w > 0 else -math.inf
        log_1mw = math.log1p(-w) if w < 1 else -math.inf
        return torch.logaddexp(log_1mw + log_base, torch.full_like(log_base, log_w))

    def log_prob(self, context: PlanContext, z: torch.Tensor) -> torch.Tensor:
        inside = ((z >= 0) & (z <= 1)).flatten(1).all(-1)
        lp = self._mix(self.base.log_prob(context, z).double())
        return torch.where(inside, lp, torch.full_like(lp, -math.inf)).to(z.dtype)


PROPOSALS: dict[str, type] = {"uniform": UniformProposal}


def make_proposal(spec) -> Proposal:
    """A proposal from a registered name, an object with ``sample``/``log_prob``, or a checkpoint path.

    A ``str`` or ``os.PathLike`` ending in ``.pt`` is loaded with
    :func:`nftorch.learned_proposal.load_proposal` (the learned proposal in a
    :class:`DefensiveMixture` with the uniform weight stored in the checkpoint, 0.2 if it has none;
    for another weight pass ``load_proposal(path, uniform_weight=w)`` as the spec); a missing, corrupt
    or mismatched file raises :class:`~nftorch.errors.CheckpointError` naming it.
    """
    if hasattr(spec, "sample") and hasattr(spec, "log_prob"):
        return spec
    if isinstance(spec, str) and spec in PROPOSALS:
        return PROPOSALS[spec]()
    if isinstance(spec, (str, os.PathLike)) and os.fspath(spec).endswith(".pt"):
        from .learned_proposal import load_proposal

        return load_proposal(spec)
    raise ConfigError(f"unknown proposal {spec!r}; known: {sorted(PROPOSALS)} or a checkpoint path ending in .pt")
