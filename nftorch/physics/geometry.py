"""Planar geometry: lengths of ``(..., 2)`` vectors, distances between aircraft.

``torch.linalg.vector_norm(v, dim=-1)`` over a last dimension of 2 runs a general reduction kernel;
on the CPU it was 3-10x slower than the elementwise ``hypot`` of the two components, and in the
planner's costs it took 30 % of an MPC step at N = 30 (docs/performance.md).
"""

from __future__ import annotations

import math

import torch


def planar_norm(v: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` -> ``(...)`` Euclidean length, ``hypot(v[..., 0], v[..., 1])``."""
    return torch.hypot(v[..., 0], v[..., 1])


def step_lengths(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(..., K + 1)`` coordinates -> ``(..., K)`` lengths of the successive steps of the polyline."""
    return torch.hypot(x[..., 1:] - x[..., :-1], y[..., 1:] - y[..., :-1])


def pairwise_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(..., A, K)`` coordinates -> ``(..., A, A, K)`` distances between every two points of a sample."""
    return torch.hypot(x.unsqueeze(-2) - x.unsqueeze(-3), y.unsqueeze(-2) - y.unsqueeze(-3))


def masked_pairwise_distances(x: torch.Tensor, y: torch.Tensor, active: torch.Tensor, *,
                              differentiable: bool = False) -> torch.Tensor:
    """Distances between the aircraft flying at each sample, the others masked.

    Args:
        x, y: ``(..., A, T)`` coordinates of ``A`` aircraft at ``T`` samples (any length unit).
        active: ``(..., A, T)`` bool, aircraft flying at the sample.
        differentiable: compute the distance as the root of ``dx^2 + dy^2`` with the diagonal set to
            1 and clamped at 1e-12 before the root, so that its gradient is finite everywhere: the
            gradient of ``hypot`` (and of a plain root) is NaN at a zero distance, always met on the
            diagonal, and masking the value afterwards does not remove it (``0 * NaN``). Otherwise
            ``hypot`` (:func:`pairwise_distances`), faster; the two can differ in the last bit.

    Returns:
        ``(..., A, A, T)``: ``[..., i, j, t]`` the distance between ``i`` and ``j`` at sample ``t``,
        ``+inf`` where ``i == j`` or either of them is not flying.
    """
    n = x.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=x.device).unsqueeze(-1)  # (A, A, 1)
    if differentiable:
        dx, dy = x.unsqueeze(-2) - x.unsqueeze(-3), y.unsqueeze(-2) - y.unsqueeze(-3)
        dist2 = dx.square() + dy.square()
        dist = torch.sqrt(torch.where(eye, torch.ones_like(dist2), dist2).clamp_min(1e-12))
    else:
        dist = pairwise_distances(x, y)
    both = active.unsqueeze(-2) & active.unsqueeze(-3)
    return torch.where(both & ~eye, dist, torch.full_like(dist, math.inf))
