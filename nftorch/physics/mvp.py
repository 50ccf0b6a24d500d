"""Modified Voltage Potential (MVP) conflict resolution on state (ADS-B) information, batched.

The resolution of BlueSky's MVP resolver (TU Delft, ``bluesky/traffic/asas/mvp.py``, ``MVP.MVP``
and ``MVP.resolve``, horizontal part, no priority rules; its state-based conflict detection
``bluesky/traffic/asas/statebased.py``), read at commit 22fdf9e3 of TUDelft-CNS-ATM/bluesky, on
every ordered pair ``(i, j)`` of aircraft both flying, ``j`` within the sensing range of ``i``::

    d     = q_j - q_i,   v = v_j - v_i                       intruder relative to ownship
    tcpa  = -(d . v) / |v|^2                                   time to the closest point of approach
    dcpa  = d + v tcpa,  D = |dcpa|                            intruder at CPA, relative; its distance
    R     = r_i + r_j + margin                                 resolution zone
    t_in, t_out = tcpa -+ sqrt(R^2 - D^2) / |v|                entering and leaving the zone
    conflict_ij = D < R  and  t_in < T  and  t_out > 0         (T the look-ahead)
    dv_i  = - sum_j conflict_ij  s_ij  dcpa_ij / (D_ij |tcpa_ij|)
    s_ij  = R / cos(asin(R / |d|) - asin(D / |d|)) - D         if R < |d| (outside the zone)
          = R - D                                              inside it (a loss of separation)

``dv_i`` is the velocity change that moves the ownship's CPA with each intruder out to the edge of
the zone in the time left to it (``s`` corrects the straight push ``R - D`` for the CPA of a
relative track that must graze the zone's tangent, BlueSky's "erratum" factor). Both aircraft of a
pair see each other and each takes the whole push, as BlueSky does with ADS-B on (the combined
manoeuvre resolves the conflict twice over). A head-on pair (``D`` below ``1e-3 R``, BlueSky's 10 m
at 5 nm) has no CPA direction: ``dcpa`` is taken perpendicular to ``d`` at that length,
``[d_y, -d_x] D / |d|``, so that both aircraft turn to their left (as BlueSky's do); inside the zone
its push is ``R`` (BlueSky: ``R`` minus the sub-10 m ``D``). ``|tcpa|`` is
floored at ``1e-3 T`` (a pair flying parallel at the same velocity has ``tcpa = 0``).

Differences from BlueSky: the zone radius is ``r_i + r_j + margin`` (BlueSky: the larger
separation minimum times ``resofach = 1.01``) and is used for detection too (BlueSky detects on the
separation minimum and resolves on the enlarged zone); only intruders within ``sensing_range`` are
seen (ADS-B reception; BlueSky sees all traffic).

Evaluation: the rule is sparse, a few conflicting pairs among ``A^2`` per candidate, so it is
evaluated on culled lists of unordered pairs ``i < j`` (:func:`mvp_components`, aircraft-first
``(A, B)`` components as the substep holds them): aircraft pairs whose bounding boxes over the
batch are farther apart than the sensing range are dropped at the ``(A, A)`` level, then the pairs
``(i, j, b)`` within the range with both flying are listed, their CPA tested, and only the conflicts
get the push. The push of ``j`` on ``i`` is exactly the negative of that of ``i`` on ``j`` (every
quantity of the rule is even or odd in ``(d, v)``), so each unordered pair is computed once and
scattered to both. Per pair, the arithmetic is the formula above as written (the same operations in
the same order); only the order in which an aircraft's pair pushes are summed may differ from a
dense sum over ``j`` (three or more conflicts of one aircraft: a float rounding).

Units: any consistent ones, e.g. positions in nm, velocities in nm/min, look-ahead in minutes; the
on-board backup (:mod:`nftorch.physics.backup`) calls it in internal units (lengths normalised by the
workspace radius, time in minutes).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

#: a CPA closer than this fraction of the zone radius is a head-on pair (BlueSky: 10 m at 5 nm)
HEAD_ON_FRACTION = 1e-3
#: ``|tcpa|`` is floored at this fraction of the look-ahead
TCPA_FLOOR_FRACTION = 1e-3
#: relative slack of the culls of :func:`mvp_components` over the rule's own tests (they only cull:
#: a pair they keep is then tested exactly)
_CULL_SLACK = 1e-3


class MVPResolution(NamedTuple):
    """What :func:`mvp_resolution` returns.

    dv: ``(..., A, 2)`` each aircraft's resolution velocity change (units of the velocities given),
        0 where it has no conflict.
    conflict: ``(..., A)`` bool, the aircraft has at least one conflict.
    pairs: ``(..., A, A)`` bool, ``pairs[..., i, j]``: ``i`` sees a conflict with ``j``.
    push_total: ``(..., A)`` the sum of the magnitudes of each aircraft's pair pushes,
        ``sum_j conflict_ij s_ij / |tcpa_ij|`` (``|dv|`` where they do not cancel).
    """

    dv: torch.Tensor
    conflict: torch.Tensor
    pairs: torch.Tensor
    push_total: torch.Tensor


class MVPComponents(NamedTuple):
    """What :func:`mvp_components` returns, aircraft first.

    dvx, dvy: ``(A, B)`` each aircraft's resolution velocity change, 0 where it has no conflict.
    conflict: ``(A, B)`` bool, the aircraft has at least one conflict.
    push_total: ``(A, B)`` ``sum_j conflict_ij s_ij / |tcpa_ij|``.
    pair_i, pair_j, pair_b: ``(K,)`` the conflicts as unordered pairs ``i < j`` of candidate ``b``.
    """

    dvx: torch.Tensor
    dvy: torch.Tensor
    conflict: torch.Tensor
    push_total: torch.Tensor
    pair_i: torch.Tensor
    pair_j: torch.Tensor
    pair_b: torch.Tensor


def mvp_resolution(
    pos: torch.Tensor,
    vel: torch.Tensor,
    active: torch.Tensor | None,
    radii: torch.Tensor,
    *,
    look_ahead: float,
    margin: float,
    sensing_range: float,
) -> MVPResolution:
    """MVP resolution velocity changes of every aircraft (module docstring).

    Args:
        pos: ``(..., A, 2)`` positions.
        vel: ``(..., A, 2)`` velocities (ground velocities, as ADS-B reports them).
        active: ``(..., A)`` bool, aircraft flying (the others neither see nor are seen), or None.
        radii: ``(A,)`` protected radii ``r_i``: separation is lost when ``|q_i - q_j| < r_i + r_j``.
        look_ahead: ``T``, the detection horizon (time unit of the velocities).
        margin: added to ``r_i + r_j`` for the resolution zone (length unit of the positions).
        sensing_range: an aircraft sees the others within this distance of it (ADS-B, 40 nm).

    Returns:
        :class:`MVPResolution` ``(dv (..., A, 2), conflict (..., A), pairs (..., A, A), push_total (..., A))``.
    """
    lead, n = pos.shape[:-2], pos.shape[-2]
    flat_pos, flat_vel = pos.reshape(-1, n, 2).transpose(0, 1), vel.reshape(-1, n, 2).transpose(0, 1)  # (A, B, 2)
    flat_active = None if active is None else active.reshape(-1, n).t()
    res = mvp_components(flat_pos[..., 0], flat_pos[..., 1], flat_vel[..., 0], flat_vel[..., 1], flat_active, radii,
                         look_ahead=look_ahead, margin=margin, sensing_range=sensing_range)
    pairs = torch.zeros(flat_pos.shape[1], n, n, dtype=torch.bool, device=pos.device)
    pairs[res.pair_b, res.pair_i, res.pair_j] = True
    pairs[res.pair_b, res.pair_j, res.pair_i] = True

    def back(t: torch.Tensor) -> torch.Tensor:  # (A, B) -> (..., A)
        return t.t().reshape(*lead, n)

    return MVPResolution(torch.stack((back(res.dvx), back(res.dvy)), -1), back(res.conflict),
                         pairs.reshape(*lead, n, n), back(res.push_total))


def mvp_components(
    x: torch.Tensor,
    y: torch.Tensor,
    vx: torch.Tensor,
    vy: torch.Tensor,
    active: torch.Tensor | None,
    radii: torch.Tensor,
    *,
    look_ahead: float,
    margin: float,
    sensing_range: float,
) -> MVPComponents:
    """:func:`mvp_resolution` on aircraft-first components: ``x, y, vx, vy`` and ``active`` (or None)
    each ``(A, B)``, ``radii`` ``(A,)``; evaluated on culled pair lists (module docstring).

    Differentiable in the positions and velocities (the culls only choose the pairs). The culls are
    data-dependent (``nonzero``, and an early return when no pair is left): free on the CPU, a
    synchronisation each on a GPU."""
    n, batch = x.shape
    if active is not None and bool(active.all()):
        active = None  # everyone flying: no (P, B) flying test
    comps = torch.stack((x, y, vx, vy))  # (4, A, B)
    pi, pj = _near_aircraft_pairs(comps[:2], active, sensing_range)  # (P,) aircraft pairs i < j
    if pi.numel() == 0:
        return _no_conflict(x, pi)
    zone_p = (radii.index_select(0, pi) + radii.index_select(0, pj)) + margin  # (P,)
    rel = comps.index_select(1, pj) - comps.index_select(1, pi)  # (4, P, B): j relative to i
    with torch.no_grad():  # candidates: maybe in range, both flying, CPA maybe inside the zone (a superset)
        slack = max(_CULL_SLACK, 1e4 * torch.finfo(x.dtype).eps)
        sq = (rel * rel).view(2, 2, *rel.shape[1:]).sum(1)  # |d|^2, |v|^2
        dist2, v2 = sq.unbind(0)
        dot = (rel[:2] * rel[2:]).sum(0)
        # |dcpa|^2 |v|^2 = |d|^2 |v|^2 - (d . v)^2 < R^2 |v|^2, loosened by far more than its rounding
        # (a relative velocity exactly 0 passes as 0 <= 0; a nonzero one is never small enough for
        # these products to leave the normal range); non-finite pairs drop out, as in the rule
        cpa2_v2 = torch.mul(dist2, v2).mul_(1.0 - slack).addcmul_(dot, dot, value=-1.0)
        maybe = cpa2_v2 <= v2.mul_((zone_p * zone_p).unsqueeze(1))
        maybe &= dist2 <= sensing_range * sensing_range * (1.0 + slack)
        if active is not None:
            maybe &= active.index_select(0, pi)
            maybe &= active.index_select(0, pj)
    p, b = maybe.nonzero().t()  # (K,) each
    if p.numel() == 0:
        return _no_conflict(x, p)
    cand = rel.view(4, -1).index_select(1, p * batch + b)  # (4, K): d, v
    dx, dy, vrx, vry = cand.unbind(0)
    zone = zone_p.index_select(0, p)

    # the rule's test (module docstring), on the candidates; x and y stacked where they take the same
    # operations
    dist2, v2 = torch.addcmul(cand[0::2] * cand[0::2], cand[1::2], cand[1::2]).unbind(0)  # |d|^2, |v|^2
    moving = v2 > 0
    v2_safe = torch.where(moving, v2, 1.0)
    tcpa = torch.where(moving, -torch.addcmul(dx * vrx, dy, vry) / v2_safe, 0.0)
    cx, cy = torch.addcmul(cand[:2], cand[2:], tcpa).unbind(0)  # dcpa
    dcpa2 = torch.addcmul(cx * cx, cy, cy)
    zone2 = zone * zone
    inside_cpa = dcpa2 < zone2
    chord = inside_cpa & moving
    half = torch.where(chord, (torch.where(chord, zone2 - dcpa2, 1.0) / v2_safe).sqrt(), math.inf)  # (t_out - t_in) / 2
    hit = ((dist2 <= sensing_range * sensing_range) & inside_cpa & (tcpa - half < look_ahead)
           & (tcpa + half > 0)).nonzero().squeeze(1)
    if hit.numel() == 0:
        return _no_conflict(x, hit)
    dx, dy, dist2, cx, cy, dcpa2, zone, tcpa = torch.stack(
        (dx, dy, dist2, cx, cy, dcpa2, zone, tcpa)).index_select(1, hit)  # the conflicts
    p, b = p.index_select(0, hit), b.index_select(0, hit)
    i, j = pi.index_select(0, p), pj.index_select(0, p)

    # the push s * dcpa / D of the conflicts, with the head-on CPA direction where D vanishes (double
    # where: no root or division ever sees a zero, so gradients stay finite)
    dist = torch.where(dist2 > 0, dist2, 1.0).sqrt()
    floor = HEAD_ON_FRACTION * zone
    head_on = dcpa2 <= floor * floor
    dcpa = torch.where(head_on, floor * floor, dcpa2).sqrt()  # D, or the floor for a head-on pair
    ux = torch.where(head_on, dy / dist, cx / dcpa)  # unit CPA direction of j from i
    uy = torch.where(head_on, -dx / dist, cy / dcpa)
    outside = (zone < dist) & (dcpa < dist)
    ratio_zone = torch.where(outside, zone / dist, 0.0)
    ratio_cpa = torch.where(outside, dcpa / dist, 0.0)
    erratum = torch.cos(torch.asin(ratio_zone) - torch.asin(ratio_cpa))
    push = torch.where(outside, zone / erratum - dcpa, zone - torch.where(head_on, 0.0, dcpa))
    scale = push / tcpa.abs().clamp_min(TCPA_FLOOR_FRACTION * look_ahead)
    # i is pushed along -u, j (whose CPA direction of i is exactly -u) along +u; each aircraft's
    # pushes are summed in the order of its partners' indices
    own = torch.cat((j * batch + b, i * batch + b))
    pushes = torch.stack((scale * ux, scale * uy, scale.abs()))  # (3, K)
    signed = torch.cat((pushes, pushes * pushes.new_tensor([-1.0, -1.0, 1.0]).unsqueeze(1)), 1)
    dvx, dvy, push_total = scale.new_zeros(3, n * batch).index_add_(1, own, signed).view(3, n, batch).unbind(0)
    conflict = torch.zeros(n * batch, dtype=torch.bool, device=x.device).index_fill_(0, own, True).view(n, batch)
    return MVPComponents(dvx, dvy, conflict, push_total, i, j, b)


def _no_conflict(x: torch.Tensor, empty: torch.Tensor) -> MVPComponents:
    """:class:`MVPComponents` of a batch without any conflict (``empty``: a ``(0,)`` index tensor)."""
    dvx, dvy, push_total = x.new_zeros(3, *x.shape).unbind(0)
    return MVPComponents(dvx, dvy, torch.zeros_like(x, dtype=torch.bool), push_total, empty, empty, empty)


def _near_aircraft_pairs(xy: torch.Tensor, active: torch.Tensor | None,
                         sensing_range: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The aircraft pairs ``i < j`` (``(P,)`` each) whose bounding boxes over the batch (positions
    ``xy`` ``(2, A, B)``, of the candidates where they fly) come within ``sensing_range`` of each other
    (with a slack: this test only culls; a box with a NaN is near everything)."""
    if active is None:
        lo, hi = torch.aminmax(xy, dim=2)  # (2, A)
    else:  # an aircraft flying in no candidate gets an empty box (lo = inf, hi = -inf): no pair
        lo = torch.where(active, xy, math.inf).amin(2)
        hi = torch.where(active, xy, -math.inf).amax(2)
    gap = (lo.unsqueeze(1) - hi.unsqueeze(2)).clamp_min_(0.0)  # (2, A, A): [c, i, j] = lo_j - hi_i
    gap = gap + gap.transpose(1, 2)  # the gap between the boxes of i and j along each axis
    near = ~((gap * gap).sum(0) > sensing_range * sensing_range * (1.0 + _CULL_SLACK))
    pi, pj = near.triu_(1).nonzero().t()
    return pi, pj
