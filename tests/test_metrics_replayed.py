"""The vehicle's figures leave replayed aircraft out (issue 36): a recorded track's speed changes and
turns are the recording's, so ``Metrics``' speed and flyability figures, ``encounter_summary``'s turn
figures and ``nftorch audit``'s envelope, heading-rate and acceleration checks count only the aircraft
the vehicle flies, while separation counts everyone. A non-cooperative aircraft without a track flies
its route on the vehicle and is counted.

The geometry is tests/test_replay.py's: N (non-cooperative) replays a track east through the origin,
turning north-east there in one 10 s sample (a 45 deg turn) and speeding up 450 -> 480 kt in another
(3 kt/s); C (cooperative) crosses its route at the origin; M (non-cooperative, no track) starts 135 deg
off its route and turns onto it at the bank limit.
"""

from __future__ import annotations

import math

import pytest
import torch

from test_replay import ENTER, TURN, c_aircraft, n_track

from nftorch import cli, simulate
from nftorch.audit import audit_run, audit_tracks
from nftorch.io import read_trajectory_csv, write_run
from nftorch.metrics import compute_metrics, encounter_summary, replayed_mask, scenario_entry_samples
from nftorch.scenario import Aircraft, Scenario

JUMP = 40  # the track sample recorded at 480 kt (the others at 450 kt)


def _n_aircraft() -> Aircraft:
    rows = [r + [0.0 if r[0] < TURN else 45.0, 480.0 if k == JUMP else 450.0] for k, r in enumerate(n_track())]
    return Aircraft("N", -100.0, 0.0, 0.0, 450.0, rows[-1][1], rows[-1][2], 45.0, enter_min=ENTER,
                    cooperative=False, track=rows)


def _scenario() -> Scenario:
    m = Aircraft("M", 0.0, -150.0, 0.0, 450.0, -100.0, -250.0, 225.0, cooperative=False)
    return Scenario("replay-audit", 300.0, (c_aircraft(90.0), _n_aircraft(), m))


def _metrics(sc: Scenario, traj, replayed):
    """``compute_metrics`` of ``traj`` as ``scenario_metrics`` measures it, with ``replayed`` given."""
    return compute_metrics(traj, sc.ids, sc.radii(dtype=torch.float64), sc.speed_limits_kt, sc.direct_distance_nm(),
                           destinations_nm=sc.destinations(dtype=torch.float64)[:, :2],
                           entry_step=scenario_entry_samples(traj, sc), replayed=replayed)


@pytest.fixture(scope="module")
def run():
    sc = _scenario()
    return sc, simulate(sc, minutes=40.0, progress=False)


def test_the_vehicles_figures_leave_the_replayed_aircraft_out_and_separation_keeps_it(run) -> None:
    sc, result = run
    m, traj = result.metrics, result.trajectory
    assert m.replayed == ["N"] and m.to_dict()["replayed"] == ["N"]
    assert replayed_mask(sc).tolist() == [False, True, False]  # M, without a track, is the vehicle's
    # counted over everyone, the recording's jump and turn are the largest figures
    everyone = _metrics(sc, traj, replayed=None)
    assert everyone.replayed is None and "replayed" not in everyone.to_dict()
    assert everyone.max_accel_kt_s > 2.5 and everyone.max_bank_ratio > 2.0 and everyone.max_speed_kt > 470.0
    # the vehicle's: within its limits (1 kt/s, 30 deg bank); M's turn onto its route saturates the bank
    assert m.max_accel_kt_s <= 1.0 + 1e-9
    assert 0.99 < m.max_bank_ratio <= 1.0 + 1e-9
    assert m.max_speed_kt < 470.0 and m.max_envelope_excess_kt == 0.0
    # separation, arrivals and paths count everyone: N is C's closest
    assert m.min_separation_nm == everyone.min_separation_nm and m.los_events == everyone.los_events
    assert m.arrival_time_min == everyone.arrival_time_min and m.path_length_nm == everyone.path_length_nm
    pos = traj.positions_nm[0].double()
    both = traj.active[0, 0] & traj.active[0, 1]
    cn = float(torch.linalg.vector_norm(pos[0, both] - pos[1, both], dim=-1).min())
    assert m.min_separation_nm == pytest.approx(cn, abs=1e-9) and m.min_separation_nm >= 5.0
    speeds = tuple(a.speed_kt for a in sc.aircraft)
    assert encounter_summary(traj, m, speeds, 2.0).max_bank_deg <= 30.0 + 1e-6
    assert encounter_summary(traj, everyone, speeds, 2.0).max_bank_deg > 45.0


def test_the_audit_judges_a_replayed_aircraft_on_separation_only(run, tmp_path, capsys) -> None:
    sc, result = run
    write_run(tmp_path, result.to_dict(), result.trajectory, sc, plots=False)
    audit = audit_run(tmp_path)
    assert audit.passed and audit.replayed == ("N",) and audit.n_aircraft == 3
    assert [c.value for c in audit.aircraft["N"][1:]] == [None, None, None]
    assert audit.check("separation").aircraft == ("C", "N")
    assert audit.check("separation").value == pytest.approx(result.metrics.min_separation_nm, abs=1e-3)
    assert audit.check("acceleration").value == pytest.approx(result.metrics.max_accel_kt_s, abs=1e-3)
    assert audit.fastest.aircraft != "N" and audit.sharpest_turn.aircraft != "N"
    # the same rows judged as the vehicle's: N fails the acceleration and heading-rate checks
    tracks = read_trajectory_csv(tmp_path / "trajectory.csv")
    radii = {a.id: a.radius_nm for a in sc.aircraft}
    judged = audit_tracks(tracks, radii, sc.speed_limits_kt)
    assert judged.failing_aircraft("acceleration") == ("N",) and judged.failing_aircraft("heading_rate") == ("N",)
    assert cli.main(["audit", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "3 aircraft (1 flying recorded tracks: judged on separation only)" in out
    # every aircraft replayed: the vehicle's checks have no sample, the report still reads
    alone = audit_tracks({"N": tracks["N"]}, radii, sc.speed_limits_kt, replayed=("N",))
    assert alone.passed and alone.slowest is None and alone.check("acceleration").value is None
    text = cli.format_audit(alone)
    assert "every aircraft flies a recorded track" in text and text.endswith("audit: PASS")
    none = _metrics(sc, result.trajectory, replayed=torch.ones(3, dtype=torch.bool))
    assert math.isnan(none.max_accel_kt_s) and math.isnan(none.min_speed_kt)
    assert none.min_separation_nm == result.metrics.min_separation_nm
