"""Degraded operation: each ground fault changes the run the way it says; safety stays on board."""


import math

import pytest
import torch

from broken_planners import breakable, direct_planner  # noqa: F401  (fixtures)
from nftorch import MPCConfig, MPCPlanner, ModelConfig, paper3, random_encounter, simulate
from nftorch.errors import ConfigError
from nftorch.faults import Fault, GroundLink, parse_fault

SMALL = dict(samples=16, horizon=3, max_minutes=24.0)


def _goal_changes(result):
    """(steps,) bool per aircraft: did the flown goal change at this MPC step? -> (A, steps)"""
    g = result.applied_goals_nm[..., :2]
    return (g[:, 1:] - g[:, :-1]).norm(dim=-1) > 1e-9


def test_parse_fault_specs():
    assert parse_fault("link-loss:6-15") == Fault("link-loss", 6.0, 15.0)
    assert parse_fault("link-loss:0-30:AC2,AC3").aircraft == ("AC2", "AC3")
    assert parse_fault("stale:2:3-9") == Fault("stale", 3.0, 9.0, delay_steps=2)
    assert parse_fault("no-plan:AC1").aircraft == ("AC1",)
    assert parse_fault("noise:2,3,10").sigma == (2.0, 3.0, 10.0)
    for bad in ("storm:1", "link-loss:9-3", "link-loss:abc", "stale:x", "noise:1,2", "no-plan", "noise:-1,0,0"):
        with pytest.raises(ConfigError, match="fault"):
            parse_fault(bad)


def test_unknown_aircraft_in_a_fault_is_refused():
    with pytest.raises(ConfigError, match="unknown aircraft"):
        MPCPlanner(**SMALL).run(paper3(), progress=False, faults=["no-plan:AC9"])


def test_link_loss_means_no_new_goals_in_the_window():
    sc = paper3()
    result = MPCPlanner(**SMALL).run(sc, progress=False, faults=["link-loss:6-15"])
    events = result.faults["uplink"]
    for e in events:
        blocked = 6.0 <= e["t_min"] < 15.0
        assert all((v == "blocked") == blocked for v in e["uplink"].values())
    # during the loss the aircraft fly the last received sequence (goals 1, 2 of the step-1 plan),
    # then, once it is used up (horizon 3), their final destinations
    goals = result.applied_goals_nm[..., :2]
    dest = sc.destinations()[:, :2]
    torch.testing.assert_close(goals[:, 4], dest)  # step 4 (t=12): age 3 >= horizon -> destination
    assert result.faults["faults"][0]["kind"] == "link-loss"
    assert result.metrics.los_count == 0


def test_no_plan_aircraft_flies_to_its_destination_while_others_get_plans():
    sc = paper3()
    result = MPCPlanner(**SMALL).run(sc, progress=False, faults=["no-plan:AC2"])
    goals = result.applied_goals_nm[..., :2]
    dest = sc.destinations()[:, :2]
    assert torch.allclose(goals[1], dest[1].expand_as(goals[1]))
    assert not torch.allclose(goals[0], dest[0].expand_as(goals[0]))


def test_stale_plans_are_applied_late():
    sc = paper3()
    fresh = MPCPlanner(seed=3, **SMALL).run(sc, progress=False)
    stale = MPCPlanner(seed=3, **SMALL).run(sc, progress=False, faults=["stale:1"])
    # step 0: nothing has arrived yet -> final destinations
    torch.testing.assert_close(stale.applied_goals_nm[:, 0, :2], sc.destinations()[:, :2])
    assert fresh.applied_goals_nm[:, 0, :2].sub(sc.destinations()[:, :2]).norm() > 1.0
    events = [set(e["uplink"].values()) for e in stale.faults["uplink"]]
    assert events[0] == {"waiting"} and events[1] == {"delayed"}


def test_noisy_surveillance_is_reproducible_under_a_seed():
    sc = paper3()
    a = MPCPlanner(**SMALL).run(sc, progress=False, faults=["noise:2,3,10"], fault_seed=1)
    b = MPCPlanner(**SMALL).run(sc, progress=False, faults=["noise:2,3,10"], fault_seed=1)
    c = MPCPlanner(**SMALL).run(sc, progress=False, faults=["noise:2,3,10"], fault_seed=2)
    clean = MPCPlanner(**SMALL).run(sc, progress=False)
    assert torch.equal(a.trajectory.states, b.trajectory.states)
    assert not torch.equal(a.trajectory.states, c.trajectory.states)
    assert not torch.equal(a.trajectory.states, clean.trajectory.states)


