"""A step of a scenario with entries plans and rolls out only the aircraft it plans for (issue 36): those
in the air and those announced, as a scenario of their own, the plan scattered back; and the notice of
entries as a planner setting (``MPCConfig.announce_min``, ``MPCPlanner.plan(announced=...)``)."""

from __future__ import annotations

import argparse
import dataclasses
import math
from functools import lru_cache
from pathlib import Path

import pytest
import torch

from nftorch import MPCConfig, MPCPlanner, resolve_scenario, simulate
from nftorch.config_args import add_config_arguments, given_options
from nftorch.errors import ConfigError
from nftorch.planner.prediction import NOMINAL_Z, Announced
from nftorch.planner.runner import ground_picture, run_closed_loop
from nftorch.scenario import Aircraft, Scenario
from nftorch.simulation import entry_steps, initial_state

ROOT = Path(__file__).resolve().parents[1]
K = 300  # the step planned: 30 min into the flow
CHEAP = dict(search_rounds=1, repair_rounds=0, verify=0)  # for closed-loop runs: one round a step


@lru_cache(maxsize=1)
def _flow_step() -> tuple[Scenario, torch.Tensor, torch.Tensor]:
    """``flow-5-s1``'s first 120 min of entries (60 aircraft) and the state at 30 min: the aircraft
    entering before 50 min flown by the on-board layer, the others at their start."""
    flow = resolve_scenario("flow-5-s1")
    flow = dataclasses.replace(flow, aircraft=tuple(a for a in flow.aircraft if a.enter_min < 120.0))
    early = dataclasses.replace(flow, aircraft=tuple(a for a in flow.aircraft if a.enter_min < 50.0))
    traj = simulate(early, minutes=50.0).trajectory
    state = initial_state(flow)[0].clone()
    active = torch.zeros(flow.n_aircraft, dtype=torch.bool)
    state[: early.n_aircraft] = traj.states[0, :, K]
    active[: early.n_aircraft] = traj.active[0, :, K]
    return flow, state, active


def _known(flow: Scenario, active: torch.Tensor, config: MPCConfig) -> Announced:
    entering = entry_steps(flow, config.model.dt_min) - K
    known = ground_picture(active, entering, config.announce_steps)
    assert isinstance(known, Announced)
    return known


def _alone(flow: Scenario, index: torch.Tensor) -> Scenario:
    return dataclasses.replace(flow, aircraft=tuple(flow.aircraft[i] for i in index.tolist()))


def test_a_flow_step_is_the_plan_of_its_aircraft_alone() -> None:
    flow, state, active = _flow_step()
    planner = MPCPlanner(samples=40, search_rounds=8)  # rounds deep enough that a drawn candidate wins
    known = _known(flow, active, planner.config)
    idx = known.planned.nonzero().squeeze(-1)
    assert 0 < int(active.sum()) < idx.numel() < flow.n_aircraft  # in the air, announced, and later ones
    plan, info = planner.plan(flow, state, known, internal=True)
    alone, info_alone = MPCPlanner(samples=40, search_rounds=8).plan(_alone(flow, idx), state[idx],
                                                   Announced(known.flying[idx], known.entry_step[idx]), internal=True)
    assert torch.equal(plan.z[idx], alone.z)
    assert torch.equal(plan.goals_nm[idx], alone.goals_nm) and torch.equal(plan.goal_headings_deg[idx],
                                                                           alone.goal_headings_deg)
    for name in ("states", "inputs", "active", "goals"):
        assert torch.equal(getattr(plan.predicted, name)[0, idx], getattr(alone.predicted, name)[0]), name
    assert info.best_cost == info_alone.best_cost and info.feasible_count == info_alone.feasible_count
    assert info.best_index == info_alone.best_index >= 4  # a drawn candidate, not an anchor
    # an aircraft not planned for has no plan: the nominal z, its destination as goals, not flying
    rest = (~known.planned).nonzero().squeeze(-1)
    assert (plan.z[rest] == NOMINAL_Z).all()
    dest = torch.tensor([[a.dest_x_nm, a.dest_y_nm] for a in flow.aircraft], dtype=torch.float64)
    assert torch.allclose(plan.goals_nm[rest].double(), dest[rest, None, :].expand(-1, planner.config.horizon, -1),
                          rtol=0, atol=1e-3)
    assert not plan.predicted.active[0, rest].any()
    frozen = plan.predicted.states[0, rest]
    assert torch.equal(frozen, state[rest].to(frozen).unsqueeze(1).expand_as(frozen))


