"""Exit gates: an aircraft with ``exit_gate_nm`` has arrived once abeam its destination within the gate."""

import pytest

from nftorch import Aircraft, MPCConfig, MPCPlanner, Scenario, resolve_scenario, simulate
from nftorch.errors import ScenarioError
from nftorch.flow import EXIT_GATE_NM


def _displaced(gate):
    # 8 nm north of its destination line's crossing and 2 nm short of it, heading east: the bank limit
    # cannot bring it into the 2 nm arrival disc before it passes abeam
    return Scenario("gate", 300.0, (Aircraft("A", -2.0, 8.0, 0.0, 450.0, 0.0, 0.0, 0.0, exit_gate_nm=gate),))


def test_an_aircraft_passing_abeam_within_its_gate_has_arrived_there_and_without_a_gate_it_comes_round():
    dt = 0.1
    gated, wide, point = (simulate(_displaced(g), minutes=30) for g in (5.0, 10.0, None))
    for run, half in ((gated, 5.0), (wide, 10.0)):
        k = round(run.metrics.arrival_time_min["A"] / dt)
        x, y = run.trajectory.positions_nm[0, 0, k].tolist()
        assert x >= 0.0 and abs(y) <= half  # abeam or past, within the gate
        x0, _ = run.trajectory.positions_nm[0, 0, k - 1].tolist()
        y0 = run.trajectory.positions_nm[0, 0, k - 1, 1].item()
        assert x0 < 0.0 or abs(y0) > half  # and not a sample earlier
    assert wide.metrics.arrival_time_min["A"] < gated.metrics.arrival_time_min["A"] < point.metrics.arrival_time_min["A"]
    assert point.metrics.path_length_nm["A"] > 1.5 * gated.metrics.path_length_nm["A"]  # the point arrival loops


def test_the_mpc_plant_flies_the_gate_too():
    config = MPCConfig().with_options(samples=8, horizon=2, max_minutes=9.0, seed=0)
    gated, point = (MPCPlanner(config).run(_displaced(g), progress=False) for g in (5.0, None))
    t = gated.metrics.arrival_time_min["A"]
    assert t is not None and t < point.metrics.arrival_time_min["A"]
    x, y = gated.trajectory.positions_nm[0, 0, round(t / 0.1)].tolist()
    assert x >= 0.0 and abs(y) <= 5.0


def test_exit_gate_round_trips_and_bad_values_are_one_line_errors():
    a = _displaced(5.0).aircraft[0]
    assert a.to_dict()["exit_gate_nm"] == 5.0 and "exit_gate_nm" not in _displaced(None).aircraft[0].to_dict()
    assert Aircraft.from_dict(a.to_dict()) == a
    for bad in (0.0, -1.0, float("nan"), True, "5"):
        with pytest.raises(ScenarioError, match="exit_gate_nm must be") as e:
            Aircraft("B", 0.0, 0.0, 0.0, 450.0, 10.0, 0.0, 0.0, exit_gate_nm=bad)
        assert "\n" not in str(e.value)


def test_every_flow_aircraft_has_the_flow_gate():
    sc = resolve_scenario("flow-5-s1")
    assert {a.exit_gate_nm for a in sc.aircraft} == {EXIT_GATE_NM}