def test_ground_link_bookkeeping():
    link = GroundLink((Fault("link-loss", 3.0, 9.0),), ("A", "B"), horizon=2)
    dest = torch.zeros(2, 3, dtype=torch.float64)
    plans = [torch.full((2, 2, 3), float(k + 1), dtype=torch.float64) for k in range(5)]
    plans = [p + torch.tensor([0.0, 0.5]).view(1, 2, 1) for p in plans]  # goal j of plan k = k+1+j/2
    flown = [link.deliver(k, 3.0 * k, plans[k], dest)[:, 0].tolist() for k in range(5)]
    assert flown == [[1.0, 1.0], [1.5, 1.5], [0.0, 0.0], [4.0, 4.0], [5.0, 5.0]]


LINK_LOSSES = [("link-loss:3-30", 0), ("link-loss:6-30", 1), ("link-loss:3-30:BAW2591,BEL5HR,CFG2CY", 2),
               ("link-loss:3-30:BAW2591", 3)]


@pytest.mark.usefixtures("breakable")
@pytest.mark.parametrize("fault, seed", LINK_LOSSES)
def test_link_loss_sweep_keeps_separation(fault, seed):
    """On the recorded cluster (``_cluster``), whose conflicts come 1.6-3.6 min in, the field alone
    loses separation (4 pairs, closest 4.72 nm), and so does a planner flying the direct plan
    (4.86 nm, and nobody home in 30 min: the test below). The plans received before the link is
    lost carry the aircraft through those conflicts and home within 30 min (measured for each fault
    at planner seeds 0-3: closest 5.06-5.30 nm)."""
    result = MPCPlanner(samples=16, horizon=3, max_minutes=30.0, seed=seed).run(
        _cluster(), progress=False, faults=[fault]
    )
    assert result.metrics.los_count == 0, result.metrics.los_events
    assert result.metrics.all_arrived


def test_link_loss_sweep_needs_the_plan(direct_planner):
    """The sweep's encounter tells a planner from none: the field alone loses separation there, and
    so does a planner that flies the direct plan at every step (tests/broken_planners.py)."""
    # on the vehicle before issue 33, whose field brakes: the default's on-board backup keeps 5 nm here
    assert simulate(_cluster(), 6.0, ModelConfig.legacy()).metrics.los_count > 0
    result = MPCPlanner(samples=16, horizon=3, max_minutes=6.0, model=ModelConfig.legacy()).run(
        _cluster(), progress=False, faults=["link-loss:3-30"])
    assert result.metrics.los_count > 0


# ----------------------------------------------------------------------------------- wind
from nftorch.wind import WindConfig, WindField  # noqa: E402

WIND = WindConfig(uniform_kt=(30.0, 0.0), random_kt=20.0, correlation_nm=150.0)


def test_wind_field_statistics():
    field = WindField(WindConfig(uniform_kt=(10.0, -5.0), random_kt=20.0, correlation_nm=100.0), 300.0,
                      realisations=400, seed=0)
    q = torch.zeros(400, 1, 2, dtype=torch.float64)
    v = field.velocity(q)[:, 0] * 60 * 300  # kt
    torch.testing.assert_close(v.mean(0), torch.tensor([10.0, -5.0], dtype=torch.float64), atol=3.0, rtol=0)
    assert 16.0 < float(v[:, 0].std()) < 24.0
    far = field.velocity(q + 1.0)[:, 0] * 60 * 300  # 300 nm away: nearly uncorrelated
    near = field.velocity(q + 10.0 / 300)[:, 0] * 60 * 300  # 10 nm away: nearly the same
    assert torch.corrcoef(torch.stack((v[:, 0], near[:, 0])))[0, 1] > 0.9
    assert abs(float(torch.corrcoef(torch.stack((v[:, 0], far[:, 0])))[0, 1])) < 0.3


