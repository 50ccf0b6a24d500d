"""The vehicle's limits (issue 33): a longitudinal acceleration limit and a speed envelope that can
hold in every mode, set by the model, the scenario or the aircraft, obeyed alike by the plant, the
navigation function alone and the planner's rollouts."""

from __future__ import annotations

import math

import pytest
import torch

from nftorch import MPCPlanner, ModelConfig, resolve_scenario, simulate
from nftorch.errors import ConfigError, ScenarioError
from nftorch.physics import adjoint
from nftorch.physics.control import ControlOutput
from nftorch.physics.dynamics import step_components
from nftorch.scenario import Aircraft, Scenario
from nftorch.simulation import build_closed_loop
from nftorch.units import accel_internal


def _head_on(gap_nm: float, **scenario) -> Scenario:
    return Scenario("head-on", 300.0, (Aircraft("AC1", -gap_nm / 2, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0),
                                       Aircraft("AC2", gap_nm / 2, 0.0, 180.0, 450.0, -200.0, 0.0, 180.0)),
                    **scenario)


def _speed_changes_kt_s(traj) -> torch.Tensor:
    """``(A, K)`` the speed change between samples of candidate 0, kt per second, where flying."""
    speed = traj.speeds_kt[0].double()
    flying = traj.active[0, :, 1:] & traj.active[0, :, :-1]
    rate = (speed[:, 1:] - speed[:, :-1]).abs() / (traj.dt * 60.0)
    return torch.where(flying, rate, torch.zeros_like(rate))


def test_the_acceleration_limit_bounds_every_speed_change_of_a_step():
    u = torch.tensor([[1.0, 1.0, 1.0]], dtype=torch.float64)
    control = ControlOutput(forcing=torch.tensor([[50.0, -50.0, 0.01]], dtype=torch.float64), damping=u * 0,
                            omega=u * 0)
    free = step_components(u * 0, u * 0, u * 0, u, control, 0.1)
    limited = step_components(u * 0, u * 0, u * 0, u, control, 0.1, accel_max=torch.tensor([[2.0]], dtype=torch.float64))
    assert torch.allclose(free.u, u.new_tensor([[6.0, -4.0, 1.001]]))
    assert torch.allclose(limited.u, u.new_tensor([[1.2, 0.8, 1.001]]))  # +-dt a, and a small change as it is
    assert torch.allclose(limited.accel, u.new_tensor([[2.0, -2.0, 0.01]]))


def test_the_bank_limit_holds_at_both_ends_of_a_step_whose_speed_changes():
    # a hard turn demand while the speed moves 1.0 -> 0.8 (slowing) or 1.0 -> 1.2 (speeding up): the
    # turn rate is held to g tan(phi) / V at the faster of the two speeds, so the bank is within the
    # limit at every speed the step is flown at (at the slower end alone it would be 1.25x at 1.0)
    u = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    control = ControlOutput(forcing=torch.tensor([[-50.0, 50.0]], dtype=torch.float64), damping=u * 0,
                            omega=u * 0 + 100.0)
    out = step_components(u * 0, u * 0, u * 0, u, control, 0.1, lateral_accel_max=2.0,
                          accel_max=torch.tensor([[2.0]], dtype=torch.float64))
    assert torch.allclose(out.u, u.new_tensor([[0.8, 1.2]]))
    assert torch.allclose(out.omega, u.new_tensor([[2.0 / 1.0, 2.0 / 1.2]]))  # lateral accel / faster end
    assert bool((out.omega * torch.maximum(u, out.u) <= 2.0 + 1e-12).all())


