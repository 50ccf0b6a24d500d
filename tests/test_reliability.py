"""Reliability: degenerate but valid configurations, numerical faults, safety at scale, reproducibility."""

import json
import math
from pathlib import Path

import pytest
import torch

from broken_planners import breakable, direct_planner  # noqa: F401  (fixtures)
from nftorch import MPCPlanner, ModelConfig, Scenario, paper3, random_encounter, simulate
from nftorch.cli import main
from nftorch.errors import NumericalError
from nftorch.scenario import load_scenario

SMALL = dict(samples=16, horizon=3, max_minutes=30.0)


def _ac(i, x, y, hdg, dx, dy, speed=454.0, **kw):
    return {"id": f"AC{i}", "x_nm": x, "y_nm": y, "heading_deg": hdg, "speed_kt": speed,
            "dest_x_nm": dx, "dest_y_nm": dy, **kw}


def _scenario(name, aircraft):
    return Scenario.from_dict({"name": name, "workspace_radius_nm": 300.0, "aircraft": aircraft})


DEGENERATE = {
    "head-on on one line": [_ac(1, -150, 0, 0, 150, 0), _ac(2, 150, 0, 180, -150, 0)],
    "starts at its destination": [_ac(1, 50, 50, 0, 50, 50), _ac(2, -150, 0, 0, 150, 0)],
    "same destination": [_ac(1, -150, 0, 0, 100, 0), _ac(2, 0, -150, 90, 100, 0)],
    "next to the boundary": [_ac(1, 297.4, 0, 180, -150, 0), _ac(2, 0, -150, 90, 0, 150)],
    "speed at the envelope edges": [_ac(1, -150, 0, 0, 150, 0, speed=366.0), _ac(2, 0, -150, 90, 0, 150, speed=540.0)],
    "single aircraft": [_ac(1, -150, 0, 0, 150, 0)],
}


@pytest.mark.parametrize("case", sorted(DEGENERATE))
def test_degenerate_configurations_run_cleanly(case):
    sc = _scenario(case.replace(" ", "-"), DEGENERATE[case])
    nf = simulate(sc, 90.0)
    assert torch.isfinite(nf.trajectory.states).all()
    assert nf.metrics.los_count == 0
    mpc = MPCPlanner(**SMALL).run(sc, progress=False)
    assert torch.isfinite(mpc.trajectory.states).all() and mpc.complete
    assert mpc.metrics.los_count == 0


def test_an_aircraft_at_its_destination_has_arrived_at_once():
    sc = _scenario("at-dest", DEGENERATE["starts at its destination"])
    result = simulate(sc, 10.0)
    assert result.metrics.arrival_time_min["AC1"] == 0.0


RECORDED_1200 = (Path(__file__).resolve().parents[1]
                 / "experiments/results/traffic/recorded/switzerland-20180801T1200Z.json")


def _thirty_aircraft():
    """The traffic benchmark's recorded 12:00 snapshot (flight levels flattened): 30 aircraft, and
    conflicts from the first minutes: BAW2591 crosses a stream of four 1.6-3.6 min in."""
    sc = load_scenario(RECORDED_1200)
    assert sc.n_aircraft == 30
    return sc


#: the vehicle before issue 33 (ModelConfig.legacy()): its pairs lose separation within 2-3 min, which the
#: field's braking can avoid and a flyable vehicle cannot without the on-board backup, with which the
#: direct plan keeps 5 nm too (the encounter would not tell a planner from none)
THIRTY = dict(samples=8, horizon=2, max_minutes=9.0, model=ModelConfig.legacy())


@pytest.mark.usefixtures("breakable")
def test_thirty_aircraft():
    """Thirty aircraft where the field alone loses separation (four pairs, closest 4.71 nm): the
    planner keeps 5 nm (measured 5.30 nm; planner seeds 0-4 in float32 and float64: 5.05-5.30), a
    planner flying the direct plan does not (4.86 nm: the test below)."""
    sc = _thirty_aircraft()
    nf = simulate(sc, 9.0, THIRTY["model"])
    assert torch.isfinite(nf.trajectory.states).all() and nf.metrics.los_count > 0
    mpc = MPCPlanner(**THIRTY).run(sc, progress=False)
    assert torch.isfinite(mpc.trajectory.states).all()
    assert mpc.metrics.los_count == 0, mpc.metrics.los_events


def test_thirty_aircraft_need_the_plan(direct_planner):
    """The encounter of ``test_thirty_aircraft`` tells a planner from none: flying the direct plan at
    every step (tests/broken_planners.py) loses separation there."""
    assert MPCPlanner(**THIRTY).run(_thirty_aircraft(), progress=False).metrics.los_count > 0


