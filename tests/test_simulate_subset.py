"""simulate() of a scenario with entries flies each chunk on the aircraft in the air or entering in it."""

from __future__ import annotations

import dataclasses

import torch

import nftorch.simulation as simulation
from nftorch import resolve_scenario


def flow(minutes: float):
    sc = resolve_scenario("flow-5-s1")  # aircraft entering over hours
    return dataclasses.replace(sc, aircraft=tuple(a for a in sc.aircraft if a.enter_min < minutes - 5.0))


def test_chunks_on_the_aircraft_flying_in_them_fly_as_the_whole_scenario(monkeypatch) -> None:
    sc = flow(60.0)
    calls = []
    real_rollout = simulation.rollout

    def spy(loop, state, *args, **kwargs):
        calls.append(loop.n_aircraft)
        return real_rollout(loop, state, *args, **kwargs)

    monkeypatch.setattr(simulation, "rollout", spy)
    part = simulation.simulate(sc, minutes=60.0, chunk_min=5.0)
    assert max(calls) < sc.n_aircraft and len(calls) == 12  # no chunk flew everyone
    monkeypatch.setattr(simulation, "flying_in_chunk", lambda active, entry, n: None)  # every chunk on everyone
    whole = simulation.simulate(sc, minutes=60.0, chunk_min=5.0)
    # the same flight up to floating-point summation order (the pair sums see other aircraft lists)
    torch.testing.assert_close(part.trajectory.states, whole.trajectory.states, rtol=0, atol=1e-12)
    torch.testing.assert_close(part.trajectory.inputs, whole.trajectory.inputs, rtol=0, atol=1e-12)
    assert torch.equal(part.trajectory.active, whole.trajectory.active)
    assert torch.equal(part.trajectory.goals, whole.trajectory.goals)
    assert part.metrics.los_events == whole.metrics.los_events
    assert part.metrics.arrival_time_min == whole.metrics.arrival_time_min


def test_flying_in_chunk() -> None:
    entry = torch.tensor([-3, 0, 1, 10, 11])
    assert simulation.flying_in_chunk(None, entry, 10).tolist() == [True, True, True, True, False]
    active = torch.tensor([[True, False, False, False, False]])  # the second has arrived
    assert simulation.flying_in_chunk(active, entry, 10).tolist() == [True, False, True, True, False]


def test_the_mpc_plant_flies_each_segment_on_the_aircraft_flying_in_it(monkeypatch) -> None:
    import nftorch.planner.runner as runner
    from nftorch import MPCConfig, MPCPlanner

    sc = flow(20.0)
    cfg = MPCConfig(seed=0, max_minutes=18.0, horizon=3).with_options(samples=8)
    sizes = []
    real_rollout = runner.rollout

    def spy(loop, *args, **kwargs):
        sizes.append(loop.n_aircraft)
        return real_rollout(loop, *args, **kwargs)

    monkeypatch.setattr(runner, "rollout", spy)
    part = MPCPlanner(cfg).run(sc, progress=False)
    assert sizes[0] < sc.n_aircraft  # the first segment flies those in the air and entering in it
    monkeypatch.setattr(runner, "flying_in_chunk", lambda active, entry, n: None)
    whole = MPCPlanner(cfg).run(sc, progress=False)
    torch.testing.assert_close(part.trajectory.states, whole.trajectory.states, rtol=0, atol=1e-12)
    assert torch.equal(part.trajectory.active, whole.trajectory.active)
    assert torch.equal(part.trajectory.goals, whole.trajectory.goals)
    assert part.metrics.arrival_time_min == whole.metrics.arrival_time_min
