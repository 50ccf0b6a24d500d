"""The MPC planner: API, reproducibility, fallback, goal domain, and the paper's section V behaviour."""

import math

import pytest
import torch

from broken_planners import breakable  # noqa: F401  (a fixture)
from nftorch import GoalDomain, MPCConfig, MPCPlanner, ModelConfig, paper3, paper6, random_encounter
from nftorch.errors import ConfigError
from nftorch.goals import goals_from_params
from nftorch.scenario import Scenario
from nftorch.simulation import build_closed_loop, initial_state
from nftorch.units import state_to_internal

SMALL = dict(samples=24, horizon=3, max_minutes=15.0)


@pytest.mark.usefixtures("breakable")
def test_plan_returns_goals_and_info():
    """From paper3 60 nm out, where the direct plan conflicts within the horizon (the three meet at
    the centre in 8 min), the paper's planner returns a cleared plan, not the direct one, whose goals
    lie in the goal domain, and the chain's best state."""
    sc = paper3()
    state = sc.initial_state()
    state[:, :2] *= 0.3  # 60 nm from the centre, heading for it
    planner = MPCPlanner(MPCConfig.paper(**SMALL))  # the paper's planner: every sample drawn
    plan, info = planner.plan(sc, state)
    assert plan.z.shape == (3, 3, 2) and plan.goals_nm.shape == (3, 3, 2) and plan.goal_headings_deg.shape == (3, 3)
    assert ((plan.z >= 0) & (plan.z <= 1)).all()
    # the direct plan (the nominal one: mid range, straight at the destination) conflicts; the plan
    # does not, and is what the info says it is
    internal = state_to_internal(state, sc.workspace_radius_nm)
    _, direct = planner.evaluate(sc, internal, torch.full((1, 3, 3, 2), 0.5, dtype=torch.float64))
    _, chosen = planner.evaluate(sc, internal, plan.z.unsqueeze(0))
    assert not bool(direct.feasible[0]) and 0 < float(direct.violation[0]) < math.inf
    assert bool(chosen.feasible[0]) and float(chosen.violation[0]) == 0.0
    assert not info.fallback and 0 < info.feasible_count < 24
    assert math.isfinite(info.best_cost) and float(chosen.value[0]) == pytest.approx(info.best_cost, rel=1e-6)
    assert float((plan.z - 0.5).abs().max()) > 0.05
    # Table 2: the best of the chain's states 1..maxsteps (the lowest finite cost it visited)
    assert len(info.cost_history) == 24 and 0 < info.acceptance_rate < 1
    assert info.best_cost == min(info.cost_history[1:])
    # each goal within the domain's range of where the aircraft is predicted at its segment's start,
    # in the bearing window around its destination, and inside the workspace
    domain, s = GoalDomain(), planner.config.steps_per_segment
    start = plan.predicted.positions_nm[0, :, 0 : 3 * s : s].double()  # (A, N, 2)
    goals = plan.goals_nm.double()
    reach = (goals - start).norm(dim=-1)
    assert ((reach >= domain.range_nm[0] - 1e-3) & (reach <= domain.range_nm[1] + 1e-3)).all(), reach
    to_goal, to_dest = goals - start, sc.destinations()[:, None, :2] - start
    off = torch.atan2(to_goal[..., 1], to_goal[..., 0]) - torch.atan2(to_dest[..., 1], to_dest[..., 0])
    off = torch.rad2deg(torch.remainder(off + math.pi, 2 * math.pi) - math.pi)
    assert (off.abs() <= domain.bearing_deg + 1e-3).all(), off
    limit = sc.workspace_radius_nm - sc.radii() - domain.margin_nm
    assert (goals.norm(dim=-1) <= limit[:, None] + 1e-3).all()
    assert info.plan_time_s >= info.rollout_time_s > 0


def test_plan_accepts_a_physical_state():
    sc = paper3()
    state = sc.initial_state()
    state[:, 3] = 480.0
    plan, _ = MPCPlanner(**SMALL).plan(sc, state)
    assert torch.allclose(plan.predicted.speeds_kt[0, :, 0].double(), torch.full((3,), 480.0, dtype=torch.float64))
    with pytest.raises(ConfigError, match="state must be"):
        MPCPlanner(**SMALL).plan(sc, state[:2])


