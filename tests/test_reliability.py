"""Reliability: degenerate but valid configurations, numerical faults, safety at scale, reproducibility."""

import json
import math

import pytest
import torch

from nftorch import MPCPlanner, Scenario, paper3, random_encounter, ring, simulate
from nftorch.cli import main
from nftorch.errors import NumericalError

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


def test_thirty_aircraft():
    sc = ring(30)
    nf = simulate(sc, 20.0)
    assert torch.isfinite(nf.trajectory.states).all() and nf.metrics.los_count == 0
    mpc = MPCPlanner(samples=8, horizon=2, max_minutes=9.0).run(sc, progress=False)
    assert torch.isfinite(mpc.trajectory.states).all() and mpc.metrics.los_count == 0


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


def _safety_suite(n_encounters, mpc_every):
    for k in range(n_encounters):
        n = 2 + k % 9  # 2..10 aircraft
        sc = random_encounter(n, seed=1000 + k)
        nf = simulate(sc, 120.0).metrics
        assert nf.los_count == 0, (sc.name, "pure NF", nf.los_events)
        if k % mpc_every == 0:
            result = MPCPlanner(samples=16, horizon=3, max_minutes=45.0, seed=k).run(sc, progress=False)
            m = result.metrics
            assert m.los_count == 0, (sc.name, "MPC", m.los_events)
            fell_back = set(result.fallback_steps)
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


def test_safety_short_sweep():
    """A short seeded version of the property suite (the long one is marked slow)."""
    _safety_suite(12, mpc_every=3)


@pytest.mark.slow
def test_safety_property_suite_200_encounters():
    _safety_suite(200, mpc_every=1)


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
