"""The filed speed (issue 33): an aircraft with nothing in conflict flies its filed speed, never
faster, in every mode of the vehicle that holds it; a speed change is a manoeuvre the cost counts."""

from __future__ import annotations

import pytest
import torch

from nftorch import MPCPlanner, ModelConfig, simulate
from nftorch.costs import CostContext, make_cost, speed_changes_nm
from nftorch.errors import ConfigError
from nftorch.physics import adjoint
from nftorch.planner.config import MPCConfig
from nftorch.rollout import Trajectory
from nftorch.scenario import Aircraft, Scenario, resolve_scenario
from nftorch.simulation import build_closed_loop


def _alone(speed_kt: float) -> Scenario:
    """One aircraft 280 nm from its destination, nothing else in the sector."""
    return Scenario("alone", 300.0, (Aircraft("AC1", -140.0, 0.0, 0.0, speed_kt, 140.0, 0.0, 0.0),))


def _flying_speeds(traj) -> torch.Tensor:
    speed, flying = traj.speeds_kt[0].double(), traj.active[0]
    return speed[flying]


@pytest.mark.parametrize("filed_kt", [380.0, 420.0, 520.0])
def test_an_aircraft_alone_flies_its_filed_speed_within_one_percent(filed_kt):
    speeds = _flying_speeds(simulate(_alone(filed_kt), minutes=30, model=ModelConfig()).trajectory)
    assert float(speeds.max()) <= filed_kt + 1e-6
    assert float(speeds.min()) >= 0.99 * filed_kt  # 520 kt too: above the law's own settled speed


def test_without_the_filed_speed_the_law_settles_at_its_own_speed():
    slow = _flying_speeds(simulate(_alone(380.0), minutes=30, model=ModelConfig(filed_speed=False)).trajectory)
    fast = _flying_speeds(simulate(_alone(520.0), minutes=30, model=ModelConfig(filed_speed=False)).trajectory)
    assert float(slow[-1]) > 1.1 * 380.0 and float(fast[-1]) < 0.97 * 520.0


def test_planned_aircraft_are_never_faster_than_filed_and_unconflicted_ones_hold_it():
    scenario = resolve_scenario("paper3")
    result = MPCPlanner(samples=20, search_rounds=1, max_minutes=12.0, model=ModelConfig()).run(scenario)
    speed, flying = result.trajectory.speeds_kt[0].double(), result.trajectory.active[0]
    filed = torch.tensor([a.speed_kt for a in scenario.aircraft], dtype=torch.float64).unsqueeze(-1)
    assert bool((speed[flying] <= filed.expand_as(speed)[flying] + 1e-6).all())
    # the first minutes of paper3 are conflict-free (the three aircraft are 200 nm apart)
    assert bool(((speed[:, :60] - filed).abs() <= 0.01 * filed).all())


def test_the_law_brings_a_speed_above_filed_down_and_holds_one_below():
    from nftorch.physics.control import ControlOutput, hold_filed_speed
    from nftorch.physics.dynamics import step_components

    u = torch.tensor([[1.2, 0.9, 1.0]], dtype=torch.float64)
    filed = torch.tensor([[1.0]], dtype=torch.float64)
    control = hold_filed_speed(ControlOutput(torch.full_like(u, 50.0), torch.full_like(u, 6.1), u * 0),
                               torch.tensor([[1.0]], dtype=torch.float64), filed)
    out = step_components(u * 0, u * 0, u * 0, u, control, 0.1)
    assert float(out.u[0, 0]) < 1.2 and float(out.u[0, 1]) > 0.9  # towards the filed speed from both sides
    assert float(out.u[0, 2]) == pytest.approx(1.0)  # and held there
    assert bool((out.u <= 1.2).all())


def test_the_filed_speed_is_per_aircraft():
    sc = Scenario("two", 300.0, (Aircraft("A", -140.0, 0.0, 0.0, 400.0, 140.0, 0.0, 0.0),
                                 Aircraft("B", -140.0, 50.0, 0.0, 500.0, 140.0, 50.0, 0.0)))
    loop = build_closed_loop(sc, ModelConfig())
    assert (loop.filed_speed.flatten() * 300.0 * 60.0).tolist() == pytest.approx([400.0, 500.0])
    assert build_closed_loop(sc, ModelConfig.legacy()).filed_speed is None
    assert adjoint.supported(loop) is not None
    speeds = simulate(sc, minutes=20, model=ModelConfig()).trajectory.speeds_kt[0, :, -1]
    assert speeds.tolist() == pytest.approx([400.0, 500.0], rel=0.01)


def test_the_filed_speed_needs_a_bounded_law():
    with pytest.raises(ConfigError, match="cruise bound"):
        ModelConfig(law="dnf")
    assert MPCConfig().with_options(filed_speed=True).model.filed_speed
    assert ModelConfig.paper().filed_speed is False and ModelConfig().filed_speed is True


def _straight(speeds_kt: list[float], minutes: float = 3.0, dt: float = 0.1) -> Trajectory:
    """One aircraft per row flying east at a constant speed (internal units, R = 300 nm)."""
    k = int(round(minutes / dt))
    rows = []
    for v in speeds_kt:
        u = v / 60.0 / 300.0
        x = -0.5 + u * dt * torch.arange(k + 1, dtype=torch.float64)
        rows.append(torch.stack((x, torch.zeros_like(x), torch.zeros_like(x), torch.full_like(x, u)), -1))
    states = torch.stack(rows)[None]
    return Trajectory(states, torch.zeros(1, len(speeds_kt), k, 2, dtype=torch.float64),
                      torch.ones(1, len(speeds_kt), k + 1, dtype=torch.bool),
                      torch.zeros(1, len(speeds_kt), 1, 3, dtype=torch.float64), dt, k, 300.0)


def test_a_speed_change_costs_as_a_detour_of_the_same_length():
    ctx = CostContext(torch.tensor([[150.0, 0.0]], dtype=torch.float64), torch.tensor([2.5], dtype=torch.float64),
                      (366.0, 540.0), filed_speeds_kt=torch.tensor([450.0], dtype=torch.float64))
    slowed, held = _straight([420.0]), _straight([450.0])
    assert speed_changes_nm(slowed, ctx).item() == pytest.approx(30.0 * 3.0 / 60.0)  # 1.5 nm over 3 min
    assert speed_changes_nm(held, ctx).item() == pytest.approx(0.0)
    cost = make_cost("detour")
    gap = cost(slowed, ctx).value - cost(held, ctx).value
    # 1.5 nm less progress plus the detour weight on a 1.5 nm speed change
    assert gap.item() == pytest.approx(1.5 + cost.detour_weight * 1.5, rel=1e-6)
    no_filed = CostContext(ctx.destinations_nm, ctx.radii_nm, ctx.speed_limits_kt)
    assert (cost(slowed, no_filed).value - cost(held, no_filed).value).item() == pytest.approx(1.5, rel=1e-6)