def test_a_non_finite_state_stops_the_run_naming_step_aircraft_and_quantity(monkeypatch, tmp_path, capsys):
    import nftorch.planner.runner as planner_mod  # the executed segments

    real = planner_mod.rollout
    calls = {"n": 0}

    def poisoned(loop, x0, goals, *args, **kw):
        traj = real(loop, x0, goals, *args, **kw)
        if x0.shape[0] == 1 and x0.dtype == torch.float64:  # the executed segment
            calls["n"] += 1
            if calls["n"] == 2:
                traj.states[0, 1, 5, 3] = float("nan")
        return traj

    monkeypatch.setattr(planner_mod, "rollout", poisoned)
    with pytest.raises(NumericalError, match=r"MPC step 1.*speed.*'AC2'") as info:
        MPCPlanner(**SMALL).run(paper3(), progress=False)
    partial = info.value.partial
    assert partial.mpc_steps == 1 and not partial.complete
    calls["n"] = 0
    out = tmp_path / "nan"
    code = main(["run", "--scenario", "paper3", "--out", str(out), "--samples", "16", "--horizon", "3",
                 "--max-minutes", "30", "--no-plots"])
    assert code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("nftorch:")]
    assert len(err) == 1 and "MPC step 1" in err[0] and "AC2" in err[0] and "t=3.50 min" in err[0]
    saved = json.loads((out / "result.json").read_text())
    assert saved["complete"] is False and saved["mpc_steps"] == 1 and "MPC step 1" in saved["error"]


def test_non_finite_candidates_are_infeasible_not_fatal(monkeypatch):
    import nftorch.planner.prediction as planner_mod  # the candidate rollouts

    real = planner_mod.rollout

    def poisoned(loop, x0, goals, *args, **kw):
        traj = real(loop, x0, goals, *args, **kw)
        if x0.shape[0] > 1:
            traj.states[0, 0, -1, 0] = float("nan")
        return traj

    monkeypatch.setattr(planner_mod, "rollout", poisoned)
    plan, info = MPCPlanner(**SMALL).plan(paper3())
    assert info.best_index != 0 and math.isfinite(info.best_cost)


def _encounter(k):
    return random_encounter(2 + k % 9, seed=1000 + k)  # 2..10 aircraft


def _safety_suite(n_encounters, mpc_encounters, cleared=False):
    """The field alone on encounters ``0..n_encounters-1``, the planner on ``mpc_encounters``: no
    loss of separation, and the speed envelope held in every step flown on a cleared plan (with
    ``cleared``, every step's plan is cleared: no fallback step leaves the envelope unchecked)."""
    for k in range(n_encounters):
        sc = _encounter(k)
        nf = simulate(sc, 120.0).metrics
        assert nf.los_count == 0, (sc.name, "pure NF", nf.los_events)
    for k in mpc_encounters:
        sc = _encounter(k)
        result = MPCPlanner(samples=16, horizon=3, max_minutes=45.0, seed=k).run(sc, progress=False)
        m = result.metrics
        assert m.los_count == 0, (sc.name, "MPC", m.los_events)
        fell_back = set(result.fallback_steps)
        assert not (cleared and fell_back), (sc.name, "fallback steps", sorted(fell_back))
        # whenever a feasible plan was found, the executed segment stays inside the envelope
        traj = result.trajectory
        s = result.config.steps_per_segment
        for step in range(result.mpc_steps):
            if step in fell_back:
                continue
            seg = slice(step * s + 1, (step + 1) * s + 1)
            flying = traj.active[0, :, step * s : (step + 1) * s]
            speed = traj.speeds_kt[0, :, seg][flying]
            assert ((speed >= 366 - 1e-6) & (speed <= 540 + 1e-6)).all(), (sc.name, step)


#: the encounters of the short sweep the planner flies: the field alone keeps 5 nm in every encounter
#: of the sweep, so these are the ones in which a planner flying the direct plan at every step does
#: not (random-9-s1007: 4.86 nm at 21.1 min, random-10-s1008: 4.88 nm at 23.5 min; the only two of
#: encounters 0-11, four of 0-23). The planner clears every step's plan there (planner seeds 0-3:
#: no fallback step, closest 5.72-7.13 nm).
SHORT_SWEEP_MPC = (7, 8)


@pytest.mark.usefixtures("breakable")
def test_safety_short_sweep():
    """A short seeded version of the property suite (the long one is marked slow)."""
    _safety_suite(12, SHORT_SWEEP_MPC, cleared=True)


@pytest.mark.slow
def test_safety_short_sweep_needs_the_plan(direct_planner):
    """The short sweep's planner encounters tell a planner from none: flying the direct plan at every
    step (tests/broken_planners.py) loses separation in each of them."""
    for k in SHORT_SWEEP_MPC:
        result = MPCPlanner(samples=16, horizon=3, max_minutes=30.0, seed=k).run(_encounter(k), progress=False)
        assert result.metrics.los_count > 0, _encounter(k).name


@pytest.mark.slow
def test_safety_property_suite_200_encounters():
    _safety_suite(200, range(200))


def test_same_command_same_seed_same_result_json(tmp_path):
    def strip(obj):
        if isinstance(obj, dict):
            return {k: strip(v) for k, v in obj.items() if not k.endswith("_s")}
        if isinstance(obj, list):
            return [strip(v) for v in obj]
        return obj

    outs = []
    for i in range(2):
        out = tmp_path / f"r{i}"
        assert main(["run", "--scenario", "random-4-s2", "--out", str(out), "--samples", "12", "--horizon", "2",
                     "--max-minutes", "12", "--no-plots", "--fault", "noise:1,1,3"]) == 0
        outs.append(strip(json.loads((out / "result.json").read_text())))
    assert outs[0] == outs[1]
