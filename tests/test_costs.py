"""Costs (12)-(14) and the constraint check, against hand-computed values."""

import math

import pytest
import torch

from nftorch.costs import COSTS, CostContext, aircraft_violation, constraint_violation, heading_changes, make_cost, register_cost
from nftorch.errors import ConfigError
from nftorch.rollout import Trajectory
from nftorch.units import MIN_PER_HOUR

R = 300.0  # length scale of the hand-made trajectories (nm)


def make_traj(positions_nm, speeds_kt, headings_rad, active=None, steps_per_segment=1, dt=1.0, omega=None):
    """A (B=len, A, K+1) trajectory from nested lists in interface units."""
    pos = torch.tensor(positions_nm, dtype=torch.float64) / R  # (B, A, K+1, 2)
    speed = torch.tensor(speeds_kt, dtype=torch.float64) / (MIN_PER_HOUR * R)
    theta = torch.tensor(headings_rad, dtype=torch.float64)
    states = torch.cat((pos, theta.unsqueeze(-1), speed.unsqueeze(-1)), -1)
    b, a, k1 = speed.shape
    inputs = torch.zeros(b, a, k1 - 1, 2, dtype=torch.float64)
    if omega is not None:
        inputs[..., 1] = torch.tensor(omega, dtype=torch.float64)
    act = torch.ones(b, a, k1, dtype=torch.bool) if active is None else torch.tensor(active)
    goals = torch.zeros(b, a, (k1 - 1) // steps_per_segment, 3, dtype=torch.float64)
    return Trajectory(states, inputs, act, goals, dt, steps_per_segment, R)


CTX = CostContext(
    destinations_nm=torch.tensor([[100.0, 0.0], [0.0, 100.0]], dtype=torch.float64),
    radii_nm=torch.tensor([2.5, 2.5], dtype=torch.float64),
    speed_limits_kt=(366.0, 540.0),
)

# two aircraft, three samples (two segments of one substep), far apart
POS = [[[[0, 0], [30, 0], [60, 0]], [[0, -50], [0, -20], [0, 10]]]]
HEAD = [[[0.0, 0.1, 0.3], [math.pi / 2, math.pi / 2 + 0.2, math.pi / 2 + 0.25]]]


def test_feasibility_cost_12():
    ok = make_traj(POS, [[[454, 400, 500], [454, 450, 460]]], HEAD)
    slow = make_traj(POS, [[[454, 360, 500], [454, 450, 460]]], HEAD)
    initial_only = make_traj(POS, [[[300, 400, 500], [454, 450, 460]]], HEAD)  # the given state is not judged
    cost = make_cost("feasibility")
    assert float(cost(ok, CTX).value) == 1.0
    assert float(cost(slow, CTX).value) == 100.0
    assert float(cost(initial_only, CTX).value) == 1.0


def test_distance_cost_13():
    traj = make_traj(POS, [[[454, 400, 500], [454, 450, 460]]], HEAD)
    ev = make_cost("distance")(traj, CTX)
    assert float(ev.value) == pytest.approx(40.0 + 90.0)
    fast = make_traj(POS, [[[454, 400, 541], [454, 450, 460]]], HEAD)
    assert math.isinf(float(make_cost("distance")(fast, CTX).value))


def test_distance_is_zero_for_an_arrived_aircraft_and_its_speed_no_longer_counts():
    # aircraft 1 arrives at sample 1 (its arrival sample was flown and counts); frozen after it
    traj = make_traj(POS, [[[454, 400, 500], [454, 450, 0]]], HEAD, active=[[[True, True, True], [True, False, False]]])
    ev = make_cost("distance")(traj, CTX)
    assert float(ev.value) == pytest.approx(40.0)


def test_straightness_cost_14_literal_and_regularised():
    traj = make_traj(POS, [[[454, 400, 500], [454, 450, 460]]], HEAD)
    geo0 = math.sqrt(0.1 * 0.2)
    geo1 = math.sqrt(0.2 * 0.05)
    assert float(make_cost("straightness")(traj, CTX).value) == pytest.approx(40 * geo0 + 90 * geo1)
    e = math.radians(1.0)
    expected = 40 * math.sqrt((0.1 + e) * (0.2 + e)) + 90 * math.sqrt((0.2 + e) * (0.05 + e))
    assert float(make_cost("straightness-reg")(traj, CTX).value) == pytest.approx(expected)
    torch.testing.assert_close(heading_changes(traj)[0], torch.tensor([[0.1, 0.2], [0.2, 0.05]], dtype=torch.float64))


def test_literal_straightness_is_zeroed_by_one_straight_segment():
    head = [[[0.0, 0.0, 0.3], [math.pi / 2, math.pi / 2 + 0.2, math.pi / 2 + 0.25]]]
    traj = make_traj(POS, [[[454, 400, 500], [454, 450, 460]]], head)
    value = float(make_cost("straightness")(traj, CTX).value)
    assert value == pytest.approx(90 * math.sqrt(0.2 * 0.05))  # aircraft 0 contributes nothing
    assert float(make_cost("straightness-reg")(traj, CTX).value) > value


def test_loss_of_separation_is_infeasible():
    pos = [[[[0, 0], [30, 0], [60, 0]], [[0, -50], [28, 2], [0, 10]]]]  # 2.8 nm apart at sample 1 (< 5)
    traj = make_traj(pos, [[[454, 400, 500], [454, 450, 460]]], HEAD)
    assert float(constraint_violation(traj, CTX)) > 0
    assert math.isinf(float(make_cost("distance")(traj, CTX).value))
    no_sep = CostContext(CTX.destinations_nm, CTX.radii_nm, CTX.speed_limits_kt, check_separation=False)
    assert float(constraint_violation(traj, no_sep)) == 0


def test_aircraft_violation_names_the_aircraft_in_conflict_and_sums_to_the_total():
    # three aircraft: 0 and 1 lose separation at sample 1 (2.8 nm), 2 is far away but too slow
    pos = [[[[0, 0], [30, 0], [60, 0]], [[0, -50], [28, 2], [0, 10]], [[200, 0], [200, 30], [200, 60]]],
           [[[0, 0], [30, 0], [60, 0]], [[0, -50], [0, -20], [0, 10]], [[200, 0], [200, 30], [200, 60]]]]
    speeds = [[[454, 400, 500], [454, 450, 460], [454, 450, 300]], [[454, 400, 500], [454, 450, 460]] + [[454] * 3]]
    head = [[[0.0] * 3] * 3] * 2
    ctx = CostContext(torch.tensor([[100.0, 0.0], [0.0, 100.0], [200.0, 100.0]], dtype=torch.float64),
                      torch.tensor([2.5, 2.5, 2.5], dtype=torch.float64), (366.0, 540.0))
    traj = make_traj(pos, speeds, head)
    shares = aircraft_violation(traj, ctx)  # (2, 3)
    assert (shares[0] > 0).tolist() == [True, True, True]
    assert float(shares[0, 0]) == pytest.approx(float(shares[0, 1]))  # the pair's intrusion, split evenly
    assert float(shares[0, 2]) == pytest.approx(66.0 * 1.0)  # (366 - 300) kt for one 1-min sample
    assert (shares[1] > 0).tolist() == [False, False, False]
    torch.testing.assert_close(shares.sum(1), constraint_violation(traj, ctx))


def test_turn_rate_limit():
    traj = make_traj(POS, [[[454, 400, 500], [454, 450, 460]]], HEAD, omega=[[[0.1, 0.5], [0.0, 0.0]]])
    limited = CostContext(CTX.destinations_nm, CTX.radii_nm, CTX.speed_limits_kt, turn_rate_limit=0.3)
    assert float(constraint_violation(traj, CTX)) == 0
    assert float(constraint_violation(traj, limited)) > 0


def test_violation_ranks_candidates():
    speeds = [[[454, 360, 500], [454, 450, 460]], [[454, 300, 500], [454, 450, 460]]]
    traj = make_traj(POS * 2, speeds, HEAD * 2)
    v = constraint_violation(traj, CTX)
    assert 0 < float(v[0]) < float(v[1])
    assert float(v[0]) == pytest.approx(6.0)  # 6 kt below the envelope for one 1-minute substep


def test_registry():
    assert {"feasibility", "distance", "straightness", "straightness-reg"} <= set(COSTS)
    with pytest.raises(ConfigError, match="unknown cost"):
        make_cost("nope")

    @register_cost
    class Zero:
        name = "zero-test"

        def __call__(self, traj, ctx):
            return make_cost("feasibility")(traj, ctx)

    try:
        assert isinstance(make_cost("zero-test"), Zero)
    finally:
        COSTS.pop("zero-test")


def test_a_cost_is_refinable_only_with_a_softened_surrogate_of_its_own():
    import pytest

    from nftorch.costs import COSTS, DistanceCost, check_refinable, register_cost
    from nftorch.errors import ConfigError

    for name in ("feasibility", "distance", "straightness", "straightness-reg", "detour"):
        assert type(check_refinable(name)) is COSTS[name]

    class Hard:
        name = "test-hard-only"

        def __call__(self, traj, ctx):
            raise AssertionError

    class Changed(DistanceCost):  # changes the performance but would inherit distance's surrogate
        name = "test-changed-performance"

        def performance(self, traj, ctx):
            return super().performance(traj, ctx) * 2

    try:
        for cls in (Hard, Changed):
            register_cost(cls)
            with pytest.raises(ConfigError, match="no softened surrogate"):
                check_refinable(cls.name)
        with pytest.raises(ConfigError, match="no softened surrogate"):
            check_refinable("no-such-cost")
    finally:
        COSTS.pop(Hard.name, None)
        COSTS.pop(Changed.name, None)


def test_a_loss_of_separation_at_an_entry_sample_is_infeasible():
    # aircraft 1 enters at sample 1, 4 nm from aircraft 0, then both part: the entry sample is in the
    # air, as the metrics count it (flow-15-s100: F0398 entered 4.99 nm from F0397 in a cleared plan)
    pos = [[[[0, 0], [10, 0], [20, 0]], [[14, 0], [14, 0], [14, 30]]]]
    head = [[[0.0, 0.0, 0.0], [math.pi / 2] * 3]]
    speeds = [[[454, 454, 454], [454, 454, 454]]]
    entering = make_traj(pos, speeds, head, active=[[[True, True, True], [False, True, True]]])
    assert float(constraint_violation(entering, CTX)) > 0
    share = aircraft_violation(entering, CTX)[0]
    assert float(share[0]) == pytest.approx(float(share[1])) and float(share[1]) > 0
    later = make_traj(pos, speeds, head, active=[[[True, True, True], [False, False, True]]])  # enters at sample 2, 30 nm off
    assert float(constraint_violation(later, CTX)) == 0


def test_two_uncommanded_aircraft_are_no_plans_separation_to_keep():
    # aircraft 0 and 1 4 nm apart at sample 1: a violation unless both are uncommanded (non-cooperative)
    pos = [[[[0, 0], [10, 0], [20, 0]], [[14, 0], [14, 0], [14, 30]]]]
    head = [[[0.0, 0.0, 0.0], [math.pi / 2] * 3]]
    traj = make_traj(pos, [[[454] * 3, [454] * 3]], head)
    both = CostContext(CTX.destinations_nm, CTX.radii_nm, CTX.speed_limits_kt, uncommanded=torch.tensor([True, True]))
    one = CostContext(CTX.destinations_nm, CTX.radii_nm, CTX.speed_limits_kt, uncommanded=torch.tensor([True, False]))
    assert float(constraint_violation(traj, both)) == 0
    assert float(constraint_violation(traj, one)) == float(constraint_violation(traj, CTX)) > 0
    from nftorch.costs import SoftCostTemps, soft_barrier
    assert float(soft_barrier(traj, both, SoftCostTemps())) == 0
    assert float(soft_barrier(traj, one, SoftCostTemps())) > 0
