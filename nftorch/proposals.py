"""Proposal densities ``g(Theta)`` over the unit-cube goal parameters ``z`` ``(A, N, 2)``.

A proposal draws ``n`` independent candidates for the current planning context and returns the
log-density of each under itself; the annealing sampler needs ``log g`` for the acceptance ratio.
The registry ``PROPOSALS`` maps a name to a class; a new proposal is a class plus a line
(:func:`register_proposal`). :class:`DefensiveMixture` mixes any proposal with the uniform one,
``g = (1 - w) g_base + w``, so ``g >= w`` everywhere on the cube (the chain can still reach every
point, and importance ratios stay bounded). A file path is loaded by the loader registered for its
suffix (:func:`register_proposal_loader`): :mod:`nftorch.learned_proposal` registers ``.pt``, a
learned proposal: the local proposal with a learned redraw kernel (the default planner's) or a
learned density mixed that way (the paper planner's). :class:`LocalProposal` is written as
:meth:`~LocalProposal.start` (anchors, which aircraft redraw) and :meth:`~LocalProposal.redraw_kernel`
(where a redrawn plan goes), so a subclass can replace the kernel alone.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Callable, Protocol

import torch

from .errors import ConfigError


@dataclass
class PlanContext:
    """What a proposal may condition on: the state the MPC step plans from (internal units).

    Attributes:
        state: ``(A, 4)`` current states; active: ``(A,)`` bool; destinations: ``(A, 3)``;
        radii: ``(A,)``; horizon: ``N``; length_scale_nm: ``R``.
        anchors: ``(M, A, N, 2)`` reference plans (the warm start, the direct plan), or None;
        involved: ``(A,)`` bool, aircraft in a predicted encounter under the anchors, or None
        (both filled by the planner for proposals with ``needs_anchors = True``).
    """

    state: torch.Tensor
    active: torch.Tensor
    destinations: torch.Tensor
    radii: torch.Tensor
    horizon: int
    length_scale_nm: float
    anchors: torch.Tensor | None = None
    involved: torch.Tensor | None = None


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


class LocalProposal:
    """Perturb only the aircraft in an encounter: a random local search around reference plans.

    Each candidate starts from one of the context's ``anchors`` (chosen uniformly per aircraft:
    the warm start or a direct plan) and redraws the whole plan of each *involved* aircraft with
    probability ``p_involved`` (at least one per candidate) and of each other flying aircraft with
    probability ``p_other``; a redrawn plan is, with equal probability, the anchor moved by a
    Gaussian step of standard deviation 0.05 or 0.15 (clipped to the cube), or uniform on the cube. An aircraft in no predicted encounter thus
    keeps a reference plan in most candidates, so the no-conflict plan is among them exactly.

    It has no density (point masses at the anchors): use it with ``MPCConfig(select="candidate")``
    (the lowest-cost candidate), not with Table 2's chain; ``log g`` is returned as 0.
    """

    name = "local"
    needs_anchors = True

    def __init__(self, p_involved: float = 0.2, p_other: float = 0.02):
        for v, nm in ((p_involved, "p_involved"), (p_other, "p_other")):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise ConfigError(f"local proposal {nm} must be in [0, 1], got {v!r}")
        self.p_involved, self.p_other = float(p_involved), float(p_other)

    def sample(self, context: PlanContext, n: int, generator: torch.Generator):
        z, redraw = self.start(context, n, generator)
        fresh = self.redraw_kernel(context, z, redraw, generator)
        z = torch.where(redraw[..., None, None], fresh, z)
        return z, torch.zeros(n, dtype=z.dtype, device=z.device)

    def start(self, context: PlanContext, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """The candidates before any redraw, ``z`` ``(n, A, N, 2)`` (each aircraft an anchor's plan),
        and which aircraft each redraws, ``(n, A)`` bool."""
        if context.anchors is None or context.involved is None:
            raise ConfigError("the local proposal needs the planner's anchors (PlanContext.anchors/involved)")
        anchors = context.anchors  # (M, A, N, 2)
        m, a = anchors.shape[:2]
        dtype, device = context.state.dtype, context.state.device
        pick = torch.randint(m, (n, a), generator=generator, device=device)
        z = anchors.to(dtype)[pick, torch.arange(a, device=device)]  # (n, A, N, 2)
        involved = context.involved.to(device) & context.active.to(device)
        p = torch.where(involved, self.p_involved, self.p_other).to(dtype)
        redraw = torch.rand(n, a, generator=generator, dtype=dtype, device=device) < p
        if bool(involved.any()):  # at least one involved aircraft redrawn in every candidate
            idx = involved.nonzero().flatten()
            forced = idx[torch.randint(len(idx), (n,), generator=generator, device=device)]
            redraw[torch.arange(n, device=device), forced] = True
        return z, redraw

    def redraw_kernel(self, context: PlanContext, z: torch.Tensor, redraw: torch.Tensor,
                      generator: torch.Generator) -> torch.Tensor:
        """A redrawn plan for every aircraft of every candidate ``z`` ``(n, A, N, 2)`` (the caller
        keeps those of ``redraw``): uniform on the cube, or the anchor moved by a Gaussian step of a
        random scale (0.05 or 0.15), with equal probability."""
        dtype, device = z.dtype, z.device
        n, a = z.shape[:2]
        scale = torch.tensor((0.05, 0.15, math.inf), dtype=dtype, device=device)
        scale = scale[torch.randint(3, (n, a, 1, 1), generator=generator, device=device)]
        step = torch.randn(z.shape, generator=generator, dtype=dtype, device=device) * scale
        uniform = torch.rand(z.shape, generator=generator, dtype=dtype, device=device)
        return torch.where(torch.isinf(scale), uniform, (z + step.nan_to_num(0.0)).clamp(0.0, 1.0))

    def log_prob(self, context: PlanContext, z: torch.Tensor) -> torch.Tensor:
        return torch.zeros(z.shape[0], dtype=z.dtype, device=z.device)


PROPOSALS: dict[str, type] = {}
#: file suffix -> ``loader(path) -> Proposal`` (``.pt``: registered by :mod:`nftorch.learned_proposal`)
PROPOSAL_LOADERS: dict[str, Callable[[str | os.PathLike], Proposal]] = {}


def register_proposal(cls):
    """Add a proposal class to :data:`PROPOSALS` under ``cls.name`` (usable as a decorator)."""
    PROPOSALS[cls.name] = cls
    return cls


def register_proposal_loader(suffix: str, loader: Callable[[str | os.PathLike], Proposal]) -> None:
    """Make :func:`make_proposal` load paths ending in ``suffix`` (e.g. ``".pt"``) with ``loader``."""
    PROPOSAL_LOADERS[suffix] = loader


register_proposal(UniformProposal)
register_proposal(LocalProposal)


def make_proposal(spec, config=None) -> Proposal:
    """A proposal from a registered name, an object with ``sample``/``log_prob``, or a file path.

    With ``config`` (an :class:`~nftorch.planner.MPCConfig`), a proposal that knows the planner it
    was trained for (``check_config``, a learned checkpoint's) refuses another planner or goal
    domain with a one-line :class:`~nftorch.errors.ConfigError`.

    A ``str`` or ``os.PathLike`` ending in a registered suffix is loaded by its loader: ``.pt`` by
    :func:`nftorch.learned_proposal.load_proposal` (by the checkpoint's kind: the default planner's
    local search with the learned redraw kernel, or the paper planner's learned density in a
    :class:`DefensiveMixture` with the uniform proposal; for other weights pass
    ``load_proposal(path, ...)`` as the spec); a missing, corrupt or mismatched file raises
    :class:`~nftorch.errors.CheckpointError` naming it.
    """
    proposal = _build_proposal(spec)
    check = getattr(proposal, "check_config", None)
    if config is not None and callable(check):
        check(config)
    return proposal


def _build_proposal(spec) -> Proposal:
    if hasattr(spec, "sample") and hasattr(spec, "log_prob"):
        return spec
    if isinstance(spec, str) and spec in PROPOSALS:
        return PROPOSALS[spec]()
    if isinstance(spec, (str, os.PathLike)):
        path = os.fspath(spec)
        for suffix, loader in PROPOSAL_LOADERS.items():
            if path.endswith(suffix):
                return loader(spec)
    files = " or a path ending in " + "/".join(sorted(PROPOSAL_LOADERS)) if PROPOSAL_LOADERS else ""
    raise ConfigError(f"unknown proposal {spec!r}; known: {sorted(PROPOSALS)}{files}")