def test_calm_wind_is_todays_planner_and_wind_runs_are_reproducible():
    sc = paper3()
    calm = MPCPlanner(**SMALL).run(sc, progress=False, wind=WindConfig())
    none = MPCPlanner(**SMALL).run(sc, progress=False)
    assert torch.equal(calm.trajectory.states, none.trajectory.states)
    a = MPCPlanner(**SMALL).run(sc, progress=False, wind=WIND, wind_seed=4)
    b = MPCPlanner(**SMALL).run(sc, progress=False, wind=WIND, wind_seed=4)
    c = MPCPlanner(**SMALL).run(sc, progress=False, wind=WIND, wind_seed=5)
    assert torch.equal(a.trajectory.states, b.trajectory.states)
    assert not torch.equal(a.trajectory.states, c.trajectory.states)
    assert not torch.equal(a.trajectory.states, none.trajectory.states)
    assert a.to_dict()["wind"]["seed"] == 4 and a.metrics.los_count == 0


def test_expected_value_mode_evaluates_k_realisations_in_one_batch():
    sc = paper3()
    planner = MPCPlanner(samples=8, horizon=2, wind_model=WIND, wind_samples=3)
    from nftorch.simulation import initial_state

    z = torch.rand(8, 3, 2, 2, generator=torch.Generator().manual_seed(0))
    traj, ev = planner.evaluate(sc, initial_state(sc)[0], z)
    assert traj.states.shape[0] == 24 and ev.value.shape == (8,)
    # candidate-major: rows 3j..3j+2 are candidate j under realisations 0, 1, 2 (different winds)
    assert not torch.equal(traj.states[0], traj.states[1])
    per = planner.cost(traj, planner.cost_context(sc)).value.view(8, 3)
    torch.testing.assert_close(ev.value, per.mean(1))
    worst = MPCPlanner(samples=8, horizon=2, wind_model=WIND, wind_samples=3, wind_quantile=1.0)
    _, ev_w = worst.evaluate(sc, initial_state(sc)[0], z)
    torch.testing.assert_close(ev_w.value, per.max(1).values)
    with pytest.raises(ConfigError, match="wind samples"):
        MPCPlanner(wind_samples=0)


def test_only_aircraft_flying_a_cleared_plan_hold_the_envelope():
    # on the vehicle before issue 33 (the envelope held on cleared plans only): AC1 never receives a
    # plan: it flies the law's speed (which slows it below 366 kt towards its destination); the others
    # fly cleared plans and hold [366, 540] kt in every non-fallback step
    sc = random_encounter(3, seed=302)
    result = MPCPlanner(samples=16, horizon=3, max_minutes=60.0, seed=0, model=ModelConfig.legacy()).run(
        sc, progress=False, faults=["no-plan:AC1"])
    traj, s = result.trajectory, result.config.steps_per_segment
    speed, flying = traj.speeds_kt[0, :, 1:], traj.active[0, :, :-1]
    assert float(speed[0][flying[0]].min()) < 366.0 - 1.0
    for step in range(result.mpc_steps):
        if step in result.fallback_steps:
            continue
        seg = slice(step * s, (step + 1) * s)
        sp, fl = speed[1:, seg], flying[1:, seg]
        assert bool(((sp[fl] >= 366.0 - 1e-6) & (sp[fl] <= 540.0 + 1e-6)).all()), step
    assert result.metrics.los_count == 0


def test_ground_link_says_what_each_aircraft_flies_when_the_plan_does_not_reach_it():
    # A: link lost from 3 min; B: always reached; C: plans one step late
    link = GroundLink((Fault("link-loss", 3.0, 9.0, aircraft=("A",)), Fault("stale", delay_steps=1, aircraft=("C",))),
                      ("A", "B", "C"), horizon=3)
    dest = torch.full((3, 3), -1.0, dtype=torch.float64)
    plans = [torch.full((3, 3, 3), float(k + 1), dtype=torch.float64) + torch.tensor([0.0, 0.25, 0.5]).view(1, 3, 1)
             for k in range(4)]  # goal j of plan k = k + 1 + j / 4
    pinned, goals, unheld = link.unplanned(0, 0.0, dest)  # C has nothing yet: its destination, then this plan
    assert unheld.tolist() == [False, False, True]
    assert pinned.tolist() == [[False] * 3, [False] * 3, [True, False, False]]
    assert goals[2, 0, 0].item() == -1.0
    link.deliver(0, 0.0, plans[0], dest)
    pinned, goals, unheld = link.unplanned(1, 3.0, dest)  # A keeps plan 0 from goal 1 on; C gets goal 1 of plan 0
    assert unheld.tolist() == [True, False, True]
    assert pinned.tolist() == [[True] * 3, [False] * 3, [True, False, False]]
    assert goals[0, :, 0].tolist() == [1.25, 1.5, -1.0]
    assert goals[2, 0, 0].item() == 1.25
    link.deliver(1, 3.0, plans[1], dest)
    pinned, goals, unheld = link.unplanned(2, 6.0, dest)  # A: goal 2 of plan 0, then its destination
    assert goals[0, :, 0].tolist() == [1.5, -1.0, -1.0]
    assert goals[2, 0, 0].item() == 2.25
    late = GroundLink((Fault("stale", delay_steps=2),), ("A",), horizon=3)
    for k in range(2):
        late.deliver(k, 3.0 * k, plans[k][:1], dest[:1])
    pinned, goals, _ = late.unplanned(2, 6.0, dest[:1])  # flies goal 2 of plans 0 and 1, then this plan
    assert pinned.tolist() == [[True, True, False]]
    assert goals[0, :2, 0].tolist() == [1.5, 2.5]
    fault_free = GroundLink((), ("A", "B"), horizon=3)
    assert fault_free.unplanned(0, 0.0, dest[:2]) is None


