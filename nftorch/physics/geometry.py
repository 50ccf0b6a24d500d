"""Planar geometry: the length of ``(..., 2)`` vectors.

``torch.linalg.vector_norm(v, dim=-1)`` over a last dimension of 2 runs a general reduction kernel;
on the CPU it was 3-10x slower than the elementwise ``hypot`` of the two components, and in the
planner's costs it took 30 % of an MPC step at N = 30 (docs/performance.md).
"""

from __future__ import annotations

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
