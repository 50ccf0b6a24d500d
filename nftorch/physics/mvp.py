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
    intent_conflict: ``(A, B)`` bool, given an :class:`Intent`: the aircraft whose intended velocity
        would be in conflict (:func:`intent_conflicts`); else None.
    """

    dvx: torch.Tensor
    dvy: torch.Tensor
    conflict: torch.Tensor
    push_total: torch.Tensor
    pair_i: torch.Tensor
    pair_j: torch.Tensor
    pair_b: torch.Tensor
    intent_conflict: torch.Tensor | None = None


class Intent(NamedTuple):
    """The velocities ``(tx, ty)`` (each ``(A, B)``) the aircraft intend to fly, for the intent test of
    :func:`mvp_components` (:func:`intent_conflicts`); ``changing`` ``(A, B)`` bool, the aircraft to
    test (the others are not flagged), or None: all."""

    tx: torch.Tensor
    ty: torch.Tensor
    changing: torch.Tensor | None = None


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


class MVPPairs(NamedTuple):
    """The candidate entries of :func:`mvp_components` for a run of substeps (:func:`candidate_pairs`):
    the unordered pairs ``i < j`` of candidate ``b`` that can come within the sensing range of each
    other in it, ``K`` of them ordered by ``(i, j, b)``.

    index: ``(5, K)`` int64 rows ``[j B + b, i B + b, i, j, b]`` (the first two index the flattened
        ``(A, B)`` components).
    zone: ``(K,)`` the pairs' zone radii ``r_i + r_j + margin``; zone2: ``(K,)`` their squares.
    """

    index: torch.Tensor
    zone: torch.Tensor
    zone2: torch.Tensor


def candidate_pairs(x: torch.Tensor, y: torch.Tensor, active: torch.Tensor | None, radii: torch.Tensor, *,
                    margin: float, sensing_range: float, travel: float) -> MVPPairs:
    """The entries ``(i < j, b)`` of the ``(A, B)`` positions ``x, y`` (``active`` ``(A, B)`` bool or None,
    ``radii`` ``(A,)``) that can pass :func:`mvp_components`' range test while every aircraft moves at
    most ``travel`` from here (and none starts flying again): those both flying now and closer than
    the test's range (with its slack, and a relative ``1e-4`` more for this distance's own rounding)
    plus ``2 travel``. Handed to :func:`mvp_components` as ``pairs`` for each of those substeps, they
    give the same result as its own culls (the test it runs on them is the same)."""
    n, batch = x.shape
    slack = _slack(x.dtype)
    reach = sensing_range * math.sqrt(1.0 + slack) * (1.0 + 1e-4) + 2.0 * travel
    if active is not None and bool(active.all()):
        active = None
    pi, pj = _near_aircraft_pairs(torch.stack((x, y)), active, reach)  # (P,) a superset, by boxes
    if pi.numel():
        dx = x.index_select(0, pj) - x.index_select(0, pi)  # (P, B)
        dy = y.index_select(0, pj) - y.index_select(0, pi)
        near = torch.addcmul(dx * dx, dy, dy) <= reach * reach
        if active is not None:
            near &= active.index_select(0, pi)
            near &= active.index_select(0, pj)
        p, b = near.nonzero().t()  # ordered by (p, b), p by (i, j)
        i, j = pi.index_select(0, p), pj.index_select(0, p)
    else:
        i = j = b = pi
    zone = (radii.index_select(0, i) + radii.index_select(0, j)) + margin
    index = torch.stack((j * batch + b, i * batch + b, i, j, b))
    return MVPPairs(index, zone, zone * zone)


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
    pairs: MVPPairs | None = None,
    intent: Intent | None = None,
) -> MVPComponents:
    """:func:`mvp_resolution` on aircraft-first components: ``x, y, vx, vy`` and ``active`` (or None)
    each ``(A, B)``, ``radii`` ``(A,)``; evaluated on culled pair lists (module docstring).

    ``pairs``: the candidate entries of :func:`candidate_pairs` for a run of substeps this one is in
    (the aircraft-pair cull by boxes is then skipped and the range test runs on those entries only);
    None: culled here. The result is the same.

    ``intent``: with ``pairs``, also :func:`intent_conflicts` of those velocities on those entries, as
    ``intent_conflict``: the same result, with the entries' gather and the rule's test shared with the
    resolution's (one test on both lists: fewer operations a substep).

    Differentiable in the positions and velocities (the culls only choose the pairs). The culls are
    data-dependent (``nonzero``, and an early return when no pair is left): free on the CPU, a
    synchronisation each on a GPU."""
    n, batch = x.shape
    if intent is not None and pairs is None:
        raise ValueError("mvp_components: an intent test needs the candidate pairs")
    if active is not None and bool(active.all()):
        active = None  # everyone flying: no flying test
    slack = _slack(x.dtype)
    intended = None  # with an intent: (rel (4, M), zone2 (M,), owner (M,)) of its entries still to test
    if pairs is not None:
        if pairs.zone.numel() == 0:
            return _no_conflict(x, pairs.index[0], None if intent is None else _flags(x))
        m = pairs.zone.numel()
        comps = (x, y, vx, vy) if intent is None else (x, y, vx, vy, intent.tx, intent.ty)
        ends, flying = _entry_ends(pairs, comps, active)  # (4 or 6, 2 K'), (K',) or None
        rel = ends[:4, :m] - ends[:4, m:]  # (4, K'): j relative to i
        zone2_p = pairs.zone2
        if intent is not None:
            intended = _intent_entries(ends, pairs, intent.changing, flying)
    else:
        comps = torch.stack((x, y, vx, vy))  # (4, A, B)
        pi, pj = _near_aircraft_pairs(comps[:2], active, sensing_range)  # (P,) aircraft pairs i < j
        if pi.numel() == 0:
            return _no_conflict(x, pi)
        zone_p = (radii.index_select(0, pi) + radii.index_select(0, pj)) + margin  # (P,)
        rel = comps.index_select(1, pj) - comps.index_select(1, pi)  # (4, P, B): j relative to i
        zone2_p, flying = (zone_p * zone_p).unsqueeze(1), None
        if active is not None:
            flying = active.index_select(0, pi) & active.index_select(0, pj)
    with torch.no_grad():  # candidates: maybe in range, both flying, CPA maybe inside the zone (a superset)
        sq = rel * rel
        dist2, v2 = (sq[0::2] + sq[1::2]).unbind(0)  # |d|^2, |v|^2
        prod = rel[:2] * rel[2:]
        dot = prod[0] + prod[1]
        # |dcpa|^2 |v|^2 = |d|^2 |v|^2 - (d . v)^2 < R^2 |v|^2, loosened by far more than its rounding
        # (a relative velocity exactly 0 passes as 0 <= 0; a nonzero one is never small enough for
        # these products to leave the normal range); non-finite pairs drop out, as in the rule
        loose, in_range = _scalars(x, 1.0 - slack, sensing_range * sensing_range * (1.0 + slack))
        cpa2_v2 = torch.mul(dist2, v2).mul_(loose).addcmul_(dot, dot, value=-1.0)
        maybe = cpa2_v2 <= v2.mul_(zone2_p)
        maybe &= dist2 <= in_range
        if flying is not None:
            maybe &= flying
    c = _consts(x)
    range2, ahead, head_on_fraction = _scalars(x, sensing_range * sensing_range, look_ahead, HEAD_ON_FRACTION)
    if pairs is not None:
        k = maybe.nonzero().squeeze(1)  # (K,) into the entries
        if k.numel() == 0:
            return _no_conflict(x, k, None if intended is None else _intent_flags(x, intended, range2, ahead))
        cand = rel.index_select(1, k)  # (4, K): d, v
        zone = pairs.zone.index_select(0, k)
    else:
        p, b = maybe.nonzero().t()  # (K,) each
        if p.numel() == 0:
            return _no_conflict(x, p)
        cand = rel.view(4, -1).index_select(1, p * batch + b)  # (4, K): d, v
        zone = zone_p.index_select(0, p)
    dx, dy = cand[0], cand[1]

    # the rule's test (module docstring), on the candidates; x and y stacked where they take the same
    # operations
    intent_flags = None
    if intended is None:
        in_conflict, dist2, tcpa, cx, cy, dcpa2 = _conflict_test(cand, zone * zone, range2, ahead, c)
    else:  # one test on the resolution's candidates and the intent's entries, then split
        kk = cand.shape[1]
        tested = _conflict_test(torch.cat((cand, intended[0]), 1), torch.cat((zone * zone, intended[1])), range2,
                                ahead, c)
        intent_flags = _flags(x).index_fill_(0, intended[2][tested[0][kk:]], True).view(n, batch)
        in_conflict, dist2, tcpa, cx, cy, dcpa2 = (t[:kk] for t in tested)
    hit = in_conflict.nonzero().squeeze(1)
    if hit.numel() == 0:
        return _no_conflict(x, hit, intent_flags)
    dx, dy, dist2, cx, cy, dcpa2, zone, tcpa = torch.stack(
        (dx, dy, dist2, cx, cy, dcpa2, zone, tcpa)).index_select(1, hit)  # the conflicts
    if pairs is not None:
        own_j, own_i, i, j, b = pairs.index.index_select(1, k.index_select(0, hit))
    else:
        p, b = p.index_select(0, hit), b.index_select(0, hit)
        i, j = pi.index_select(0, p), pj.index_select(0, p)
        own_j, own_i = j * batch + b, i * batch + b

    # the push s * dcpa / D of the conflicts, with the head-on CPA direction where D vanishes (double
    # where: no root or division ever sees a zero, so gradients stay finite)
    dist = torch.where(dist2 > c.zero, dist2, c.one).sqrt()
    floor = head_on_fraction * zone
    head_on = dcpa2 <= floor * floor
    dcpa = torch.where(head_on, floor * floor, dcpa2).sqrt()  # D, or the floor for a head-on pair
    ux = torch.where(head_on, dy / dist, cx / dcpa)  # unit CPA direction of j from i
    uy = torch.where(head_on, -dx / dist, cy / dcpa)
    outside = (zone < dist) & (dcpa < dist)
    ratio_zone = torch.where(outside, zone / dist, c.zero)
    ratio_cpa = torch.where(outside, dcpa / dist, c.zero)
    erratum = torch.cos(torch.asin(ratio_zone) - torch.asin(ratio_cpa))
    push = torch.where(outside, zone / erratum - dcpa, zone - torch.where(head_on, c.zero, dcpa))
    scale = push / tcpa.abs().clamp_min(TCPA_FLOOR_FRACTION * look_ahead)
    # i is pushed along -u, j (whose CPA direction of i is exactly -u) along +u; each aircraft's
    # pushes are summed in the order of its partners' indices
    own = torch.cat((own_j, own_i))
    pushes = torch.stack((scale * ux, scale * uy, scale.abs()))  # (3, K)
    signed = torch.cat((pushes, pushes * c.sign), 1)
    dvx, dvy, push_total = scale.new_zeros(3, n * batch).index_add_(1, own, signed).view(3, n, batch).unbind(0)
    conflict = torch.zeros(n * batch, dtype=torch.bool, device=x.device).index_fill_(0, own, True).view(n, batch)
    return MVPComponents(dvx, dvy, conflict, push_total, i, j, b, intent_flags)


def _entry_ends(pairs: MVPPairs, comps: tuple[torch.Tensor, ...],
                active: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The ``(A, B)`` components ``comps`` gathered at the candidate entries' two ends, ``(len(comps), 2 K')``
    columns ``[j B + b, i B + b]``, and ``(K',)`` bool: both ends flying (None if ``active`` is None)."""
    m = pairs.zone.numel()
    both = pairs.index[:2].view(-1)
    ends = torch.stack(comps).view(len(comps), -1).index_select(1, both)
    flying = None
    if active is not None:
        alive = active.view(-1).index_select(0, both)
        flying = alive[:m] & alive[m:]
    return ends, flying