def test_aircraft_not_yet_announced_do_not_change_a_step() -> None:
    flow, state, active = _flow_step()
    cfg = MPCConfig().with_options(samples=40, search_rounds=8)
    known = _known(flow, active, cfg)
    keep = known.planned.clone()
    keep[-5:] = True  # the five last entries (over 100 min ahead) stay, the other unannounced ones go
    idx = keep.nonzero().squeeze(-1)
    assert int((~keep).sum()) > 10
    fewer = _alone(flow, idx)
    plan, info = MPCPlanner(cfg).plan(flow, state, known, internal=True)
    assert info.best_index >= 4  # a drawn candidate, not an anchor (the warm start, the direct plans)
    plan_fewer, _ = MPCPlanner(cfg).plan(fewer, state[idx], Announced(known.flying[idx], known.entry_step[idx]),
                                         internal=True)
    planned_in_fewer = known.planned[idx]
    assert torch.equal(plan.z[known.planned], plan_fewer.z[planned_in_fewer])
    assert torch.equal(plan.predicted.states[0, known.planned], plan_fewer.predicted.states[0, planned_in_fewer])


def test_a_flow_step_rolls_out_only_the_aircraft_it_plans_for() -> None:
    flow = resolve_scenario("flow-5-s1")  # its entries in the first 20 min, flown for 21 min
    flow = dataclasses.replace(flow, aircraft=tuple(a for a in flow.aircraft if a.enter_min < 20.0))
    for notice in (None, 0.0):
        planner = MPCPlanner(samples=20, max_minutes=21.0, announce_min=notice, **CHEAP)
        rolled, planned = [], []
        predict = planner._predictor.predict

        def spy(ctx, z, *args, **kw):
            rolled.append(z.shape[1])
            return predict(ctx, z, *args, **kw)

        planner._predictor.predict = spy

        def plan(scenario, state, active, previous, **kw):
            planned.append(int((active.planned if isinstance(active, Announced) else active).sum()))
            before = len(rolled)
            out = planner.plan(scenario, state, active, previous, **kw)
            assert set(rolled[before:]) == ({planned[-1]} if planned[-1] else set())  # its aircraft alone
            return out

        run = run_closed_loop(flow, planner.config, plan, planner.closed_loop(flow, torch.float64))
        flying = run.step_active().sum(-1).tolist()
        if notice == 0.0:  # the aircraft in the air alone
            assert planned == flying
        else:  # and those entering within N T = 18 min
            assert all(p >= f for p, f in zip(planned, flying)) and planned != flying
        assert len(planned) == 7 and planned[0] < flow.n_aircraft


def test_a_step_with_no_one_to_plan_for_draws_nothing() -> None:
    a = Aircraft("A", -200.0, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0, enter_min=30.0)
    b = Aircraft("B", 0.0, 200.0, 270.0, 450.0, 0.0, -200.0, 270.0, enter_min=33.0)
    s = Scenario("late", 300.0, (a, b))
    planner = MPCPlanner(samples=20, max_minutes=34.0, **CHEAP)
    seen = []

    def plan(scenario, state, active, previous, **kw):
        out = planner.plan(scenario, state, active, previous, **kw)
        seen.append(out)
        return out

    run = run_closed_loop(s, planner.config, plan, planner.closed_loop(s, torch.float64))
    assert run.mpc_steps == 12 and run.complete
    for step in range(4):  # t = 0..9: A announced from t = 12
        p, info = seen[step]
        assert info.feasible_count == 0 and info.cost_history == [] and not info.fallback
        assert (p.z == NOMINAL_Z).all() and not p.predicted.active.any()
    assert seen[4][1].feasible_count > 0 and seen[4][0].predicted.active[0, 0].any()
    assert not run.trajectory.active[0, :, :300].any() and run.trajectory.active[0, 0, 300]


