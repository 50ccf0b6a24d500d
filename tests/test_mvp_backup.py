"""The on-board MVP backup (issue 33): nftorch.physics.mvp.mvp_resolution against BlueSky's MVP on
hand-made pairs, and the "dnf-mvp" law (nftorch.physics.backup) on the flyable vehicle."""

from __future__ import annotations

import math

import pytest
import torch

from nftorch import ModelConfig, simulate
from nftorch.physics.backup import MVPBackup, MVPBackupLaw
from nftorch.physics.control import CONTROL_LAWS
from nftorch.physics.mvp import HEAD_ON_FRACTION, mvp_resolution
from nftorch.scenario import Aircraft, Scenario, ring
from nftorch.units import G_NM_PER_MIN2, kt_to_nm_per_min

RADII = torch.tensor([2.5, 2.5], dtype=torch.float64)
LOOK_AHEAD, MARGIN, RANGE = 5.0, 1.0, 40.0  # min, nm, nm
ZONE = 5.0 + MARGIN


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


def _head_on(gap_nm: float) -> Scenario:
    return Scenario("head-on", 300.0, (Aircraft("AC1", -gap_nm / 2, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0),
                                       Aircraft("AC2", gap_nm / 2, 0.0, 180.0, 450.0, -200.0, 0.0, 180.0)))


def test_dnf_mvp_is_registered_with_the_chosen_defaults():
    assert CONTROL_LAWS["dnf-mvp"] is MVPBackupLaw
    assert MVPBackupLaw().backup == MVPBackup(look_ahead_min=5.0, margin_nm=1.0, sensing_range_nm=40.0,
                                              turn_window_min=0.25, cancel_ratio=0.15)


def test_without_conflict_the_backup_flies_the_default_law_bit_for_bit():
    # three aircraft on parallel tracks 30 nm apart, never within a zone of one another
    sc = Scenario("parallel", 300.0, tuple(
        Aircraft(f"AC{k}", -150.0, 30.0 * k, 0.0, 430.0 + 10 * k, 150.0, 30.0 * k, 0.0) for k in range(3)))
    plain = simulate(sc, minutes=50, model=ModelConfig.flyable())
    backup = simulate(sc, minutes=50, model=ModelConfig.flyable(law="dnf-mvp"))
    assert plain.metrics.all_arrived
    assert torch.equal(plain.trajectory.states, backup.trajectory.states)
    assert torch.equal(plain.trajectory.inputs, backup.trajectory.inputs)
    assert torch.equal(plain.trajectory.active, backup.trajectory.active)


def test_the_backup_keeps_a_head_on_pair_apart_within_the_vehicle_limits():
    sc = _head_on(60.0)
    plain = simulate(sc, minutes=12, model=ModelConfig.flyable())
    assert plain.metrics.los_count == 1 and plain.metrics.min_separation_nm < 3.0  # measured 2.77 nm
    backup = simulate(sc, minutes=12, model=ModelConfig.flyable(law="dnf-mvp"))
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
    plain = simulate(sc, minutes=25, model=ModelConfig.flyable(law=_PlainMVPLaw.name)).metrics
    assert plain.los_count > 0 and plain.min_separation_nm < 4.6
    m = simulate(sc, minutes=25, model=ModelConfig.flyable(law="dnf-mvp")).metrics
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