def test_the_limit_comes_from_the_aircraft_the_scenario_or_the_model():
    sc = Scenario("s", 300.0, (Aircraft("A", -50.0, 0.0, 0.0, 450.0, 50.0, 0.0, 0.0, accel_limit_kt_s=2.0),
                               Aircraft("B", -50.0, 40.0, 0.0, 450.0, 50.0, 40.0, 0.0)), accel_limit_kt_s=0.5)
    loop = build_closed_loop(sc, ModelConfig(accel_limit_kt_s=1.0))
    assert torch.allclose(loop.accel_max.flatten(), torch.tensor([accel_internal(2.0, 300.0), accel_internal(0.5, 300.0)],
                                                                 dtype=loop.accel_max.dtype))
    assert accel_internal(1.0, 300.0) == pytest.approx(1.0 / 300.0)  # 1 kt/s = 1 nm/min per minute
    no_scenario_limit = Scenario("t", 300.0, sc.aircraft)
    assert build_closed_loop(no_scenario_limit, ModelConfig(accel_limit_kt_s=1.0)).accel_max[1, 0] == pytest.approx(
        accel_internal(1.0, 300.0))
    assert build_closed_loop(no_scenario_limit, ModelConfig(accel_limit_kt_s=None)).accel_max[1, 0] == math.inf  # only A has one
    assert build_closed_loop(resolve_scenario("paper3"), ModelConfig(accel_limit_kt_s=None)).accel_max is None
    assert build_closed_loop(resolve_scenario("paper3"), ModelConfig()).accel_max.flatten().tolist() == pytest.approx(
        [accel_internal(1.0, 300.0)] * 3)  # the default vehicle: 1 kt/s
    assert Scenario.from_dict(sc.to_dict()) == sc and "accel_limit_kt_s" not in no_scenario_limit.to_dict()
    with pytest.raises(ScenarioError, match="accel_limit_kt_s"):
        Aircraft("A", 0.0, 0.0, 0.0, 450.0, 50.0, 0.0, 0.0, accel_limit_kt_s=0.0)
    with pytest.raises(ConfigError, match="accel_limit_kt_s"):
        ModelConfig(accel_limit_kt_s=-1.0)
    assert "acceleration" in adjoint.supported(build_closed_loop(sc, ModelConfig.legacy(
        bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None, accel_limit_kt_s=1.0)))


def test_the_field_alone_brakes_below_the_envelope_unless_the_vehicle_holds_it():
    sc = _head_on(60.0)
    lo, hi = sc.speed_limits_kt
    free = simulate(sc, minutes=6.0, model=ModelConfig.legacy()).trajectory
    assert float(free.speeds_kt[0].min()) < lo - 50.0  # the field brakes hard, at tens of kt/s
    assert float(_speed_changes_kt_s(free).max()) > 5.0
    held = simulate(sc, minutes=6.0, model=ModelConfig.legacy(speed_envelope="always")).trajectory
    speed = held.speeds_kt[0][held.active[0]]
    assert float(speed.min()) >= lo - 0.5 and float(speed.max()) <= hi + 0.5  # the envelope, at any rate
    flyable = simulate(sc, minutes=6.0).trajectory  # the default vehicle
    speed = flyable.speeds_kt[0][flyable.active[0]]
    assert float(speed.min()) >= lo - 0.5 and float(speed.max()) <= hi + 0.5
    assert float(_speed_changes_kt_s(flyable).max()) <= 1.0 + 1e-6


def test_a_fallback_step_is_flown_on_the_vehicles_limits_too():
    # head-on 10 nm apart: no plan keeps 5 nm, so every step falls back; the flyable vehicle holds
    # the envelope and the acceleration limit there as everywhere
    sc = _head_on(10.0)
    result = MPCPlanner(samples=24, search_rounds=2, repair_rounds=0, max_minutes=6.0,
                        model=ModelConfig(law="dnf-saturated")).run(sc)
    assert result.fallback_steps
    traj = result.trajectory
    speed = traj.speeds_kt[0][traj.active[0]]
    lo, hi = sc.speed_limits_kt
    assert float(speed.min()) >= lo - 0.5 and float(speed.max()) <= hi + 0.5
    assert float(_speed_changes_kt_s(traj).max()) <= 1.0 + 1e-6
    # the planner predicted on the same vehicle: its first plan's prediction is what was flown
    plan, info = MPCPlanner(result.config).plan(sc)
    flown = traj.positions_nm[0, :, : result.config.steps_per_segment + 1].double()
    torch.testing.assert_close(flown, plan.predicted.positions_nm[0, :, : flown.shape[1]].double(), rtol=0, atol=1e-3)


def test_the_paper_preset_keeps_the_unconstrained_vehicle():
    from nftorch import MPCConfig

    paper = MPCConfig.paper().model
    assert paper.speed_envelope == "off" and paper.accel_limit_kt_s is None and paper.bank_limit_deg is None
    assert paper.filed_speed is False and paper.law == "dnf-saturated"
    default = ModelConfig()
    assert default.accel_limit_kt_s == 1.0 and default.speed_envelope == "always" and default.bank_limit_deg == 30.0
    assert default.filed_speed and default.law == "dnf-mvp-resume"
    legacy = ModelConfig.legacy()
    assert legacy.accel_limit_kt_s is None and legacy.speed_envelope == "cleared-plans" and not legacy.filed_speed