def test_same_seed_same_run_and_different_seed_differs():
    # the paper's planner, whose every candidate is a seeded draw (the default resolver flies an
    # encounter without conflict on its direct plans whatever the seed)
    sc = random_encounter(3, seed=11)
    a = MPCPlanner(MPCConfig.paper(seed=5, **SMALL)).run(sc, progress=False)
    b = MPCPlanner(MPCConfig.paper(seed=5, **SMALL)).run(sc, progress=False)
    c = MPCPlanner(MPCConfig.paper(seed=6, **SMALL)).run(sc, progress=False)
    assert torch.equal(a.trajectory.states, b.trajectory.states)
    assert [i.best_cost for i in a.plan_infos] == [i.best_cost for i in b.plan_infos]
    assert not torch.equal(a.trajectory.states, c.trajectory.states)


def test_an_explicit_generator_is_used():
    sc = paper3()
    g1 = torch.Generator().manual_seed(9)
    g2 = torch.Generator().manual_seed(9)
    p1, _ = MPCPlanner(generator=g1, **SMALL).plan(sc)
    p2, _ = MPCPlanner(generator=g2, seed=123, **SMALL).plan(sc)
    assert torch.equal(p1.z, p2.z)


def test_warm_start_puts_the_shifted_previous_plan_first():
    """From the state after one MPC step, candidate 0 is the first step's plan shifted by one segment.

    That plan is feasible there (finite cost), so the comparison tells a warm start from none.
    """
    sc = paper3()
    small = {**SMALL, "model": ModelConfig.legacy()}  # at the filed speed both first candidates fly straight: equal costs
    first = MPCPlanner(**{**small, "max_minutes": 6.0}).run(sc, progress=False)
    state, active, previous = first.step_states()[1], first.step_active()[1], first.applied_z[0]
    shifted = torch.cat((previous[:, 1:], previous[:, -1:]), 1)
    planner = MPCPlanner(**small)
    _, ev = planner.evaluate(sc, state, shifted.unsqueeze(0), active)
    expected = float(ev.value[0])
    assert math.isfinite(expected)
    _, info = planner.plan(sc, state, active, previous, internal=True)
    assert info.cost_history[0] == pytest.approx(expected, rel=1e-9)
    _, cold = MPCPlanner(**{**small, "warm_start": False}).plan(sc, state, active, previous, internal=True)
    assert cold.cost_history[0] != pytest.approx(expected, rel=1e-6)


def test_no_feasible_candidate_falls_back_and_is_flagged():
    base = paper3().to_dict()
    base["speed_limits_kt"] = [600.0, 700.0]  # unreachable for this law
    sc = Scenario.from_dict(base)
    result = MPCPlanner(**SMALL).run(sc, progress=False)
    assert result.fallback_steps == list(range(result.mpc_steps))
    assert all(info.feasible_count == 0 for info in result.plan_infos)
    assert result.metrics.los_count == 0
    assert torch.isfinite(result.trajectory.states).all()


def test_config_validation():
    with pytest.raises(ConfigError, match="samples"):
        MPCConfig().with_options(samples=0)
    with pytest.raises(ConfigError, match="horizon"):
        MPCConfig(horizon=2.5)
    with pytest.raises(ConfigError, match="multiple of dt_min"):
        MPCConfig(sampling_time_min=0.25)
    with pytest.raises(ConfigError, match="unknown cost"):
        MPCConfig(cost="fastest")
    with pytest.raises(ConfigError, match="dtype"):
        MPCConfig(dtype="float16")
    with pytest.raises(ConfigError, match="unknown planner option"):
        MPCPlanner(sampels=3)
    with pytest.raises(ConfigError, match="goal range"):
        GoalDomain(range_nm=(50.0, 10.0))


