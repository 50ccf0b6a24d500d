"""The flyability audit (issue 33): nftorch.audit on hand-made trajectory CSVs, ``nftorch audit`` and
its exit codes, and the flyability metrics of a real run against its audit."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cli_helpers import one_error_line
from nftorch.audit import CHECKS, AuditLimits, audit_run, audit_tracks
from nftorch.cli import main
from nftorch.errors import ConfigError
from nftorch.scenario import Aircraft, Scenario
from nftorch.units import bank_limited_turn_rate, rad_to_deg

DT = 0.1  # min between rows
STEPS = 30


def _track(speeds_kt, headings_deg, y0_nm: float) -> np.ndarray:
    """``(n, 5)`` rows ``[t, x, y, heading, speed]``: each interval flown at its later speed and heading."""
    speeds, headings = np.asarray(speeds_kt, float), np.asarray(headings_deg, float)
    step = DT * speeds[1:] / 60.0
    rad = np.radians(headings[1:])
    x = np.concatenate(([0.0], np.cumsum(step * np.cos(rad))))
    y = y0_nm + np.concatenate(([0.0], np.cumsum(step * np.sin(rad))))
    return np.column_stack((DT * np.arange(len(speeds)), x, y, np.mod(headings, 360.0), speeds))


def _write_run(directory: Path, tracks: dict[str, np.ndarray]) -> Path:
    """A run directory: ``trajectory.csv`` with 4 decimals, as nftorch writes it, and ``result.json``."""
    directory.mkdir(parents=True, exist_ok=True)
    aircraft = tuple(Aircraft(name, float(v[0, 1]), float(v[0, 2]), 0.0, float(v[0, 4]), 250.0, float(v[0, 2]), 0.0)
                     for name, v in tracks.items())
    sc = Scenario("hand-made", 300.0, aircraft, speed_limits_kt=(366.0, 540.0))
    (directory / "result.json").write_text(json.dumps({"scenario": sc.to_dict(), "metrics": {}}))
    rows = sorted(((v[k, 0], i, name, v[k]) for i, (name, v) in enumerate(tracks.items()) for k in range(len(v))),
                  key=lambda r: (r[0], r[1]))
    lines = ["t_min,id,x_nm,y_nm,heading_deg,speed_kt"]
    lines += [f"{r[0]:.4f},{name},{r[1]:.4f},{r[2]:.4f},{r[3]:.4f},{r[4]:.4f}" for _, _, name, r in rows]
    (directory / "trajectory.csv").write_text("\n".join(lines) + "\n")
    return directory


def _straight(speed_kt: float = 450.0, heading_deg: float = 0.0, y0: float = 0.0) -> np.ndarray:
    return _track([speed_kt] * (STEPS + 1), [heading_deg] * (STEPS + 1), y0)


def _bad_tracks() -> dict[str, np.ndarray]:
    """Four aircraft 50 nm apart: one straight; one whose speed jumps 400 -> 460 kt in 6 s (10 kt/s) at
    t = 1.1; one slowing to 2 kt below the envelope (364 kt) at t = 1.2 at 0.08 kt/s; one turning at
    60 deg/min across north (heading 330 -> 30 deg) with one interval at 90 deg/min ending at
    t = 1.5, at 454 kt, where a 30 deg bank allows 83.3 deg/min."""
    k = np.arange(STEPS + 1)
    jump = np.where(k <= 10, 400.0, 460.0)
    slow = 370.0 - 0.5 * np.minimum(k, np.abs(24 - k))
    rate = np.where((k >= 6) & (k <= 16), 60.0, 0.0)
    rate[15] = 90.0  # the interval ending at t = 1.5
    heading = 330.0 + np.concatenate(([0.0], np.cumsum(rate[1:] * DT)))
    return {"STRAIGHT": _straight(y0=0.0), "JUMP": _track(jump, [0.0] * (STEPS + 1), 50.0),
            "SLOW": _track(slow, [0.0] * (STEPS + 1), 100.0),
            "TURN": _track([454.0] * (STEPS + 1), heading, 150.0)}


@pytest.fixture()
def bad_run(tmp_path) -> Path:
    return _write_run(tmp_path / "bad", _bad_tracks())


@pytest.fixture()
def good_run(tmp_path) -> Path:
    return _write_run(tmp_path / "good", {"A": _straight(450.0, 0.0, 0.0), "B": _straight(500.0, 180.0, 20.0)})


# --------------------------------------------------------------------------------- audit
def test_a_straight_flight_passes_every_check(good_run):
    audit = audit_run(good_run)
    assert audit.passed and [c.name for c in audit.checks] == list(CHECKS)
    sep = audit.check("separation")
    # finite values compared: B starts 20 nm north of A and flies the other way
    assert sep.value == pytest.approx(20.0, abs=1e-3) and sep.limit == 5.0 and sep.aircraft == ("A", "B")
    assert audit.check("envelope").value == 0.0
    assert audit.check("acceleration").value == pytest.approx(0.0, abs=1e-9)
    assert audit.check("heading_rate").value == pytest.approx(0.0, abs=1e-9)
    assert (audit.slowest.value, audit.fastest.value) == (450.0, 500.0)
    assert all(c.passed for checks in audit.aircraft.values() for c in checks)


def test_each_violation_fails_its_check_only_with_its_aircraft_and_time(bad_run):
    audit = audit_run(bad_run)
    assert not audit.passed
    assert [c.passed for c in audit.checks] == [True, False, False, False]  # separation passes
    env, turn, acc = audit.check("envelope"), audit.check("heading_rate"), audit.check("acceleration")
    # 364 kt at t = 1.2; 364.5 to 365 kt, more than 0.5 kt below too, from 1.0 to 1.4
    assert (env.aircraft, env.t_min, env.value, env.limit, env.violations) == (("SLOW",), 1.2, 2.0, 0.5, 5)
    assert (acc.aircraft, acc.t_min, acc.violations) == (("JUMP",), 1.1, 1)
    assert acc.value == pytest.approx(10.0, abs=1e-4) and acc.limit == 1.0
    assert (turn.aircraft, turn.t_min, turn.violations) == (("TURN",), 1.5, 1)  # 60 deg/min across north passes
    assert turn.value == pytest.approx(90.0, abs=2e-3)
    assert turn.limit == pytest.approx(rad_to_deg(bank_limited_turn_rate(30.0, 454.0)), rel=1e-9)
    assert turn.ratio == pytest.approx(90.0 / turn.limit, rel=1e-4) and turn.speed_kt == 454.0
    # per aircraft: each fails exactly its own check
    failing = {name: [c.name for c in checks if not c.passed] for name, checks in audit.aircraft.items()}
    assert failing == {"STRAIGHT": [], "JUMP": ["acceleration"], "SLOW": ["envelope"], "TURN": ["heading_rate"]}
    assert audit.failing_aircraft("envelope") == ("SLOW",)
    assert (audit.sharpest_turn.aircraft, audit.sharpest_turn.t_min) == ("TURN", 1.5)
    assert (audit.slowest.aircraft, audit.slowest.t_min, audit.slowest.value) == ("SLOW", 1.2, 364.0)
    # the limits are arguments
    lenient = audit_run(bad_run, AuditLimits(accel_limit_kt_s=10.5, bank_deg=33.0, envelope_tolerance_kt=2.5))
    assert lenient.passed


def test_the_heading_rate_is_judged_at_the_flown_speed(tmp_path):
    # 90 deg/min needs a 7.8 deg bank at 100 kt (the 30 deg limit allows 378 deg/min there) but 32.3 deg
    # at 454 kt; 400 deg/min at 100 kt is beyond it
    limits = AuditLimits(envelope_tolerance_kt=1000.0)  # the slow aircraft leave the envelope: not checked here

    def turning(rate_deg_min: float, speed_kt: float) -> dict[str, np.ndarray]:
        heading = rate_deg_min * DT * np.arange(STEPS + 1)
        return {"T": _track([speed_kt] * (STEPS + 1), heading, 0.0)}

    verdict = {(rate, v): audit_tracks(turning(rate, v), {"T": 5.0}, (366.0, 540.0), limits).check("heading_rate")
               for rate, v in ((90.0, 100.0), (90.0, 454.0), (400.0, 100.0), (370.0, 100.0))}
    assert [verdict[k].passed for k in ((90.0, 100.0), (90.0, 454.0), (400.0, 100.0), (370.0, 100.0))] == \
        [True, False, False, True]
    assert verdict[90.0, 100.0].limit == pytest.approx(rad_to_deg(bank_limited_turn_rate(30.0, 100.0)), rel=1e-9)
    assert verdict[90.0, 100.0].ratio == pytest.approx(90.0 / 378.2, rel=1e-3)


def test_a_turn_while_slowing_is_judged_at_the_faster_end_of_its_interval():
    # slowing 402 -> 396 kt over one interval at the rate a 30 deg bank allows at 396 kt: 1.5 % beyond
    # the bank at 402 kt, the speed the interval starts at (the audit judges every speed it was flown at)
    rate = rad_to_deg(bank_limited_turn_rate(30.0, 396.0))
    speeds = [402.0] * 11 + [396.0] * (STEPS - 10)
    heading = np.concatenate((np.zeros(11), rate * DT * np.arange(1, STEPS - 9)))
    check = audit_tracks({"T": np.round(_track(speeds, heading, 0.0), 4)}, {"T": 5.0}, (366.0, 540.0),
                         AuditLimits(accel_limit_kt_s=10.0)).check("heading_rate")
    assert not check.passed
    assert check.ratio == pytest.approx(402.0 / 396.0, rel=2e-3)
    assert check.limit == pytest.approx(rad_to_deg(bank_limited_turn_rate(30.0, 402.0)), rel=1e-3)


def test_the_csv_rounding_is_no_violation_but_more_is(tmp_path):
    # a turn exactly at the bank limit, rounded to 4 decimals, passes; 1 % beyond it fails (a rate may
    # be 0.1 % high at 0.1 min between rows: each time is rounded to 1e-4 min)
    limit = rad_to_deg(bank_limited_turn_rate(30.0, 454.0))
    for factor, ok in ((1.0, True), (1.01, False)):
        heading = factor * limit * DT * np.arange(STEPS + 1)
        track = np.round(_track([454.0] * (STEPS + 1), heading, 0.0), 4)
        assert audit_tracks({"T": track}, {"T": 5.0}, (366.0, 540.0)).check("heading_rate").passed is ok


def test_separation_fails_on_the_closest_pair():
    a = _straight(450.0, 0.0, 0.0)
    b = a.copy()
    b[:, 2] += 5.0 + 0.4 * np.abs(np.arange(STEPS + 1) - 20) / 20  # closest, 5.0 nm, at t = 2.0
    c = _straight(450.0, 0.0, 60.0)
    radii = {"A": 2.5, "B": 2.6, "C": 2.5}
    audit = audit_tracks({"A": a, "B": b, "C": c}, radii, (366.0, 540.0))
    sep = audit.check("separation")
    assert not sep.passed and sep.aircraft == ("A", "B") and sep.t_min == pytest.approx(2.0)
    assert (sep.value, sep.limit, sep.violations) == (pytest.approx(5.0), 5.1, 9)  # t = 1.6 to 2.4
    assert audit.aircraft["C"][0].passed and audit.aircraft["C"][0].aircraft == ("C", "B")


def test_bad_tracks_and_limits_are_config_errors():
    t = _straight()
    with pytest.raises(ConfigError, match="times not increasing"):
        audit_tracks({"A": t[[0, 2, 1]]}, {"A": 2.5}, (366.0, 540.0))
    with pytest.raises(ConfigError, match="not in the scenario"):
        audit_tracks({"A": t}, {"B": 2.5}, (366.0, 540.0))
    with pytest.raises(ConfigError, match="bank_deg"):
        AuditLimits(bank_deg=90.0)
    single = audit_tracks({"A": t}, {"A": 2.5}, (366.0, 540.0)).check("separation")
    assert single.passed and single.value is None


# ----------------------------------------------------------------------------------- CLI
def test_cli_exit_codes_and_lines(good_run, bad_run, capsys):
    assert main(["audit", str(good_run)]) == 0
    out = capsys.readouterr().out
    assert out.count("PASS") == 5 and "FAIL" not in out  # four checks and the verdict
    assert main(["audit", str(bad_run)]) == 1
    lines = capsys.readouterr().out.splitlines()
    line = {name: next(x for x in lines if x.startswith(label)) for name, label in
            (("separation", "separation"), ("envelope", "envelope"), ("heading_rate", "heading rate"),
             ("acceleration", "acceleration"))}
    assert " PASS " in line["separation"]
    assert " FAIL " in line["envelope"] and "SLOW at 1.20 min" in line["envelope"]
    assert " FAIL " in line["heading_rate"] and "TURN at 1.50 min" in line["heading_rate"]
    assert " FAIL " in line["acceleration"] and "JUMP at 1.10 min" in line["acceleration"]
    assert lines[-1] == "audit: FAIL (envelope, heading_rate, acceleration)"
    # the options move the limits; --json prints the same audit
    assert main(["audit", str(bad_run), "--accel-limit", "10.5", "--bank-deg", "33",
                 "--envelope-tolerance", "2.5", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["passed"] is True and [c["name"] for c in doc["checks"]] == list(CHECKS)
    assert doc["limits"]["accel_limit_kt_s"] == 10.5 and doc["checks"][3]["ratio"] == pytest.approx(10 / 10.5, rel=1e-4)


def test_cli_bad_input_is_exit_2_with_one_line(tmp_path, good_run, capsys):
    assert main(["audit", str(tmp_path / "nowhere")]) == 2
    one_error_line(capsys.readouterr().err, "no such run directory")
    (good_run / "trajectory.csv").write_text("t,id\n0,A\n")
    assert main(["audit", str(good_run)]) == 2
    one_error_line(capsys.readouterr().err, "trajectory.csv", "header")
    (good_run / "result.json").unlink()
    assert main(["audit", str(good_run)]) == 2
    one_error_line(capsys.readouterr().err, "result.json", "missing")
    bad = _write_run(tmp_path / "backwards", {"A": _straight()})
    with open(bad / "trajectory.csv", "a") as f:
        f.write("0.0500,A,0.0000,0.0000,0.0000,450.0000\n")
    assert main(["audit", str(bad)]) == 2
    one_error_line(capsys.readouterr().err, "times not increasing")
    with pytest.raises(SystemExit) as e:  # argparse: a negative limit
        main(["audit", str(bad), "--accel-limit", "-1"])
    assert e.value.code == 2
    capsys.readouterr()
    assert main(["audit", str(bad), "--bank-deg", "95"]) == 2
    one_error_line(capsys.readouterr().err, "bank_deg")


# ------------------------------------------------------------------------------- metrics
def test_metrics_of_a_hand_made_trajectory():
    from nftorch.metrics import compute_metrics
    from nftorch.rollout import Trajectory

    # one aircraft, dt = 0.1 min: 400, 400, 460 kt (10 kt/s), a 9 deg turn (90 deg/min) onto 460 kt,
    # then it has arrived (inactive from sample 3): its jump to 100 kt after arrival is not flown
    r, dt = 300.0, 0.1
    speed_kt = torch.tensor([400.0, 400.0, 460.0, 460.0, 100.0], dtype=torch.float64)
    heading = torch.deg2rad(torch.tensor([0.0, 0.0, 9.0, 9.0, 90.0], dtype=torch.float64))
    states = torch.zeros(1, 1, 5, 4, dtype=torch.float64)
    states[..., 2], states[..., 3] = heading, speed_kt / 60.0 / r
    active = torch.tensor([[[True, True, True, False, False]]])
    traj = Trajectory(states, torch.zeros(1, 1, 4, 2, dtype=torch.float64), active,
                      torch.zeros(1, 1, 1, 3, dtype=torch.float64), dt, 4, r)
    m = compute_metrics(traj, ("A",), torch.tensor([2.5]), (420.0, 450.0), (100.0,))
    assert m.max_accel_kt_s == pytest.approx(10.0, rel=1e-12)
    assert m.max_turn_rate_deg_min == pytest.approx(90.0, rel=1e-12)
    assert m.max_bank_ratio == pytest.approx(math.radians(90.0) / bank_limited_turn_rate(30.0, 460.0), rel=1e-12)
    assert m.max_envelope_excess_kt == pytest.approx(20.0)  # 400 kt, 20 below; the 100 kt sample is not flown
    assert (m.min_speed_kt, m.max_speed_kt) == (400.0, 460.0)


def test_metrics_of_a_real_run_match_its_audit_and_its_inputs(tmp_path):
    # the navigation field alone (nftorch.simulate) on the vehicle before issue 33, which leaves the
    # envelope (so every figure is nonzero), written and audited
    from nftorch import simulate
    from nftorch.io import write_run
    from nftorch.scenario import paper3
    from nftorch.simulation import ModelConfig

    sc = paper3()
    result = simulate(sc, model=ModelConfig.legacy(), progress=False)
    m, traj = result.metrics, result.trajectory
    write_run(tmp_path, result.to_dict(), traj, sc, plots=False)
    audit = audit_run(tmp_path)
    values = (m.max_accel_kt_s, m.max_turn_rate_deg_min, m.max_bank_ratio, m.max_envelope_excess_kt)
    assert all(math.isfinite(v) and v > 0 for v in values), values
    # the applied inputs: a in R/min^2 (= R kt/s), omega in rad/min, over the substeps flown
    stepping = traj.active[0, :, :-1]
    assert m.max_accel_kt_s == pytest.approx(float((traj.inputs[0, ..., 0].abs() * traj.length_scale_nm)[stepping].max()),
                                             rel=1e-9)
    assert m.max_turn_rate_deg_min == pytest.approx(float(rad_to_deg(traj.inputs[0, ..., 1].abs())[stepping].max()),
                                                    rel=1e-9)
    # the default vehicle's 30 deg bank limit holds at the flown speed
    assert m.max_bank_ratio <= 1.0 + 1e-9 and audit.check("heading_rate").passed
    lo, hi = sc.speed_limits_kt
    assert m.max_envelope_excess_kt == max(lo - m.min_speed_kt, m.max_speed_kt - hi, 0.0)
    # the audit measures the same run from its CSV (4 decimals); it also sees each arrival sample
    assert audit.check("acceleration").value == pytest.approx(m.max_accel_kt_s, abs=1e-3)
    assert audit.check("heading_rate").ratio == pytest.approx(m.max_bank_ratio, abs=1e-4)
    assert audit.check("envelope").value >= m.max_envelope_excess_kt - 1e-4


def test_an_aircrafts_own_acceleration_limit_is_audited():
    # the 10 kt/s jump of JUMP passes where that aircraft may accelerate at 12 kt/s, and only there
    tracks = _bad_tracks()
    radii = {a: 2.5 for a in tracks}
    assert audit_tracks(tracks, radii, (366.0, 540.0)).failing_aircraft("acceleration") == ("JUMP",)
    own = audit_tracks(tracks, radii, (366.0, 540.0), accel_limits_kt_s={"JUMP": 12.0, "SLOW": None})
    assert own.check("acceleration").passed and own.failing_aircraft("acceleration") == ()
    strict = audit_tracks(tracks, radii, (366.0, 540.0), accel_limits_kt_s={"SLOW": 0.01})
    assert strict.failing_aircraft("acceleration") == ("JUMP", "SLOW")  # SLOW slows at 0.08 kt/s
