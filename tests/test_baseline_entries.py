"""The unresolved baseline with entries: an aircraft waits, not in the air, until its entry sample."""

import math

import pytest
import torch

from nftorch import Aircraft, Scenario
from nftorch.baseline import fly_straight
from nftorch.metrics import scenario_metrics


def _scenario(enter_min: float) -> Scenario:
    return Scenario("two", 100.0, (
        Aircraft("A", -40.0, 0.0, 0.0, 480.0, 40.0, 0.0, 0.0),
        Aircraft("B", 0.0, -40.0, 90.0, 480.0, 0.0, 40.0, 90.0, enter_min=enter_min)))


def test_a_late_aircraft_is_not_in_the_air_before_its_entry_and_flies_from_its_start_then():
    traj = fly_straight(_scenario(3.04), dt_min=0.1)
    active = traj.active[0]
    entry = round(3.04 / 0.1)  # sample 30, as the closed loop enters it
    assert not active[1, :entry].any() and active[1, entry]
    pos = traj.positions_nm[0, 1].double()
    assert torch.allclose(pos[: entry + 1], torch.tensor([0.0, -40.0], dtype=torch.float64).expand(entry + 1, 2))
    # 1 min after entry: 8 nm along its track
    assert pos[entry + 10].tolist() == pytest.approx([0.0, -32.0], abs=1e-9)
    m = scenario_metrics(traj, _scenario(3.04))
    assert m.all_arrived
    # flight time counted from entry: the direct time, (80 - 2) nm at 480 kt
    assert m.arrival_time_min["B"] - 3.0 == pytest.approx((80.0 - 2.0) / 8.0, abs=0.1)
    assert m.extra_path_fraction["B"] == pytest.approx(0.0, abs=1e-12)


def test_an_entry_moves_a_crossing_out_of_conflict():
    # at the same time both reach the centre together; B entering 3 min later passes 24 nm behind A
    together = scenario_metrics(fly_straight(_scenario(0.0)), _scenario(0.0))
    later = scenario_metrics(fly_straight(_scenario(3.0)), _scenario(3.0))
    assert together.min_separation_nm < 1.0
    assert later.min_separation_nm > 5.0 and math.isfinite(later.min_separation_nm)


# ------------------------------------------------------------------ recorded tracks (issue 36)
def _replay_scenario(gate: bool) -> Scenario:
    """tests/test_replay.py's crossing: N replays its track east then north-east through the origin, where
    C, flying north, meets it. With ``gate``, N's exit gate (20 nm, destination heading 305 deg, across
    its last leg) takes it out about 20 nm before the end of its track."""
    from test_replay import c_aircraft, n_aircraft

    n = n_aircraft()
    if gate:
        n = Aircraft("N", n.x_nm, n.y_nm, n.heading_deg, n.speed_kt, n.dest_x_nm, n.dest_y_nm, 305.0,
                     enter_min=n.enter_min, cooperative=False, track=n.track, exit_gate_nm=20.0)
    return Scenario("replay", 300.0, (c_aircraft(90.0), n))


@pytest.mark.parametrize("gate", [False, True])
def test_a_replayed_aircraft_flies_its_track_unresolved_as_in_simulate(gate):
    from nftorch import simulate
    from test_replay import expected_nm

    sc = _replay_scenario(gate)
    straight = fly_straight(sc)
    flown = simulate(sc, minutes=40.0, progress=False)
    k = min(straight.states.shape[2], flown.trajectory.states.shape[2])
    # N's samples: the replayed ones, in the air over the same samples
    assert torch.equal(straight.active[0, 1, :k], flown.trajectory.active[0, 1, :k])
    assert not straight.active[0, 1, k:].any() and not flown.trajectory.active[0, 1, k:].any()
    assert torch.allclose(straight.states[0, 1, :k], flown.trajectory.states[0, 1, :k], rtol=0, atol=1e-12)
    air = straight.active[0, 1]
    times = straight.times_min.numpy()[air.numpy()]
    assert torch.allclose(straight.positions_nm[0, 1, air].double(),
                          torch.from_numpy(expected_nm(sc.aircraft[1], times)), rtol=0, atol=1e-9)
    unresolved, resolved = scenario_metrics(straight, sc), flown.metrics
    assert unresolved.arrival_time_min["N"] == resolved.arrival_time_min["N"]
    assert unresolved.path_length_nm["N"] == pytest.approx(resolved.path_length_nm["N"], abs=1e-9)
    if gate:  # out through the gate, well before the end of its track
        assert unresolved.arrival_time_min["N"] < sc.aircraft[1].track[-1][0] - 2.0
    # unresolved, C meets N at the origin: the conflict the resolver faces
    assert unresolved.min_separation_nm < 1.0 and resolved.min_separation_nm >= 5.0
    # C still flies straight at its destination
    assert unresolved.extra_path_fraction["C"] == pytest.approx(0.0, abs=1e-12)
