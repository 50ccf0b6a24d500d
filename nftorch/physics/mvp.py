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

Units: any consistent ones, e.g. positions in nm, velocities in nm/min, look-ahead in minutes; the
on-board backup (:mod:`nftorch.physics.backup`) calls it in internal units (lengths normalised by the
workspace radius, time in minutes).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

#: a CPA closer than this fraction of the zone radius is a head-on pair (BlueSky: 10 m at 5 nm)
HEAD_ON_FRACTION = 1e-3
#: ``|tcpa|`` is floored at this fraction of the look-ahead
TCPA_FLOOR_FRACTION = 1e-3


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
    d = pos.unsqueeze(-3) - pos.unsqueeze(-2)  # (..., A, A, 2): d[..., i, j] = q_j - q_i
    v = vel.unsqueeze(-3) - vel.unsqueeze(-2)
    dx, dy, vx, vy = d[..., 0], d[..., 1], v[..., 0], v[..., 1]
    n = pos.shape[-2]
    zone = (radii.unsqueeze(-1) + radii.unsqueeze(-2)) + margin  # (A, A)
    dist2 = torch.addcmul(dx * dx, dy, dy)
    v2 = torch.addcmul(vx * vx, vy, vy)
    moving = v2 > 0
    v2_safe = torch.where(moving, v2, torch.ones_like(v2))
    tcpa = torch.where(moving, -torch.addcmul(dx * vx, dy, vy) / v2_safe, torch.zeros_like(v2))
    cx, cy = torch.addcmul(dx, vx, tcpa), torch.addcmul(dy, vy, tcpa)  # dcpa
    dcpa2 = torch.addcmul(cx * cx, cy, cy)
    zone2 = zone * zone
    inside_cpa = dcpa2 < zone2
    chord = inside_cpa & moving
    half = torch.where(chord, (torch.where(chord, zone2 - dcpa2, torch.ones_like(v2)) / v2_safe).sqrt(),
                       torch.full_like(v2, float("inf")))  # half the time spent in the zone
    t_in, t_out = tcpa - half, tcpa + half
    eye = torch.eye(n, dtype=torch.bool, device=pos.device)
    seen = (dist2 <= sensing_range * sensing_range) & ~eye
    if active is not None:
        seen = seen & active.unsqueeze(-1) & active.unsqueeze(-2)
    pairs = seen & inside_cpa & (t_in < look_ahead) & (t_out > 0)

    # the push s * dcpa / D, with the head-on CPA direction where D vanishes (double where: no
    # root or division ever sees a zero, so gradients stay finite)
    dist = torch.where(dist2 > 0, dist2, torch.ones_like(dist2)).sqrt()  # (the diagonal is never used)
    floor = HEAD_ON_FRACTION * zone
    head_on = dcpa2 <= floor * floor
    dcpa = torch.where(head_on, floor * floor, dcpa2).sqrt()  # D, or the floor for a head-on pair
    ux = torch.where(head_on, dy / dist, cx / dcpa)  # unit CPA direction
    uy = torch.where(head_on, -dx / dist, cy / dcpa)
    outside = (zone < dist) & (dcpa < dist)
    ratio_zone = torch.where(outside, zone / dist, torch.zeros_like(dist))
    ratio_cpa = torch.where(outside, dcpa / dist, torch.zeros_like(dist))
    erratum = torch.cos(torch.asin(ratio_zone) - torch.asin(ratio_cpa))
    push = torch.where(outside, zone / erratum - dcpa, zone - torch.where(head_on, torch.zeros_like(dcpa), dcpa))
    scale = torch.where(pairs, push / tcpa.abs().clamp_min(TCPA_FLOOR_FRACTION * look_ahead), torch.zeros_like(push))
    dv = -torch.stack(((scale * ux).sum(-1), (scale * uy).sum(-1)), -1)
    return MVPResolution(dv, pairs.any(-1), pairs, scale.abs().sum(-1))