def test_goals_stay_in_the_compact_domain_and_inside_the_workspace():
    sc = random_encounter(6, seed=2)
    loop = build_closed_loop(sc)
    state = initial_state(sc).expand(500, -1, -1)
    z = torch.rand(500, 6, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    domain = GoalDomain(capture=False)
    goals = goals_from_params(z, state, loop, domain)
    dist_nm = (goals[..., :2] - state[..., :2]).norm(dim=-1) * sc.workspace_radius_nm
    assert (dist_nm <= domain.range_nm[1] + 1e-6).all()
    limit = 1.0 - loop.radii - domain.margin_nm / sc.workspace_radius_nm
    assert (goals[..., :2].norm(dim=-1) <= limit + 1e-9).all()
    # bearing window around the bearing to the destination
    to_dest = loop.destinations[:, :2] - state[..., :2]
    off = torch.remainder(goals[..., 2] - torch.atan2(to_dest[..., 1], to_dest[..., 0]) + math.pi, 2 * math.pi) - math.pi
    assert (off.abs() <= math.radians(domain.bearing_deg) + 1e-9).all()


def test_capture_aims_through_the_destination():
    sc = paper3()
    loop = build_closed_loop(sc)
    state = initial_state(sc).clone()
    state[..., :2] = loop.destinations[:, :2] * 0.9  # 20 nm short of the destination
    z = torch.tensor([[[1.0, 0.0]] * 3], dtype=torch.float64)  # longest range, extreme bearing
    goal = goals_from_params(z, state, loop, GoalDomain())
    to_dest = loop.destinations[:, :2] - state[0, :, :2]
    torch.testing.assert_close(goal[0, :, 2], torch.atan2(to_dest[:, 1], to_dest[:, 0]))


def test_paper3_distance_cost_reproduces_section_vb():
    """Cost (13), 300 samples: all arrive within 60 min, no LoS, speeds inside [366, 540] en route."""
    result = MPCPlanner(cost="distance", samples=300, seed=0).run(paper3(), progress=False)
    m = result.metrics
    assert m.all_arrived and max(m.arrival_time_min.values()) < 60.0
    assert m.los_count == 0
    assert m.speed_violation_fraction == 0.0 and 366.0 <= m.min_speed_kt and m.max_speed_kt <= 540.0
    assert result.fallback_steps == []


def test_paper6_straightness_cost_reproduces_section_vc():
    result = MPCPlanner(cost="straightness", samples=300, seed=0).run(paper6(), progress=False)
    m = result.metrics
    assert m.all_arrived and m.los_count == 0
    assert m.speed_violation_fraction == 0.0


def test_float64_planning_agrees_with_float32_on_the_outcome():
    """Same decisions, costs and flown tracks up to float32 rounding; the same candidates score alike.
    On the vehicle before issue 33: at the filed speed paper3's candidates tie (all fly the same while
    nothing is in conflict), and rounding breaks the ties differently."""
    sc = paper3()
    small = {**SMALL, "model": ModelConfig.legacy()}
    r32 = MPCPlanner(dtype="float32", **small).run(sc, progress=False)
    r64 = MPCPlanner(dtype="float64", **small).run(sc, progress=False)
    assert r32.mpc_steps == r64.mpc_steps == 5
    assert r64.metrics.los_count == 0 and r32.metrics.los_count == 0
    assert [i.best_index for i in r32.plan_infos] == [i.best_index for i in r64.plan_infos]
    for a, b in zip(r32.plan_infos, r64.plan_infos):
        assert math.isfinite(b.best_cost) and a.best_cost == pytest.approx(b.best_cost, rel=1e-6)
    torch.testing.assert_close(r32.trajectory.positions_nm, r64.trajectory.positions_nm, rtol=0, atol=1e-3)
    # identical candidates (uniform draws, float64, cast by each planner) from one state
    z = torch.rand(64, 3, SMALL["horizon"], 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    state = initial_state(sc)[0]
    _, e32 = MPCPlanner(dtype="float32", **small).evaluate(sc, state, z.float())
    _, e64 = MPCPlanner(dtype="float64", **small).evaluate(sc, state, z)
    both = e32.feasible & e64.feasible
    assert both.sum() >= 10 and (e32.feasible == e64.feasible).float().mean() >= 0.9
    torch.testing.assert_close(e32.value[both].double(), e64.value[both], rtol=1e-6, atol=0)


def test_a_planner_reused_across_scenarios_rolls_out_the_right_one():
    """Regression: the closed-loop cache was keyed on id(scenario), which Python reuses."""
    from nftorch import ring

    planner = MPCPlanner(samples=4, horizon=1)
    for i in range(12):
        sc = ring(3, radius_nm=100.0 + i)
        loop = planner.closed_loop(sc, planner.dtype)
        expected = sc.destinations(dtype=planner.dtype)[:, :2] / sc.workspace_radius_nm
        torch.testing.assert_close(loop.destinations[:, :2], expected)
        del sc
    assert len(planner._loops) <= 8


def test_a_cost_without_a_softened_surrogate_is_refused_when_refinement_is_configured():
    from nftorch.costs import COSTS, DistanceCost, register_cost
    from nftorch.refine import RefineConfig

    @register_cost
    class Unsoftened(DistanceCost):
        name = "unsoftened-test"

        def performance(self, traj, ctx):
            return super().performance(traj, ctx) * 2.0

    try:
        MPCConfig(cost="unsoftened-test")  # sampling alone needs no surrogate
        with pytest.raises(ConfigError, match="softened surrogate"):
            MPCConfig(cost="unsoftened-test", refine=RefineConfig(steps=2))
    finally:
        COSTS.pop("unsoftened-test")


def test_paper_chain_rule_does_not_pin_the_warm_start_under_cost_12():
    """Issue 15: under (12) every feasible candidate costs 1. The "first" rule (states 0..K, earliest on
    ties) then always applies the warm start, candidate 0; Table 2's ``min{C_1..C_maxsteps}`` with the
    latest on ties (``chain_best="paper"``, the paper preset) applies the last feasible chain state."""
    sc = paper3()
    cfg = MPCConfig.paper(cost="feasibility", samples=60, max_minutes=15.0)
    assert cfg.search.chain_best == "paper" and MPCConfig().search.chain_best == "first"
    paper = MPCPlanner(cfg).run(sc, progress=False)
    first = MPCPlanner(MPCConfig.paper(cost="feasibility", samples=60, max_minutes=15.0, chain_best="first")).run(
        sc, progress=False)
    warm_feasible = [i for i in first.plan_infos if i.cost_history[0] == 1.0]
    assert warm_feasible and all(i.best_index == 0 for i in warm_feasible)
    assert all(i.best_index != 0 for i in paper.plan_infos)
    for info in paper.plan_infos:  # the applied candidate is the last state of cost min over states 1..K
        hist = info.cost_history[1:]
        assert info.best_cost == min(hist) and hist[-1] == min(hist)
    with pytest.raises(ConfigError, match="chain_best"):
        MPCConfig().with_options(chain_best="last")


def _cost12_arrivals(seed: int, max_minutes: float, **overrides) -> dict:
    cfg = MPCConfig.paper(cost="feasibility", samples=300, max_minutes=max_minutes, seed=seed, **overrides)
    return MPCPlanner(cfg).run(paper3(), progress=False).metrics.arrival_time_min


@pytest.mark.parametrize("seed", [2, 4])
def test_cost_12_arrives_under_the_paper_chain_rule(seed):
    """Seeds 2 and 4 are two in which, with the warm start winning every tie, an aircraft orbits its
    destination for the whole run (no arrival within 120 min); with the paper's rule all three arrive
    in about an hour (58.2 and 60.8 min). All ten seeds 0-9: the slow test below."""
    arrivals = _cost12_arrivals(seed, 70.0)
    assert all(t is not None for t in arrivals.values()), arrivals


@pytest.mark.slow
def test_cost_12_arrives_under_the_paper_chain_rule_in_ten_seeds():
    """Seeds 0-9, 300 samples: every aircraft arrives within 75 min (measured: the last arrivals are
    55.5-69.3 min, median 59.4); under the "first" rule two of the ten do not arrive in 120 min."""
    runs = {s: _cost12_arrivals(s, 75.0) for s in range(10)}
    late = {s: a for s, a in runs.items() if any(t is None for t in a.values())}
    assert not late, late


def test_the_planner_refuses_a_learned_proposal_trained_for_another_planner():
    """MPCPlanner checks a learned checkpoint against its own config (one ConfigError line, issue 34)."""
    from pathlib import Path

    from nftorch.errors import ConfigError

    root = Path(__file__).resolve().parents[1] / "checkpoints"
    with pytest.raises(ConfigError, match="proposal trained for the paper planner"):
        MPCPlanner(samples=30, proposal=str(root / "proposal_paper.pt"))
    MPCPlanner(MPCConfig.paper(cost="distance", samples=30, proposal=str(root / "proposal_paper.pt")))
    with pytest.raises(ConfigError, match="proposal trained for the default planner") as err:
        MPCPlanner(MPCConfig.paper(samples=30, proposal=str(root / "proposal.pt")))
    assert "\n" not in str(err.value)


def test_the_min_conflict_repair_draws_with_the_learned_kernel_when_the_proposal_has_one():
    from pathlib import Path

    from nftorch.learned_proposal import LearnedLocalProposal
    from nftorch.planner.step import _SINGLE_REDRAW

    assert MPCPlanner()._step.single_redraw is _SINGLE_REDRAW
    path = Path(__file__).resolve().parents[1] / "checkpoints" / "proposal.pt"
    single = MPCPlanner(samples=30, proposal=str(path))._step.single_redraw
    assert isinstance(single, LearnedLocalProposal) and single.p_involved == 0.0 and single.p_other == 0.0


def _fly_first_segment(planner, sc, state, plan):
    """The plant's flight of ``plan``'s first segment from internal ``state``, as the closed loop flies
    a cleared plan (float64, the speed hold, the plan's uplinked goals)."""
    from nftorch.rollout import hold_speed, rollout

    plant = hold_speed(planner.closed_loop(sc, torch.float64), True)
    goals = plan.predicted.goals[0].to(torch.float64)[None, :, None, :1].squeeze(-2)  # (1, A, 1, 3)
    with torch.inference_mode():
        return rollout(plant, state.unsqueeze(0), goals, 1, planner.config.steps_per_segment)


def test_a_cleared_plan_is_flown_as_checked_in_float64():
    """search.verify: the applied plan's prediction is its float64 rollout, so the plant flies its
    first segment exactly as it was checked (a float32 prediction parts from the flight in its last
    bits, and the on-board backup can grow those to nm, docs/model.md); off, it is the float32 one."""
    sc = paper3()
    state = state_to_internal(sc.initial_state(), sc.workspace_radius_nm)
    state[:, :2] *= 0.3  # 60 nm from the centre, heading for it: the search has work to do
    for verify, dtype in ((300, torch.float64), (0, torch.float32)):
        planner = MPCPlanner(**SMALL, verify=verify)
        plan, info = planner.plan(sc, state, internal=True)
        assert not info.fallback and info.verified == (verify > 0) and info.verify_rejected == 0
        assert plan.predicted.states.dtype == dtype
        s = planner.config.steps_per_segment
        flown = _fly_first_segment(planner, sc, state, plan).states[0]
        predicted = plan.predicted.states[0, :, : s + 1].double()
        if verify:
            assert torch.equal(flown, predicted)
        else:
            assert 0 < float((flown - predicted).abs().max()) < 1e-5


def test_a_plan_that_fails_its_float64_check_is_replaced_by_the_next_cleared_one(monkeypatch):
    """search.verify: when the chosen candidate's float64 prediction is infeasible (forced here), the
    step applies the next cleared candidate that holds in float64, and says so."""
    from nftorch.planner.prediction import Predictor

    sc = paper3()
    state = state_to_internal(sc.initial_state(), sc.workspace_radius_nm)
    state[:, :2] *= 0.3
    plain, info = MPCPlanner(**SMALL).plan(sc, state, internal=True)
    assert info.verified and info.verify_rejected == 0 and info.feasible_count >= 2
    evaluate = Predictor.evaluate
    checked = []

    def failing_first(self, ctx, z, held=True, plain_field=False, dtype=None):
        traj, ev = evaluate(self, ctx, z, held, plain_field, dtype)
        if dtype == torch.float64:
            checked.append(z.shape[0])
            if len(checked) == 1:  # the choice, checked alone: infeasible in float64
                ev = type(ev)(ev.value, torch.zeros_like(ev.feasible), ev.violation + 1.0)
        return traj, ev

    monkeypatch.setattr(Predictor, "evaluate", failing_first)
    replaced, info = MPCPlanner(**SMALL).plan(sc, state, internal=True)
    assert checked[0] == 1 and len(checked) == 2 and checked[1] >= 1
    assert info.verified and info.verify_rejected == 1 and not info.fallback
    assert info.best_index != MPCPlanner(**SMALL, verify=0).plan(sc, state, internal=True)[1].best_index
    assert not torch.equal(replaced.z, plain.z)
    assert replaced.predicted.states.dtype == torch.float64
