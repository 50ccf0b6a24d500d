"""Proposal densities ``g(Theta)`` over the unit-cube goal parameters ``z`` ``(A, N, 2)``.

A proposal draws ``n`` independent candidates for the current planning context and returns the
log-density of each under itself; the annealing sampler needs ``log g`` for the acceptance ratio.
The registry ``PROPOSALS`` maps a name to a class; a new proposal is a class plus a line.
"""

from __future__ import annotations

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


PROPOSALS: dict[str, type] = {"uniform": UniformProposal}


def make_proposal(spec) -> Proposal:
    """A proposal from a registered name, an object with ``sample``/``log_prob``, or a checkpoint path."""
    if hasattr(spec, "sample") and hasattr(spec, "log_prob"):
        return spec
    if isinstance(spec, str) and spec in PROPOSALS:
        return PROPOSALS[spec]()
    raise ConfigError(f"unknown proposal {spec!r}; known: {sorted(PROPOSALS)}")