def _cluster():
    """Six aircraft of the recorded 12:00 snapshot (experiments/results/traffic/recorded): BAW2591
    crosses a stream of four within its first 3 min (straight-line misses of 1.4, 2.2 and 4.9 nm)."""
    from nftorch.scenario import Aircraft, Scenario

    rows = [("BAW2591", -56.301, 39.626, 169.630, 448.974, -91.676, 45.825, 169.689),
            ("BEL5HR", -63.544, 53.294, 254.642, 411.584, -86.936, -10.468, 281.647),
            ("CFG2CY", -66.214, 40.520, 248.800, 415.047, -93.985, -30.893, 248.534),
            ("DAH2062", -80.158, 19.285, 85.156, 503.893, -70.508, 59.764, 49.309),
            ("EZY69ML", -51.505, 44.169, 160.927, 436.716, -90.742, 59.343, 148.448),
            ("RYR829J", -76.057, 14.380, 90.802, 478.302, -77.479, 59.760, 91.640)]
    ac = [Aircraft(*row) for row in rows]
    return Scenario("cluster-1200", 300.0, tuple(ac))


def test_a_link_aware_ground_clears_the_others_against_an_aircraft_it_cannot_reach():
    # BAW2591 never receives a plan and flies its field to its destination. Planned as if it flew the
    # plan, the others pass within 5 nm of it; predicted as it flies, they are cleared against it.
    sc = _cluster()
    # (on the vehicle before issue 33: the default's on-board backup keeps the blind plan apart too)
    blind = MPCPlanner(link_aware=False, model=ModelConfig.legacy()).run(sc, progress=False, faults=["no-plan:BAW2591"])
    aware = MPCPlanner(model=ModelConfig.legacy()).run(sc, progress=False, faults=["no-plan:BAW2591"])
    assert blind.metrics.los_count > 0
    assert aware.metrics.los_count == 0 and aware.metrics.all_arrived
    assert len(aware.fallback_steps) == 0


def test_a_link_aware_plan_predicts_the_unreached_aircraft_as_it_flies():
    # on the vehicle before issue 33, whose law speed differs from a plan's (at the filed speed the
    # unreached aircraft's field and the plan fly paper3's first segment within 1 nm of each other)
    sc = paper3()
    small = {**SMALL, "model": ModelConfig.legacy()}
    planner = MPCPlanner(**small)
    result = planner.run(sc, progress=False, faults=["no-plan:AC2"])
    flown = result.trajectory.positions_nm[0, 1]  # AC2, as flown
    s = result.config.steps_per_segment
    # replan step 0 the way the closed loop did and compare AC2's predicted first segment with its flight
    from nftorch.faults import GroundLink as Link
    from nftorch.planner import Unplanned
    from nftorch.simulation import initial_state

    link = Link((parse_fault("no-plan:AC2"),), sc.ids, result.config.horizon)
    loop = planner.closed_loop(sc, torch.float64)
    plan, _ = MPCPlanner(**small).plan(sc, initial_state(sc, torch.float64)[0], internal=True,
                                       unplanned=Unplanned(*link.unplanned(0, 0.0, loop.destinations)))
    predicted = plan.predicted.positions_nm[0, 1, : s + 1].double()
    assert float((predicted - flown[: s + 1]).norm(dim=-1).max()) < 0.05
    blind, _ = MPCPlanner(**small).plan(sc)
    assert float((blind.predicted.positions_nm[0, 1, : s + 1].double() - flown[: s + 1]).norm(dim=-1).max()) > 1.0