def test_closed_encounters_plan_on_every_aircraft() -> None:
    s = resolve_scenario("paper3")
    planner = MPCPlanner(samples=10)
    rolled = []
    predict = planner._predictor.predict
    planner._predictor.predict = lambda ctx, z, *a, **kw: rolled.append(z.shape[1]) or predict(ctx, z, *a, **kw)
    planner.plan(s, None, torch.tensor([True, False, True]))  # an arrived aircraft stays, masked
    assert set(rolled) == {3}


# --------------------------------------------------------------------------- the notice as a setting
def test_announce_min_is_a_planner_setting() -> None:
    cfg = MPCConfig(announce_min=6.0)
    assert cfg.announce_steps == 60 and MPCConfig().announce_steps == 180  # default N T = 18 min
    d = cfg.to_dict()
    assert d["announce_min"] == 6.0 and MPCConfig.from_dict(d) == cfg
    del d["announce_min"]  # a file written before it: the horizon, as then
    assert MPCConfig.from_dict(d).announce_min is None
    assert MPCPlanner(announce_min=0).config.announce_steps == 0
    for bad in (-1.0, math.nan, math.inf, "6", True):
        with pytest.raises(ConfigError, match="announce_min must be None or a finite number of minutes >= 0"):
            MPCConfig(announce_min=bad)
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    assert given_options(parser.parse_args(["--announce-min", "4.5"])) == {"announce_min": 4.5}
    assert given_options(parser.parse_args(["--announce-min", "none"])) == {"announce_min": None}
    assert given_options(parser.parse_args([])) == {}


def test_announce_min_is_not_part_of_the_learned_proposal_planner() -> None:
    from nftorch.learned_proposal import LearnedLocalProposal, planner_digest
    from nftorch.proposals import make_proposal

    assert planner_digest(MPCConfig(announce_min=3.0)) == planner_digest(MPCConfig())
    path = ROOT / "checkpoints" / "proposal.pt"
    if not path.exists():
        pytest.skip("no trained checkpoint")
    assert isinstance(make_proposal(path, MPCConfig(announce_min=3.0).with_options(samples=30)), LearnedLocalProposal)


def test_plan_takes_the_announced_entries_as_a_keyword() -> None:
    flow, state, active = _flow_step()
    cfg = MPCConfig().with_options(samples=20, **CHEAP)
    known = _known(flow, active, cfg)
    by_object, _ = MPCPlanner(cfg).plan(flow, state, known, internal=True)
    by_keyword, _ = MPCPlanner(cfg).plan(flow, state, active, internal=True, announced=known.entry_step)
    assert torch.equal(by_object.z, by_keyword.z) and torch.equal(by_object.predicted.states, by_keyword.predicted.states)
    planner = MPCPlanner(cfg)
    with pytest.raises(ConfigError, match="either as announced= or in an Announced"):
        planner.plan(flow, state, known, internal=True, announced=known.entry_step)
    with pytest.raises(ConfigError, match="announced must be an integer"):
        planner.plan(flow, state, active, internal=True, announced=known.entry_step.double())
    with pytest.raises(ConfigError, match="in the air .* cannot be announced"):
        planner.plan(flow, state, active | (known.entry_step > 0), internal=True, announced=known.entry_step)


def test_the_closed_loop_announces_with_the_planner_setting() -> None:
    a = Aircraft("A", -200.0, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0)
    d = Aircraft("D", 0.0, 200.0, 270.0, 450.0, 0.0, -200.0, 270.0, enter_min=30.0)
    s = Scenario("late-crossing", 300.0, (a, d))
    for options, first in ((dict(announce_min=6.0), 8), (dict(), 4)):  # from t = 24 min; N T = 18: from t = 12
        planner = MPCPlanner(samples=10, max_minutes=31.0, **options, **CHEAP)
        told = []

        def plan(scenario, state, active, previous, **kw):
            told.append(isinstance(active, Announced))
            return planner.plan(scenario, state, active, previous, **kw)

        run_closed_loop(s, planner.config, plan, planner.closed_loop(s, torch.float64))
        assert told == [False] * first + [True] * (10 - first) + [False], options
