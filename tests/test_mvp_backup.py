"""The on-board MVP backup (issue 33): nftorch.physics.mvp.mvp_resolution against BlueSky's MVP on
hand-made pairs, and the "dnf-mvp" law (nftorch.physics.backup) on the flyable vehicle."""

from __future__ import annotations

import math

import pytest
import torch

from nftorch import ModelConfig, simulate
from nftorch.physics.backup import RESUME_TOLERANCE, MVPBackup, MVPBackupLaw, MVPFilter
from nftorch.physics.control import CONTROL_LAWS, ControlOutput
from nftorch.physics.mvp import HEAD_ON_FRACTION, TCPA_FLOOR_FRACTION, MVPResolution, mvp_resolution
from nftorch.scenario import Aircraft, Scenario, ring
from nftorch.units import G_NM_PER_MIN2, kt_to_nm_per_min

RADII = torch.tensor([2.5, 2.5], dtype=torch.float64)
LOOK_AHEAD, MARGIN, RANGE = 5.0, 1.0, 40.0  # min, nm, nm
ZONE = 5.0 + MARGIN


# ---- the reference: the dense implementation the culled one must equal (also timed by
# experiments/bench_backup.py, which loads this file by path)

def reference_mvp_resolution(
    pos: torch.Tensor,
    vel: torch.Tensor,
    active: torch.Tensor | None,
    radii: torch.Tensor,
    *,
    look_ahead: float,
    margin: float,
    sensing_range: float,
) -> MVPResolution:
    """The dense transcription of the rule (nftorch.physics.mvp's docstring) on every ordered pair
    ``(..., A, A)``, as mvp_resolution was written before its culled evaluation (commit 6cc19f6).

    Arguments and result as :func:`nftorch.physics.mvp.mvp_resolution`.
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


def reference_reachable_target(along: torch.Tensor, lateral: torch.Tensor, lo, hi):
    """backup.reachable_target as it was written before (commit 6cc19f6)."""
    lo, hi = (torch.as_tensor(b, dtype=along.dtype, device=along.device) for b in (lo, hi))
    speed = torch.hypot(along, lateral)
    left = torch.where(lateral < 0, -torch.ones_like(lateral), torch.ones_like(lateral))
    ahead = torch.where(along < 0, -torch.ones_like(along), torch.ones_like(along))
    slow_along = torch.minimum(torch.maximum(along, -lo), lo)
    slow_lateral = left * (lo * lo - slow_along * slow_along).clamp_min(0.0).sqrt()
    fast_lateral = torch.minimum(torch.maximum(lateral, -hi), hi)
    fast_along = ahead * (hi * hi - fast_lateral * fast_lateral).clamp_min(0.0).sqrt()
    slow, fast = speed < lo, speed > hi
    along = torch.where(slow, slow_along, torch.where(fast, fast_along, along))
    lateral = torch.where(slow, slow_lateral, torch.where(fast, fast_lateral, lateral))
    return along, lateral, torch.minimum(torch.maximum(speed, lo), hi)


def reference_intent_conflicts(pos, vel, intent, active, radii, *, look_ahead, margin, sensing_range):
    """The dense transcription of :func:`nftorch.physics.mvp.intent_conflicts` on every ordered pair:
    ``(..., A)`` bool, aircraft ``i`` flying ``intent[..., i]`` is in conflict (the rule's test) with
    some ``j`` it sees flying ``vel[..., j]``."""
    d = pos.unsqueeze(-3) - pos.unsqueeze(-2)  # d[..., i, j] = q_j - q_i
    v = vel.unsqueeze(-3) - intent.unsqueeze(-2)  # v[..., i, j] = v_j - t_i
    dist2, v2 = (d * d).sum(-1), (v * v).sum(-1)
    moving = v2 > 0
    tcpa = torch.where(moving, -(d * v).sum(-1) / torch.where(moving, v2, torch.ones_like(v2)), torch.zeros_like(v2))
    dcpa2 = ((d + v * tcpa.unsqueeze(-1)) ** 2).sum(-1)
    zone2 = ((radii.unsqueeze(-1) + radii.unsqueeze(-2)) + margin) ** 2
    inside = dcpa2 < zone2
    chord = inside & moving
    half = torch.where(chord, ((zone2 - dcpa2).clamp_min(0.0) / torch.where(moving, v2, torch.ones_like(v2))).sqrt(),
                       torch.full_like(v2, float("inf")))
    eye = torch.eye(pos.shape[-2], dtype=torch.bool, device=pos.device)
    seen = (dist2 <= sensing_range * sensing_range) & ~eye
    if active is not None:
        seen = seen & active.unsqueeze(-1) & active.unsqueeze(-2)
    return (seen & inside & (tcpa - half < look_ahead) & (tcpa + half > 0)).any(-1)


class ReferenceMVPFilter(MVPFilter):
    """MVPFilter as written before the culled evaluation (commit 6cc19f6): the dense resolution on
    ``(B, A, A)`` and the escape computed for every aircraft, kept where it is in conflict; with the
    resume rule (:attr:`~nftorch.physics.backup.MVPBackup.resume_when_clear`) on every pair densely."""

    def __call__(self, x, y, theta, u, cos_t, sin_t, active, control):
        g = self.gains
        vx, vy = u * cos_t, u * sin_t  # (A, B)
        pos, vel = torch.stack((x, y), -1).transpose(0, 1), torch.stack((vx, vy), -1).transpose(0, 1)
        res = reference_mvp_resolution(pos, vel, active.t(), self.radii,
                                       look_ahead=self.look_ahead, margin=self.margin,
                                       sensing_range=self.sensing_range)
        conflict = res.conflict.t()  # (A, B)
        if self.resume_when_clear:
            speed, turn = control.forcing / control.damping, control.omega / g.k_theta
            heading = theta + turn
            intent = torch.stack((speed * torch.cos(heading), speed * torch.sin(heading)), -1).transpose(0, 1)
            hold = reference_intent_conflicts(pos, vel, intent, active.t(), self.radii, look_ahead=self.look_ahead,
                                              margin=self.margin, sensing_range=self.sensing_range).t() & ~conflict
            hold &= (turn.abs() > RESUME_TOLERANCE) | ((speed - u).abs() > RESUME_TOLERANCE * u)
            control = ControlOutput(torch.where(hold, control.damping * u, control.forcing), control.damping,
                                    torch.where(hold, torch.zeros_like(control.omega), control.omega))
        dvx, dvy = res.dv[..., 0].t(), res.dv[..., 1].t()
        if self.cancel_ratio > 0:
            total, net = res.push_total.t(), torch.hypot(dvx, dvy)
            cancelled = torch.where(net < self.cancel_ratio * total, total - net, torch.zeros_like(net))
            dvx, dvy = dvx - cancelled * sin_t, dvy + cancelled * cos_t
        if self.speed_range is None:
            tx, ty = vx + dvx, vy + dvy
            target = torch.atan2(ty, tx)
            speed = torch.hypot(tx, ty)
        else:
            lo, hi = self.speed_range
            if self.speed_reach is not None:
                lo, hi = (u - self.speed_reach).clamp_min(lo), (u + self.speed_reach).clamp_max(hi)
            along, lateral, speed = reference_reachable_target(u + dvx * cos_t + dvy * sin_t, dvy * cos_t - dvx * sin_t,
                                                               lo, hi)
            target = theta + torch.atan2(lateral, along)
        turn = torch.remainder(theta - target + math.pi, 2.0 * math.pi)
        omega = g.k_theta * math.pi - g.k_theta * turn
        rate = g.k_b + g.m
        forcing = rate * speed
        return ControlOutput(torch.where(conflict, forcing, control.forcing),
                             torch.where(conflict, torch.full_like(control.damping, rate), control.damping),
                             torch.where(conflict, omega, control.omega))


class ReferenceMVPLaw(MVPBackupLaw):
    """``dnf-mvp`` with :class:`ReferenceMVPFilter` (the same parameters)."""

    name = "dnf-mvp-reference"

    def onboard_filter(self, *args, **kwargs):
        f = super().onboard_filter(*args, **kwargs)
        return ReferenceMVPFilter(f.gains, f.radii, f.look_ahead, f.margin, f.sensing_range, f.speed_range,
                                  f.speed_reach, f.cancel_ratio, resume_when_clear=f.resume_when_clear)


def _bluesky_dv(p1, v1, p2, v2, rpz):
    """The horizontal part of BlueSky's ``MVP.MVP`` (bluesky/traffic/asas/mvp.py) and ``resolve``'s
    ``dv[idx1] -= dv_mvp`` for ownship 1 and intruder 2, transcribed on plain floats; ``tcpa`` as
    ``statebased.detect``; the head-on threshold is ``HEAD_ON_FRACTION * rpz`` instead of 10 m."""
    drel = [p2[0] - p1[0], p2[1] - p1[1]]
    dist = math.hypot(*drel)
    vrel = [v2[0] - v1[0], v2[1] - v1[1]]
    tcpa = -(vrel[0] * drel[0] + vrel[1] * drel[1]) / (vrel[0] ** 2 + vrel[1] ** 2)
    dcpa = [drel[0] + vrel[0] * tcpa, drel[1] + vrel[1] * tcpa]
    dabsH = math.hypot(*dcpa)
    iH = rpz - dabsH
    if dabsH <= HEAD_ON_FRACTION * rpz:
        dabsH = HEAD_ON_FRACTION * rpz
        dcpa = [drel[1] / dist * dabsH, -drel[0] / dist * dabsH]
    if rpz < dist and dabsH < dist:
        erratum = math.cos(math.asin(rpz / dist) - math.asin(dabsH / dist))
        dv = [((rpz / erratum - dabsH) * c) / (abs(tcpa) * dabsH) for c in dcpa]
    else:
        dv = [(iH * c) / (abs(tcpa) * dabsH) for c in dcpa]
    return [-dv[0], -dv[1]]


def _pair(p1, v1, p2, v2, **kw):
    pos = torch.tensor([p1, p2], dtype=torch.float64)
    vel = torch.tensor([v1, v2], dtype=torch.float64)
    args = dict(look_ahead=LOOK_AHEAD, margin=MARGIN, sensing_range=RANGE) | kw
    return mvp_resolution(pos, vel, None, RADII, **args)


def _cpa(p1, v1, p2, v2):
    d = [p2[0] - p1[0], p2[1] - p1[1]]
    v = [v2[0] - v1[0], v2[1] - v1[1]]
    t = -(d[0] * v[0] + d[1] * v[1]) / (v[0] ** 2 + v[1] ** 2)
    return math.hypot(d[0] + v[0] * t, d[1] + v[1] * t)


def test_head_on_pair_both_turn_left_by_the_mvp_push():
    # 40 nm apart on the x axis, 450 kt (7.5 nm/min) each: CPA 0 in 2.67 min
    p1, v1, p2, v2 = [0.0, 0.0], [7.5, 0.0], [40.0, 0.0], [-7.5, 0.0]
    res = _pair(p1, v1, p2, v2)
    assert res.conflict.tolist() == [True, True]
    assert res.pairs.tolist() == [[False, True], [True, False]]
    want1, want2 = _bluesky_dv(p1, v1, p2, v2, ZONE), _bluesky_dv(p2, v2, p1, v1, ZONE)
    assert res.dv[0].tolist() == pytest.approx(want1, abs=1e-12)
    assert res.dv[1].tolist() == pytest.approx(want2, abs=1e-12)
    # purely lateral, to each aircraft's left (+y for the one flying +x), ~ R / tcpa each
    assert res.dv[0, 0] == pytest.approx(0.0, abs=1e-12) and res.dv[1, 0] == pytest.approx(0.0, abs=1e-12)
    assert res.dv[0, 1] > 0 > res.dv[1, 1]
    assert float(res.dv[0, 1]) == pytest.approx(ZONE / (40.0 / 15.0), rel=0.02)


def test_crossing_pair_pushes_the_cpa_out_to_the_zone():
    # crossing at right angles, CPA 1.41 nm in 2.8 min: (20, -22) flying +y meets (0, 0) flying +x
    p1, v1, p2, v2 = [0.0, 0.0], [7.5, 0.0], [20.0, -22.0], [0.0, 7.5]
    assert _cpa(p1, v1, p2, v2) == pytest.approx(math.sqrt(2.0))
    res = _pair(p1, v1, p2, v2)
    assert res.conflict.tolist() == [True, True]
    assert res.dv[0].tolist() == pytest.approx(_bluesky_dv(p1, v1, p2, v2, ZONE), abs=1e-12)
    assert res.dv[1].tolist() == pytest.approx(_bluesky_dv(p2, v2, p1, v1, ZONE), abs=1e-12)
    # the intruder's CPA lies at (-1, -1) from the ownship: the ownship is pushed to (+1, +1) (ahead,
    # faster), the intruder the other way, by the same amount
    dv1, dv2 = res.dv[0].tolist(), res.dv[1].tolist()
    assert dv1[0] > 0 and dv1[1] > 0 and dv1[0] == pytest.approx(dv1[1])
    assert dv2 == pytest.approx([-dv1[0], -dv1[1]], abs=1e-12)
    # the push alone (the intruder unchanged) puts the CPA on the zone's edge (MVP's erratum factor)
    moved = [v1[0] + dv1[0], v1[1] + dv1[1]]
    assert _cpa(p1, moved, p2, v2) == pytest.approx(ZONE, rel=1e-9)


def test_no_conflict_no_change():
    far = _pair([0.0, 0.0], [7.5, 0.0], [45.0, 0.0], [-7.5, 0.0])  # head-on but beyond ADS-B range
    wide = _pair([0.0, 0.0], [7.5, 0.0], [30.0, 6.5], [-7.5, 0.0])  # CPA 6.5 nm > zone 6 nm
    late = _pair([0.0, 0.0], [7.5, 0.0], [38.0, 0.0], [-7.5, 0.0], look_ahead=2.0)  # enters at 2.13 min
    apart = _pair([0.0, 0.0], [7.5, 0.0], [-10.0, 0.0], [-7.5, 0.0])  # diverging
    for res in (far, wide, late, apart):
        assert res.conflict.tolist() == [False, False]
        assert torch.equal(res.dv, torch.zeros(2, 2, dtype=torch.float64))
    near = _pair([0.0, 0.0], [7.5, 0.0], [30.0, 5.5], [-7.5, 0.0])
    assert near.conflict.tolist() == [True, True]
    # an aircraft not flying neither sees nor is seen
    pos = torch.tensor([[0.0, 0.0], [40.0, 0.0]], dtype=torch.float64)
    vel = torch.tensor([[7.5, 0.0], [-7.5, 0.0]], dtype=torch.float64)
    gone = mvp_resolution(pos, vel, torch.tensor([True, False]), RADII, look_ahead=LOOK_AHEAD, margin=MARGIN,
                          sensing_range=RANGE)
    assert gone.conflict.tolist() == [False, False] and not gone.dv.any()


def test_batched_over_leading_dimensions():
    pos = torch.tensor([[[0.0, 0.0], [40.0, 0.0]], [[0.0, 0.0], [20.0, -22.0]]], dtype=torch.float64)
    vel = torch.tensor([[[7.5, 0.0], [-7.5, 0.0]], [[7.5, 0.0], [0.0, 7.5]]], dtype=torch.float64)
    res = mvp_resolution(pos, vel, None, RADII, look_ahead=LOOK_AHEAD, margin=MARGIN, sensing_range=RANGE)
    for b in range(2):
        one = mvp_resolution(pos[b], vel[b], None, RADII, look_ahead=LOOK_AHEAD, margin=MARGIN, sensing_range=RANGE)
        assert torch.equal(res.dv[b], one.dv) and torch.equal(res.conflict[b], one.conflict)


def _random_traffic(batch: int, n: int, seed: int, dtype=torch.float64, spread_nm: float | None = None):
    """Random ``(B, A, 2)`` positions (nm) and velocities (nm/min): uniform in a 100 nm square (some
    pairs beyond the 40 nm range, some within), or with ``spread_nm`` each aircraft's candidates
    scattered that much around its own point of a 300 nm square (as a rollout's candidates are: the
    batch's bounding boxes of some pairs are then beyond the range); with planted conflicts: per
    candidate, pairs on collision courses (a few head-on), a pair at the same velocity inside its zone
    (``v = 0``), a pair already within its zone. ``active`` drops random aircraft and aircraft 1 everywhere."""
    g = torch.Generator().manual_seed(seed)
    if spread_nm is None:
        pos = torch.rand(batch, n, 2, generator=g, dtype=torch.float64) * 100.0
    else:
        pos = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 300.0
               + spread_nm * torch.randn(batch, n, 2, generator=g, dtype=torch.float64))
    heading = torch.rand(batch, n, generator=g, dtype=torch.float64) * 2 * math.pi
    speed = 6.0 + 3.0 * torch.rand(batch, n, generator=g, dtype=torch.float64)
    vel = torch.stack((speed * heading.cos(), speed * heading.sin()), -1)
    for k in range(0, n - 1, 2):  # aircraft k + 1 flies at a point 1-4 min ahead of k, nearly (the same
        # time in every candidate with a spread, so that the pair's boxes stay apart)
        t = 1.0 + 3.0 * torch.rand(batch if spread_nm is None else 1, generator=g, dtype=torch.float64)
        miss = (torch.rand(batch, 2, generator=g, dtype=torch.float64) - 0.5) * (0.0 if k % 6 == 0 else 10.0)
        meet = pos[:, k] + vel[:, k] * t.unsqueeze(-1) + miss
        pos[:, k + 1] = meet - vel[:, k + 1] * t.unsqueeze(-1)
    pos[:, n - 2] = pos[:, n - 3] + 3.0  # same velocity, inside the zone
    vel[:, n - 2] = vel[:, n - 3]
    pos[:, n - 1] = pos[:, 0] + torch.tensor([2.0, -1.5], dtype=torch.float64)  # a loss of separation
    active = torch.rand(batch, n, generator=g) > 0.1
    active[:, 1] = False
    radii = 2.0 + torch.rand(n, generator=g, dtype=torch.float64)
    return pos.to(dtype), vel.to(dtype), active, radii.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("spread_nm", [None, 2.0])
def test_the_culled_resolution_equals_the_dense_reference_on_random_traffic(dtype, spread_nm):
    pos, vel, active, radii = _random_traffic(40, 24, seed=3, dtype=dtype, spread_nm=spread_nm)
    kw = dict(look_ahead=LOOK_AHEAD, margin=MARGIN, sensing_range=RANGE)
    for act in (active, None):
        res, ref = mvp_resolution(pos, vel, act, radii, **kw), reference_mvp_resolution(pos, vel, act, radii, **kw)
        assert torch.equal(res.pairs, ref.pairs) and torch.equal(res.conflict, ref.conflict)
        # the test discriminates: conflicts, pairs beyond the range, aircraft not flying
        assert 0.05 < float(ref.conflict.double().mean()) < 0.95
        assert bool((((pos.unsqueeze(-3) - pos.unsqueeze(-2)) ** 2).sum(-1) > RANGE**2).any())
        assert torch.isfinite(ref.dv).all() and bool((ref.dv != 0).any())
        # the same per-pair arithmetic; an aircraft's pair pushes summed in another order (a rounding)
        tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(res.dv, ref.dv, **tol)
        torch.testing.assert_close(res.push_total, ref.push_total, **tol)
        few = ref.pairs.sum(-1) <= 2  # one or two pushes: no order to differ
        assert bool(few.any()) and torch.equal(res.dv[few], ref.dv[few])
        # aircraft 1, never flying, neither sees nor is seen (but is in conflict when it flies)
        assert bool(res.pairs[:, 1].any()) == (act is None) and bool(res.pairs[:, :, 1].any()) == (act is None)


def test_the_culled_filter_equals_the_dense_reference_filter():
    batch, n = 30, 20
    pos, vel, active, radii = _random_traffic(batch, n, seed=5)
    scale = 100.0  # internal units: lengths / 100 nm
    x, y = (pos[..., k].t().contiguous() / scale for k in (0, 1))  # (A, B)
    theta = torch.atan2(vel[..., 1], vel[..., 0]).t().contiguous()
    u = vel.norm(dim=-1).t().contiguous() / scale
    g = torch.Generator().manual_seed(9)
    control = ControlOutput(*(torch.rand(n, batch, generator=g, dtype=torch.float64) for _ in range(3)))
    law = MVPBackupLaw()
    lo, hi = 6.1 / scale, 9.0 / scale
    per_aircraft = (torch.full((n, 1), lo, dtype=torch.float64), torch.full((n, 1), hi, dtype=torch.float64))
    per_aircraft[0][3], per_aircraft[1][3] = -math.inf, math.inf  # an aircraft not held
    accel = torch.full((n, 1), 0.5 / scale, dtype=torch.float64)
    cases = [dict(), dict(speed_range=(lo, hi)), dict(speed_range=(lo, hi), accel_max=accel),
             dict(speed_range=per_aircraft, accel_max=accel)]
    resume = MVPBackupLaw(backup=MVPBackup(resume_when_clear=True))
    for law, case in [(law, case) for case in cases] + [(resume, case) for case in cases]:
        f = law.onboard_filter(radii / scale, scale, **case)
        ref = ReferenceMVPFilter(f.gains, f.radii, f.look_ahead, f.margin, f.sensing_range, f.speed_range,
                                 f.speed_reach, f.cancel_ratio, resume_when_clear=f.resume_when_clear)
        args = (x, y, theta, u, theta.cos(), theta.sin(), active.t().contiguous(), control)
        out, want = f(*args), ref(*args)
        changed = want.omega != control.omega
        assert 0.05 < float(changed.double().mean()) < 0.95  # some aircraft escape, some do not
        if law is resume:  # and some of the others hold
            assert bool(((want.omega == 0) & (control.omega != 0)).any())
        for a, b in zip(out, want):
            assert torch.isfinite(b).all()
            torch.testing.assert_close(a, b, rtol=0.0, atol=1e-12)


def test_the_culled_filter_has_the_reference_gradients():
    pos, vel, active, radii = _random_traffic(8, 12, seed=7)
    pos.requires_grad_(True)
    vel.requires_grad_(True)
    kw = dict(look_ahead=LOOK_AHEAD, margin=MARGIN, sensing_range=RANGE)
    grads = []
    for fn in (mvp_resolution, reference_mvp_resolution):
        res = fn(pos, vel, active, radii, **kw)
        grads.append(torch.autograd.grad((res.dv * torch.tensor([1.0, -2.0], dtype=torch.float64)).sum()
                                         + res.push_total.sum(), (pos, vel)))
    assert all(bool(g.abs().sum() > 0) and torch.isfinite(g).all() for g in grads[1])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_the_culled_backup_flies_the_reference_trajectories(monkeypatch):
    # float64, the backup alone: the two implementations fly the same trajectories up to rounding
    monkeypatch.setitem(CONTROL_LAWS, ReferenceMVPLaw.name, ReferenceMVPLaw)
    sc = ring(12, radius_nm=60.0)
    runs = [simulate(sc, minutes=20, model=ModelConfig(law=name)) for name in ("dnf-mvp", ReferenceMVPLaw.name)]
    plain = simulate(sc, minutes=20, model=ModelConfig(law="dnf-saturated"))
    a, b = (r.trajectory for r in runs)
    assert not torch.equal(a.states, plain.trajectory.states)  # the backup acted
    assert a.states.shape == b.states.shape and torch.equal(a.active, b.active)
    assert float((a.positions_nm - b.positions_nm).abs().max()) < 1e-9


def _head_on(gap_nm: float) -> Scenario:
    return Scenario("head-on", 300.0, (Aircraft("AC1", -gap_nm / 2, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0),
                                       Aircraft("AC2", gap_nm / 2, 0.0, 180.0, 450.0, -200.0, 0.0, 180.0)))


def test_dnf_mvp_is_registered_with_the_chosen_defaults():
    assert CONTROL_LAWS["dnf-mvp"] is MVPBackupLaw
    assert MVPBackupLaw().backup == MVPBackup(look_ahead_min=5.0, margin_nm=1.0, sensing_range_nm=40.0,
                                              turn_window_min=0.25, cancel_ratio=0.15, resume_when_clear=False)


def test_without_conflict_the_backup_flies_the_default_law_bit_for_bit():
    # three aircraft on parallel tracks 30 nm apart, never within a zone of one another
    sc = Scenario("parallel", 300.0, tuple(
        Aircraft(f"AC{k}", -150.0, 30.0 * k, 0.0, 430.0 + 10 * k, 150.0, 30.0 * k, 0.0) for k in range(3)))
    plain = simulate(sc, minutes=50, model=ModelConfig(law="dnf-saturated"))
    backup = simulate(sc, minutes=50, model=ModelConfig(law="dnf-mvp"))
    assert plain.metrics.all_arrived
    assert torch.equal(plain.trajectory.states, backup.trajectory.states)
    assert torch.equal(plain.trajectory.inputs, backup.trajectory.inputs)
    assert torch.equal(plain.trajectory.active, backup.trajectory.active)


def test_the_backup_keeps_a_head_on_pair_apart_within_the_vehicle_limits():
    sc = _head_on(60.0)
    plain = simulate(sc, minutes=12, model=ModelConfig(law="dnf-saturated"))
    assert plain.metrics.los_count == 1 and plain.metrics.min_separation_nm < 3.0  # measured 2.77 nm
    backup = simulate(sc, minutes=12, model=ModelConfig(law="dnf-mvp"))
    m = backup.metrics
    assert m.los_count == 0 and m.min_separation_nm > ZONE - 0.01  # measured 6.0012 nm (6.0006 before the escapes)
    # the limits hold: speed envelope, 1 kt/s, turn rate at most g tan 30 deg / V
    traj = backup.trajectory
    speed = traj.speeds_kt[0].double()
    flying = traj.active[0, :, :-1]
    assert float(speed[traj.active[0]].min()) >= 366.0 - 1e-6 and float(speed[traj.active[0]].max()) <= 540.0 + 1e-6
    accel = ((speed[:, 1:] - speed[:, :-1]) / (traj.dt * 60.0)).abs()[flying]
    assert float(accel.max()) <= 1.0 + 1e-9
    heading = traj.states[0, :, :, 2].double()
    omega = ((heading[:, 1:] - heading[:, :-1]) / traj.dt).abs()
    limit = G_NM_PER_MIN2 * math.tan(math.radians(30.0)) / kt_to_nm_per_min(speed[:, 1:])
    assert float((omega / limit)[flying].max()) <= 1.0 + 1e-9
    assert float(omega[flying].max()) > 0.5 * float(limit[flying].min())  # it did turn


class _PlainMVPLaw(MVPBackupLaw):
    """The backup with both escapes off: BlueSky's MVP target, its speed clamped by the vehicle."""

    name = "dnf-mvp-plain"

    def __init__(self, gains=None, backup=None):
        super().__init__(gains, MVPBackup(turn_window_min=None, cancel_ratio=0.0))


def test_a_converging_ring_keeps_separation_by_turning_the_cancelled_push(monkeypatch):
    # 28 aircraft on an 80 nm ring, all to the antipodal point: neighbours' MVP pushes cancel, and
    # the plain MVP target (measured 28 pairs at 4.49 nm) leaves the ring to close; with the
    # cancelled part flown as a turn to the left the ring rotates (measured 6.000 nm, all home)
    monkeypatch.setitem(CONTROL_LAWS, _PlainMVPLaw.name, _PlainMVPLaw)
    sc = ring(28, radius_nm=80.0)
    plain = simulate(sc, minutes=25, model=ModelConfig(law=_PlainMVPLaw.name)).metrics
    assert plain.los_count > 0 and plain.min_separation_nm < 4.6
    m = simulate(sc, minutes=25, model=ModelConfig(law="dnf-mvp")).metrics
    assert m.los_count == 0 and m.min_separation_nm > ZONE - 0.01 and m.all_arrived
    assert m.max_accel_kt_s <= 1.0 + 1e-9 and m.max_bank_ratio <= 1.0 + 1e-9
    assert m.min_speed_kt >= 366.0 - 1e-6 and m.max_speed_kt <= 540.0 + 1e-6


def test_a_target_below_the_reachable_speeds_is_flown_as_a_turn():
    from nftorch.physics.backup import reachable_target

    lo, hi = 6.0, 9.0
    along = torch.tensor([5.0, 5.0, 7.0, 8.0, 0.0], dtype=torch.float64)
    lateral = torch.tensor([0.0, -1.0, 1.0, 6.0, 10.0], dtype=torch.float64)
    a, l, speed = reachable_target(along, lateral, lo, hi)
    # too slow: along-track kept, a turn to the lateral side (left without one) makes up the speed
    assert a[:2].tolist() == [5.0, 5.0] and l[0] > 0 > l[1]
    assert torch.hypot(a[:2], l[:2]).tolist() == pytest.approx([lo, lo], abs=1e-12)
    # reachable: unchanged
    assert (a[2].item(), l[2].item()) == (7.0, 1.0)
    # too fast: lateral kept (up to the top speed), along-track given up
    assert l[3].item() == 6.0 and math.hypot(a[3], l[3]) == pytest.approx(hi, abs=1e-12)
    assert (a[4].item(), l[4].item()) == (pytest.approx(0.0), 9.0)
    assert speed.tolist() == pytest.approx([lo, lo, math.hypot(7.0, 1.0), hi, hi])


def test_the_reachable_target_is_the_reference_bit_for_bit():
    from nftorch.physics.backup import reachable_target

    g = torch.Generator().manual_seed(11)
    along, lateral = (12.0 * torch.rand(4000, generator=g, dtype=torch.float64) - 6.0 for _ in range(2))
    along[:10], lateral[10:20] = 0.0, 0.0
    lo, hi = torch.full((4000,), 3.0, dtype=torch.float64), torch.full((4000,), 5.0, dtype=torch.float64)
    lo[:200], hi[:200] = -math.inf, math.inf  # not held
    for bounds in ((3.0, 5.0), (lo, hi)):
        got, want = reachable_target(along, lateral, *bounds), reference_reachable_target(along, lateral, *bounds)
        assert all(torch.equal(a, b) for a, b in zip(got, want))
        assert bool((got[2] == 3.0).any()) and bool((got[2] == 5.0).any())  # both ends reached


def test_gradients_through_a_backup_rollout_are_finite():
    # the unselected branches of the reachable target once gave 0 * inf = NaN (seen failing with a
    # plain sqrt in reachable_target)
    from dataclasses import replace

    from nftorch import MPCPlanner
    from nftorch.goals import ParamGoals
    from nftorch.physics.control import SaturatedDipolarNFLaw
    from nftorch.rollout import rollout

    sc = ring(8, radius_nm=60.0)
    planner = MPCPlanner(model=ModelConfig(law="dnf-mvp"))
    ctx = planner.context(sc)
    loop = planner.closed_loop(sc, torch.float64)
    z = torch.rand(4, 8, 1, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64).requires_grad_(True)
    x0, active = ctx.state.unsqueeze(0).expand(4, -1, -1), ctx.active.unsqueeze(0).expand(4, -1)
    traj = rollout(loop, x0, ParamGoals(z, loop, planner.config.domain), 1, 30, active, backward="autograd")
    plain_loop = replace(loop, law=SaturatedDipolarNFLaw(loop.law.gains))
    with torch.no_grad():
        plain = rollout(plain_loop, x0, ParamGoals(z, plain_loop, planner.config.domain), 1, 30, active)
    assert not torch.equal(traj.states.detach(), plain.states)  # the backup acted
    (traj.states[..., :2] ** 2).sum().backward()
    assert torch.isfinite(z.grad).all() and bool(z.grad.abs().sum() > 0)


# ---- the resume rule: an aircraft out of conflict flies on where its law would turn it into one

def _parallel_pair(turn_deg: float, turner: int):
    """Two aircraft flying east at 450 kt, 8 nm apart (no conflict: CPA 8 nm > the 6 nm zone), in
    internal units of 100 nm; the law of aircraft ``turner`` commands a turn of ``turn_deg`` towards
    the other, the other's law flies straight on. Returns the filter's inputs."""
    scale = 100.0
    x = torch.tensor([[0.0], [0.0]], dtype=torch.float64)
    y = torch.tensor([[0.0], [8.0 / scale]], dtype=torch.float64)
    theta = torch.zeros(2, 1, dtype=torch.float64)
    u = torch.full((2, 1), kt_to_nm_per_min(450.0) / scale, dtype=torch.float64)
    k_theta = MVPBackupLaw().gains.k_theta
    toward = 1.0 if turner == 0 else -1.0  # aircraft 0 turns left (north) to meet 1, 1 right
    omega = torch.zeros(2, 1, dtype=torch.float64)
    omega[turner] = toward * k_theta * math.radians(turn_deg)  # the law turns by turn_deg to its heading
    damping = torch.full((2, 1), 3.0, dtype=torch.float64)
    control = ControlOutput(damping * u * 1.01, damping, omega)  # a slight speed-up as well
    return (x, y, theta, u, theta.cos(), theta.sin(), torch.ones(2, 1, dtype=torch.bool), control), scale


@pytest.mark.parametrize("turner", [0, 1])
def test_an_aircraft_whose_law_turns_it_into_a_conflict_flies_on(turner):
    args, scale = _parallel_pair(40.0, turner)
    control = args[-1]
    law = MVPBackupLaw(backup=MVPBackup(resume_when_clear=True))
    f = law.onboard_filter(RADII / scale, scale)
    out = f(*args)
    other = 1 - turner
    # the turner holds its velocity: no turn, a = F - c u = 0
    assert float(out.omega[turner]) == 0.0
    assert float(out.forcing[turner] - out.damping[turner] * args[3][turner]) == pytest.approx(0.0, abs=1e-15)
    # the other, whose law keeps it clear, flies its law's commands
    assert float(out.omega[other]) == float(control.omega[other])
    assert float(out.forcing[other]) == float(control.forcing[other])
    # without the rule both fly their laws (neither is in conflict)
    off = MVPBackupLaw(backup=MVPBackup(resume_when_clear=False)).onboard_filter(RADII / scale, scale)
    assert all(torch.equal(a, b) for a, b in zip(off(*args), control))


def test_a_law_that_turns_clear_of_the_others_is_flown():
    args, scale = _parallel_pair(-40.0, 0)  # aircraft 0 turns away from aircraft 1
    out = MVPBackupLaw(backup=MVPBackup(resume_when_clear=True)).onboard_filter(RADII / scale, scale)(*args)
    assert all(torch.equal(a, b) for a, b in zip(out, args[-1]))


def test_the_culled_intent_test_equals_the_dense_reference():
    from nftorch.physics.mvp import candidate_pairs, intent_conflicts

    pos, vel, active, radii = _random_traffic(20, 16, seed=3)
    g = torch.Generator().manual_seed(4)
    turn = (torch.rand(vel.shape[:-1], generator=g, dtype=torch.float64) - 0.5) * 1.5  # up to 43 deg either way
    c, s = turn.cos(), turn.sin()
    intent = torch.stack((c * vel[..., 0] - s * vel[..., 1], s * vel[..., 0] + c * vel[..., 1]), -1) * 1.05
    want = reference_intent_conflicts(pos, vel, intent, active, radii, look_ahead=LOOK_AHEAD, margin=MARGIN,
                                      sensing_range=RANGE)
    comps = [t[..., k].t().contiguous() for t in (pos, vel, intent) for k in (0, 1)]  # (A, B) each
    act = active.t().contiguous()
    pairs = candidate_pairs(comps[0], comps[1], act, radii, margin=MARGIN, sensing_range=RANGE, travel=0.0)
    got = intent_conflicts(*comps, act, pairs, look_ahead=LOOK_AHEAD, sensing_range=RANGE)
    assert 0.05 < float(want.double().mean()) < 0.95
    assert torch.equal(got, want.t())


def test_the_resume_rule_keeps_separation_where_the_plain_backup_loses_it():
    # traffic-30-s2028, one of the backup's tuning encounters (never the benchmark's): the on-board layer
    # alone lost 3 pairs (2.52 nm) when aircraft out of conflict turned back to their goals together
    # (1 pair, 4.95 nm, since the bank limit is taken at the faster end of a step); holding until the law
    # is clear ("dnf-mvp-resume", the default vehicle's law since 2026-12-25): 0
    from nftorch.physics.backup import MVPResumeLaw
    from nftorch.scenario import resolve_scenario

    assert CONTROL_LAWS["dnf-mvp-resume"] is MVPResumeLaw and MVPResumeLaw().backup.resume_when_clear
    sc = resolve_scenario("traffic-30-s2028")
    plain = simulate(sc, minutes=40, model=ModelConfig(law="dnf-mvp")).metrics
    assert plain.los_count > 0 and plain.min_separation_nm < 5.0
    m = simulate(sc, minutes=40).metrics  # the default vehicle
    assert m.los_count == 0 and m.min_separation_nm > 5.0
    assert m.max_accel_kt_s <= 1.0 + 1e-9 and m.max_bank_ratio <= 1.0 + 1e-9