# ----------------------------------------------------------------------------- survey margin
def test_survey_error_adds_what_heading_and_speed_errors_do_over_the_period():
    link = GroundLink((Fault("noise", sigma=(2.0, 3.0, 10.0), aircraft=("A",)),), ("A", "B"), horizon=3)
    error = link.survey_error_nm(0.0, 3.0, 454.0)
    along = 454.0 * 3.0 / 60.0  # nm flown in 3 min
    assert error[0].item() == pytest.approx((2.0**2 + (along * math.radians(3.0)) ** 2 + 0.5**2) ** 0.5)
    assert error[1].item() == 0.0  # not surveyed with noise
    assert link.survey_error_nm(0.0, 0.0, 454.0)[0].item() == pytest.approx(2.0)
    assert not GroundLink((), ("A",), horizon=3).survey_error_nm(0.0, 3.0, 454.0).any()


def _crossing(offset_nm: float):
    """Two aircraft crossing at right angles, 450 kt, straight-line closest approach
    ``offset_nm / sqrt(2)`` about 9 min in: nothing else near."""
    from nftorch.scenario import Aircraft, Scenario

    return Scenario("crossing", 300.0, (Aircraft("A", -60.0, 0.0, 0.0, 450.0, 100.0, 0.0, 0.0),
                                        Aircraft("B", offset_nm, -60.0, 90.0, 450.0, offset_nm, 100.0, 90.0)))


def _predicted_separation(plan) -> float:
    pos = plan.predicted.positions_nm[0].double()
    return float((pos[0] - pos[1]).norm(dim=-1).min())


def test_a_survey_margin_clears_the_plan_with_the_pair_widened_by_both_margins():
    sc = _crossing(12.0)  # 8.5 nm apart flying straight
    plain, info = MPCPlanner(samples=32).plan(sc)
    assert not info.fallback and 8.0 < _predicted_separation(plain) < 9.0  # no manoeuvre needed at 5 nm
    widened, info = MPCPlanner(samples=32).plan(sc, margin_nm=torch.tensor([2.0, 2.0]))
    assert not info.fallback and _predicted_separation(widened) >= 9.0  # 5 nm + 2 + 2


def test_the_closed_loop_passes_a_margin_only_under_surveillance_noise():
    from nftorch.planner.runner import link_knowledge

    sc = paper3()
    planner = MPCPlanner(**SMALL)
    loop = planner.closed_loop(sc, torch.float64)
    noisy = GroundLink((parse_fault("noise:2,3,10"),), sc.ids, 3)
    kw = link_knowledge(noisy, planner.config, 0, 0.0, loop)
    assert set(kw) == {"margin_nm"} and torch.allclose(kw["margin_nm"],
                                                          noisy.survey_error_nm(0.0, 3.0, 454.0) / math.sqrt(2.0))
    off = MPCPlanner(**SMALL, survey_margin_sigmas=0.0).config
    assert link_knowledge(noisy, off, 0, 0.0, loop) == {}
    assert link_knowledge(GroundLink((parse_fault("link-loss:0-30"),), sc.ids, 3), planner.config, 0, 0.0,
                          loop).keys() == {"unplanned"}
    assert MPCConfig.paper().faults.survey_margin_sigmas == 0.0


@pytest.mark.slow
def test_noisy_surveys_cleared_with_the_margin_keep_separation_on_paper6():
    # the faults experiment's paper6 run under noise:2,3,10 (fault seed 1): cleared on the raw surveys,
    # the held plans bring AC2 and AC3 to 0.66 nm; with the margin every pair keeps 5 nm
    from nftorch import paper6

    kw = dict(samples=100, max_minutes=150.0)
    raw = MPCPlanner(**kw, survey_margin_sigmas=0.0).run(paper6(), faults=["noise:2,3,10"], fault_seed=1)
    assert raw.metrics.los_count > 0
    kept = MPCPlanner(**kw).run(paper6(), faults=["noise:2,3,10"], fault_seed=1)
    assert kept.metrics.los_count == 0 and kept.metrics.all_arrived
