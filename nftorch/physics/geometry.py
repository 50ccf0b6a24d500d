"""Planar geometry: lengths of ``(..., 2)`` vectors, distances between aircraft, turning circles.

``torch.linalg.vector_norm(v, dim=-1)`` over a last dimension of 2 runs a general reduction kernel;
on the CPU it was 3-10x slower than the elementwise ``hypot`` of the two components, and in the
planner's costs it took 30 % of an MPC step at N = 30 (docs/performance.md).
"""

from __future__ import annotations

import math

import torch


class _Hypot(torch.autograd.Function):
    """``hypot`` whose gradient at ``(0, 0)`` is 0 instead of NaN (see :func:`hypot`)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        r = torch.hypot(x, y)
        ctx.save_for_backward(x, y, r)
        return r

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, y, r = ctx.saved_tensors
        scale = torch.where(r > 0, grad / torch.where(r > 0, r, torch.ones_like(r)), torch.zeros_like(r))
        return _unbroadcast(scale * x, x.shape), _unbroadcast(scale * y, y.shape)


def _unbroadcast(g: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Sum ``g`` over the dimensions broadcast to reach it from ``shape``."""
    while g.dim() > len(shape):
        g = g.sum(0)
    for d, n in enumerate(shape):
        if n == 1 and g.shape[d] != 1:
            g = g.sum(d, keepdim=True)
    return g


def hypot(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``torch.hypot(x, y)``, the same values, with a finite gradient everywhere.

    ``torch.hypot``'s gradient ``(x, y) / r`` is NaN at ``x = y = 0``: a frozen (arrived) aircraft's
    zero-length steps, or a pair of pushes that cancel exactly. Masking the value afterwards does not
    remove it (``0 * NaN``). Here the gradient there is 0, the minimum-norm subgradient of the cone;
    everywhere else it is ``hypot``'s. Without autograd (the planner's candidate rollouts, the hard
    costs) it is ``torch.hypot`` itself, with no overhead.
    """
    if torch.is_grad_enabled() and (x.requires_grad or y.requires_grad):
        return _Hypot.apply(x, y)
    return torch.hypot(x, y)


def planar_norm(v: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` -> ``(...)`` Euclidean length, ``hypot(v[..., 0], v[..., 1])`` (:func:`hypot`)."""
    return hypot(v[..., 0], v[..., 1])


def step_lengths(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(..., K + 1)`` coordinates -> ``(..., K)`` lengths of the successive steps of the polyline
    (:func:`hypot`: a zero-length step, e.g. of an arrived aircraft, has a zero gradient)."""
    return hypot(x[..., 1:] - x[..., :-1], y[..., 1:] - y[..., :-1])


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


def inside_turning_circle(distance: torch.Tensor, sin_error: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Does a point lie strictly inside one of the two turning circles of an aircraft?

    Args (broadcast together, any shape, one length unit): ``distance`` ``d`` of the point from the
    aircraft, ``sin_error`` the sine of its bearing off the heading ``e``, ``radius`` ``R`` of the
    aircraft's tightest turn (:func:`~nftorch.physics.dynamics.turn_radius`). The test is homogeneous,
    so ``d`` and ``sin e`` may both be scaled by ``d``: ``(d^2, d sin e)``, where ``d sin e`` is the
    cross product of the unit heading with the point's offset, needs no angle.

    Returns:
        bool, ``d < 2 R |sin e|``.

    In the aircraft's frame (heading along +x) the circles are centred abeam at ``c = (0, +-R)``. The
    point ``p = d (cos e, sin e)`` lies inside one of them iff ``|p - c|^2 < R^2`` for one sign, i.e.
    ``d^2 - 2 R d sin e < 0`` or ``d^2 + 2 R d sin e < 0``, i.e. ``d^2 < 2 R d |sin e|``: for ``d > 0``,
    ``d < 2 R |sin e|`` at every bearing, behind the aircraft (``|e| > 90`` deg) included. The aircraft
    itself (``d = 0``) lies on both circles, not inside: so says the scaled form; the plain one, given a
    bearing there, says inside unless ``sin e = 0``. No turn reaches a point inside a circle; a turn
    and a straight line reach any other.
    """
    return distance < 2.0 * radius * sin_error.abs()
