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