def _intent_entries(ends: torch.Tensor, pairs: MVPPairs, changing: torch.Tensor | None,
                    flying: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The intent test's entries (:func:`intent_conflicts`) from the components ``ends`` ``(6, 2 K')``
    ``[x, y, vx, vy, tx, ty]`` gathered at the candidate entries' two ends ``[j B + b, i B + b]``: both
    orientations (the ownship ``i``, then ``j``), kept where the ownship is ``changing`` (all if None)
    and, where ``flying`` ``(K',)`` is given, both fly. Returns ``(rel (4, M), zone2 (M,), owner (M,))``:
    the intruder's position and velocity relative to the ownship's position and intent, the zone
    radius squared, the ownship's flattened index."""
    m = pairs.zone.numel()
    own = torch.cat((ends[:, m:], ends[:, :m]), 1)  # the ownship's components, i then j; ends: the intruder's
    rel = torch.cat((ends[:2] - own[:2], ends[2:4] - own[4:6]))  # (4, 2 K')
    owner = torch.cat((pairs.index[1], pairs.index[0]))
    zone2 = pairs.zone2.repeat(2)
    keep = None if changing is None else changing.view(-1).index_select(0, owner)
    if flying is not None:
        keep = flying.repeat(2) if keep is None else keep & flying.repeat(2)
    if keep is not None:
        k = keep.nonzero().squeeze(1)
        rel, zone2, owner = rel.index_select(1, k), zone2.index_select(0, k), owner.index_select(0, k)
    return rel, zone2, owner


def _flags(x: torch.Tensor) -> torch.Tensor:
    """``(A B,)`` bool, all False: flags of the flattened ``(A, B)`` components (filled in place)."""
    return torch.zeros(x.numel(), dtype=torch.bool, device=x.device)


def _intent_flags(x: torch.Tensor, intended: tuple[torch.Tensor, torch.Tensor, torch.Tensor], range2: torch.Tensor,
                  ahead: torch.Tensor) -> torch.Tensor:
    """``(A, B)`` bool: the owners of the intent entries ``intended`` (:func:`_intent_entries`) that the
    rule's test (``range2``, ``ahead``: :func:`_conflict_test`) flags."""
    rel, zone2, owner = intended
    hit = _conflict_test(rel, zone2, range2, ahead, _consts(x))[0]
    return _flags(x).index_fill_(0, owner[hit], True).view(x.shape)


def _conflict_test(rel: torch.Tensor, zone2: torch.Tensor, range2: torch.Tensor, ahead: torch.Tensor, c: "_Consts"):
    """The rule's test on ``rel`` ``(4, K)`` rows ``[d_x, d_y, v_x, v_y]`` (intruder relative to ownship)
    with zones ``zone2`` ``(K,)`` (squared): within the sensing range (``range2`` its square), CPA inside
    the zone, the intrusion starting before ``ahead`` and not over. Returns ``(conflict (K,) bool,
    |d|^2, tcpa, dcpa_x, dcpa_y, |dcpa|^2)``."""
    dx, dy, vrx, vry = rel.unbind(0)
    dist2, v2 = torch.addcmul(rel[0::2] * rel[0::2], rel[1::2], rel[1::2]).unbind(0)  # |d|^2, |v|^2
    moving = v2 > c.zero
    v2_safe = torch.where(moving, v2, c.one)
    tcpa = torch.where(moving, -torch.addcmul(dx * vrx, dy, vry) / v2_safe, c.zero)
    cx, cy = torch.addcmul(rel[:2], rel[2:], tcpa).unbind(0)  # dcpa
    dcpa2 = torch.addcmul(cx * cx, cy, cy)
    inside_cpa = dcpa2 < zone2
    chord = inside_cpa & moving
    half = torch.where(chord, (torch.where(chord, zone2 - dcpa2, c.one) / v2_safe).sqrt(), c.inf)  # (t_out - t_in) / 2
    conflict = (dist2 <= range2) & inside_cpa & (tcpa - half < ahead) & (tcpa + half > c.zero)
    return conflict, dist2, tcpa, cx, cy, dcpa2


def intent_conflicts(x: torch.Tensor, y: torch.Tensor, vx: torch.Tensor, vy: torch.Tensor, tx: torch.Tensor,
                     ty: torch.Tensor, active: torch.Tensor | None, pairs: MVPPairs, *, look_ahead: float,
                     sensing_range: float, changing: torch.Tensor | None = None) -> torch.Tensor:
    """``(A, B)`` bool: the aircraft whose intended velocity ``(tx, ty)`` would be in conflict (the rule's
    test, module docstring) with an aircraft it sees flying its current velocity ``(vx, vy)``; every
    component ``(A, B)``, ``active`` ``(A, B)`` bool or None, the candidate entries ``pairs`` of
    :func:`candidate_pairs`. Each aircraft knows its own intent and only the state of the others (ADS-B).
    ``changing``: ``(A, B)`` bool, the aircraft to test (the others are not flagged), or None: all."""
    if pairs.zone.numel() == 0:
        return _flags(x).view(x.shape)
    if active is not None and bool(active.all()):
        active = None  # everyone flying: no flying test
    ends, flying = _entry_ends(pairs, (x, y, vx, vy, tx, ty), active)
    range2, ahead = _scalars(x, sensing_range * sensing_range, look_ahead)
    return _intent_flags(x, _intent_entries(ends, pairs, changing, flying), range2, ahead)


class _Consts(NamedTuple):
    """0-d constants of one dtype and device (``where`` with a tensor, not a Python number, skips
    wrapping and converting the number on every call)."""

    zero: torch.Tensor
    one: torch.Tensor
    inf: torch.Tensor
    sign: torch.Tensor  # (3, 1) [-1, -1, 1]: the push of i on j from that of j on i


_CONSTS: dict = {}


def _consts(x: torch.Tensor) -> _Consts:
    key = (x.dtype, x.device)
    found = _CONSTS.get(key)
    if found is None:
        with torch.inference_mode(False), torch.no_grad():  # plain tensors, usable in any mode
            found = _Consts(*(torch.tensor(v, dtype=x.dtype, device=x.device) for v in (0.0, 1.0, math.inf)),
                            torch.tensor([[-1.0], [-1.0], [1.0]], dtype=x.dtype, device=x.device))
        _CONSTS[key] = found
    return found


_SCALARS: dict = {}


def _scalars(x: torch.Tensor, *values: float) -> tuple[torch.Tensor, ...]:
    """``values`` as 0-d tensors of ``x``'s dtype and device (cached): an operation with a Python number
    wraps and converts it on every call, one with a 0-d tensor does not (the same result: the number
    is rounded to the dtype either way)."""
    key = (x.dtype, x.device, values)
    found = _SCALARS.get(key)
    if found is None:
        if len(_SCALARS) > 1024:
            _SCALARS.clear()
        with torch.inference_mode(False), torch.no_grad():  # plain tensors, usable in any mode
            found = tuple(torch.tensor(v, dtype=x.dtype, device=x.device) for v in values)
        _SCALARS[key] = found
    return found


def _slack(dtype: torch.dtype) -> float:
    """The relative slack of the range and CPA culls in ``dtype``."""
    return max(_CULL_SLACK, 1e4 * torch.finfo(dtype).eps)


def _no_conflict(x: torch.Tensor, empty: torch.Tensor, intent_conflict: torch.Tensor | None = None) -> MVPComponents:
    """:class:`MVPComponents` of a batch without any conflict (``empty``: a ``(0,)`` index tensor;
    ``intent_conflict``: the intent test's flags, flat or ``(A, B)``, or None)."""
    dvx, dvy, push_total = x.new_zeros(3, *x.shape).unbind(0)
    if intent_conflict is not None:
        intent_conflict = intent_conflict.view(x.shape)
    return MVPComponents(dvx, dvy, torch.zeros_like(x, dtype=torch.bool), push_total, empty, empty, empty,
                         intent_conflict)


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
