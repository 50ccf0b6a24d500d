"""Near pairs: the aircraft pairs whose terms can be nonzero over a chunk of substeps.

With the "sensing" coupling a pair's factor is ``b_ij = tanh(beta_ij / d_s^2)``, and ``tanh`` is
*exactly* 1 in floating point beyond a point ``x_one`` of its argument (about 9.0 in float32, 19.1
in float64; :func:`tanh_one`): a pair farther apart than ``sqrt((r_i + r_j)^2 + x_one d_s^2)`` (about
12 nm in float32 with 2.5 nm radii and the default 3.5 nm ``d_s``) contributes exactly nothing to
either aircraft's field or its gradient. An aircraft moves at most ``v_max dt`` a substep, so a pair
farther apart than that distance plus ``2 n v_max dt`` at the start of ``n`` substeps stays out of
reach for all of them. :func:`near_pairs` lists, once per chunk, the pairs closer than that in any
candidate; the field then evaluates its pair terms on those ``(P, B)`` pairs only and adds them up
per aircraft (:func:`nftorch.physics.field.field_components`), instead of on all ``(A, A, B)``.
The sums are the same up to floating-point summation order.

The rollout uses it where the bound ``v_max`` is known: a vehicle that holds its speed range (no
aircraft unheld, no wind), in the plain evaluation (the hand-written backward keeps the dense pairs).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import torch


class PairList(NamedTuple):
    """Ordered pairs ``(i, j)``, ``i != j``, each ``(P,)`` long, and ``offset`` ``(P, 1)`` the pairs'
    ``-(r_i + r_j)^2 / d_s^2`` (the field's ``pair_offset``)."""

    i: torch.Tensor
    j: torch.Tensor
    offset: torch.Tensor


@lru_cache(maxsize=None)
def tanh_one(dtype: torch.dtype) -> float:
    """The smallest ``x`` on a 1/64 grid from which ``torch.tanh`` is exactly 1 in ``dtype`` (checked
    on a vector, the kernel the rollout uses), plus one grid step."""
    grid = torch.arange(0, 64 * 64, dtype=torch.float64) / 64.0
    one = torch.tanh(grid.to(dtype)) == 1.0
    first = int(torch.nonzero(one)[0]) if bool(one.any()) else len(grid) - 1
    if not bool(one[first:].all()):
        raise RuntimeError(f"tanh in {dtype} is not monotone at 1 on the grid")
    return float(grid[first]) + 1.0 / 64.0


def near_pairs(px: torch.Tensor, py: torch.Tensor, pair_offset: torch.Tensor, reach: float) -> PairList:
    """The pairs of ``(A, B)`` positions ``px, py`` closer than ``reach`` in any candidate (the
    diagonal excluded), with their entries of the field's ``pair_offset`` ``(A, A, 1)``."""
    dx = px.unsqueeze(1) - px.unsqueeze(0)
    dy = py.unsqueeze(1) - py.unsqueeze(0)
    close = (torch.addcmul(dx * dx, dy, dy) < reach * reach).any(-1)
    close.fill_diagonal_(False)
    i, j = torch.nonzero(close, as_tuple=True)
    return PairList(i, j, pair_offset[i, j])


def pair_reach(radii: torch.Tensor, sensing_range: float, dtype: torch.dtype) -> float:
    """The distance beyond which a pair's sensing factor is exactly 1 in ``dtype`` (internal units)."""
    reach = 2.0 * float(radii.max()) if radii.numel() else 0.0
    return math.sqrt(reach * reach + tanh_one(dtype) * sensing_range**2)
