"""Resolution behaviour of the default planner (issue 13): no manoeuvre without a conflict, terminal
capture from bad angles, a flyable turn rate, and the pieces that give them (local proposal, detour
cost, bank limit, extend rule, the straight-line baseline and the extra-path metric)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from nftorch import MPCConfig, MPCPlanner, ModelConfig, resolve_scenario
from nftorch.baseline import fly_straight
from nftorch.costs import CostContext, aircraft_violation, detours_nm, make_cost, separation_violation
from nftorch.errors import ConfigError
from nftorch.goals import GoalDomain, goals_from_params
from nftorch.metrics import encounter_summary, scenario_metrics
from nftorch.planner.step import Candidates, fallback_choice, recombine
from nftorch.proposals import LocalProposal, PlanContext
from nftorch.scenario import Aircraft, Scenario
from nftorch.simulation import ModelConfig, build_closed_loop, initial_state
from nftorch.units import G_NM_PER_MIN2


def _metrics(scenario, traj):
    return scenario_metrics(traj, scenario)


def _parallel_pair(gap_nm: float = 60.0) -> Scenario:
    """Two aircraft on parallel routes ``gap_nm`` apart, in opposite directions: nothing to resolve."""
    h = gap_nm / 2
    return Scenario("parallel", 300.0, (
        Aircraft("AC1", -200.0, h, 0.0, 450.0, 200.0, h, 0.0),
        Aircraft("AC2", 200.0, -h, 180.0, 470.0, -200.0, -h, 180.0),
    ))


def test_no_manoeuvre_without_conflict():
    sc = _parallel_pair()
    base = _metrics(sc, fly_straight(sc))
    assert base.min_separation_nm > 20.0  # the unresolved baseline keeps them apart
    result = MPCPlanner(samples=40, seed=3).run(sc)
    m = result.metrics
    assert m.all_arrived and m.los_count == 0
    for name, extra in m.extra_path_fraction.items():
        assert extra is not None and abs(extra) < 0.005, (name, extra)
    assert not result.fallback_steps


def test_direct_flight_has_zero_extra_path():
    sc = _parallel_pair()
    m = _metrics(sc, fly_straight(sc))
    assert all(abs(v) < 1e-9 for v in m.extra_path_fraction.values())  # not -Delta/direct
    s = encounter_summary(fly_straight(sc), m, (450.0, 470.0), 2.0)
    assert s.all_arrived and abs(s.mean_delay_min) <= 0.1 and s.max_turn_rate_deg_min == 0.0
    assert s.max_time_ratio == pytest.approx(1.0, abs=0.003)  # arrival over (direct - Delta) / speed


def test_the_time_ratio_skips_routes_shorter_than_a_minute():
    # AC3 starts 0.2 nm outside its arrival disc: its arrival time is one sample, 4x its 1.6 s direct time
    sc = Scenario("short", 300.0, _parallel_pair().aircraft + (Aircraft("AC3", 0.0, 100.0, 0.0, 450.0, 2.2, 100.0, 0.0),))
    traj = fly_straight(sc)
    s = encounter_summary(traj, _metrics(sc, traj), (450.0, 470.0, 450.0), 2.0)
    assert s.all_arrived and s.max_time_ratio == pytest.approx(1.0, abs=0.003)  # AC3 not in the ratio
    assert s.max_delay_min < 0.2  # its delay still counts


def test_straight_baseline_finds_the_conflict():
    sc = resolve_scenario("paper3")  # three aircraft through the centre at once
    traj = fly_straight(sc)
    m = _metrics(sc, traj)
    assert m.los_count == 3 and m.min_separation_nm < 1.0 and m.all_arrived
    assert m.arrival_time_min["AC1"] == pytest.approx((400.0 - 2.0) / 454.0 * 60.0, abs=0.1)


def _one_aircraft_near_destination(bearing_off_deg: float) -> Scenario:
    """An aircraft 6 nm from its destination, heading ``bearing_off_deg`` away from it."""
    return Scenario("terminal", 300.0, (
        Aircraft("AC1", 0.0, 0.0, bearing_off_deg, 450.0, 6.0, 0.0, 0.0),
    ))


@pytest.mark.parametrize("off", [60.0, 100.0, 150.0])
def test_terminal_capture_from_bad_angles(off):
    sc = _one_aircraft_near_destination(off)
    result = MPCPlanner(samples=20, seed=0, max_minutes=30.0).run(sc)
    t = result.metrics.arrival_time_min["AC1"]
    assert t is not None and t < 10.0  # on the next try, not after circling


def test_without_extend_the_bad_angle_circles():
    """The failure the extend rule removes (so the test above can fail), without the terminal
    pursuit, which removes it on its own (tests/test_terminal.py)."""
    sc = _one_aircraft_near_destination(100.0)
    cfg = MPCConfig().with_options(samples=20, seed=0, max_minutes=30.0, domain=GoalDomain(extend=False),
                    model=ModelConfig(terminal_range_nm=None))
    assert MPCPlanner(cfg).run(sc).metrics.arrival_time_min["AC1"] is None
    assert MPCPlanner(replace(cfg, model=ModelConfig())).run(sc).metrics.arrival_time_min["AC1"] < 10.0


def test_extend_rule_places_goal_ahead_when_destination_unreachable():
    sc = _one_aircraft_near_destination(100.0)
    loop = build_closed_loop(sc, ModelConfig(), torch.float64)
    state = initial_state(sc)  # (1, 1, 4)
    z = torch.tensor([[[1.0, 0.5]]], dtype=torch.float64)
    goal = goals_from_params(z, state, loop, GoalDomain())
    assert float(goal[0, 0, 2]) == pytest.approx(math.radians(100.0))  # straight on
    goal = goals_from_params(z, state, loop, GoalDomain(extend=False))
    assert float(goal[0, 0, 2]) == pytest.approx(0.0)  # aimed at the destination


def test_executed_turn_rate_respects_the_bank_limit():
    sc = _one_aircraft_near_destination(150.0)
    traj = MPCPlanner(samples=20, seed=0, max_minutes=15.0).run(sc).trajectory
    flying = traj.active[0, 0, :-1]
    omega = traj.inputs[0, 0, :, 1].abs()[flying]
    v = traj.speeds_kt[0, 0, 1:][flying] / 60.0
    limit = G_NM_PER_MIN2 * math.tan(math.radians(30.0)) / v
    assert float(omega.max()) > 0.5 * float(limit.min())  # it does turn hard
    assert bool((omega <= limit * (1 + 1e-9)).all())


def test_no_bank_limit_turns_faster():
    sc = _one_aircraft_near_destination(150.0)
    cfg = MPCConfig().with_options(samples=20, seed=0, max_minutes=15.0, model=ModelConfig(bank_limit_deg=None))
    traj = MPCPlanner(cfg).run(sc).trajectory
    rate = torch.rad2deg(traj.inputs[0, 0, :, 1].abs().max())
    assert float(rate) > 100.0  # deg/min: more than a 30 degree bank allows at cruise


def _context(involved):
    sc = resolve_scenario("traffic-4-s9")
    loop = build_closed_loop(sc, ModelConfig(), torch.float64)
    n = sc.n_aircraft
    anchors = torch.stack([torch.full((n, 6, 2), 0.25, dtype=torch.float64),
                           torch.full((n, 6, 2), 0.75, dtype=torch.float64)])
    return PlanContext(initial_state(sc)[0], torch.ones(n, dtype=torch.bool), loop.destinations, loop.radii, 6,
                       300.0, anchors=anchors, involved=torch.tensor(involved))


def test_local_proposal_redraws_only_involved_aircraft():
    ctx = _context([True, False, True, False])
    z, log_g = LocalProposal(p_involved=0.5, p_other=0.0).sample(ctx, 400, torch.Generator().manual_seed(0))
    assert z.shape == (400, 4, 6, 2) and torch.all(log_g == 0)
    is_anchor = ((z == 0.25) | (z == 0.75)).flatten(2).all(-1)  # (400, 4)
    assert bool(is_anchor[:, [1, 3]].all())  # uninvolved aircraft keep an anchor plan
    assert bool((~is_anchor[:, [0, 2]]).any(-1).all())  # at least one involved aircraft redrawn
    assert 0.3 < float(is_anchor[:, 1].double().eq(1).double().mean()) <= 1.0
    both = ((z[:, 1] == 0.25).all() and (z[:, 1] == 0.75).all())
    assert not both and bool((z[:, 1] == 0.25).flatten(1).all(-1).any()) and bool((z[:, 1] == 0.75).flatten(1).all(-1).any())


def test_local_proposal_needs_candidate_selection():
    with pytest.raises(ConfigError, match="select='candidate'"):
        MPCPlanner(MPCConfig().with_options(proposal="local", select="chain"))


def test_detour_cost_charges_a_detour_not_the_direct_route():
    sc = _parallel_pair()
    traj = fly_straight(sc)
    ctx = CostContext(sc.destinations(dtype=torch.float64)[:, :2], sc.radii(dtype=torch.float64), sc.speed_limits_kt)
    assert float(detours_nm(traj, ctx).abs().max()) < 1e-6
    # the same samples bent: every position displaced sideways by a growing offset
    bent = fly_straight(sc)
    k = bent.states.shape[2]
    offset = torch.linspace(0.0, 0.1, k, dtype=torch.float64)
    bent.states[0, 0, :, 1] += offset
    d = detours_nm(bent, ctx)
    assert float(d[0, 0]) > 1.0 and abs(float(d[0, 1])) < 1e-6
    ev = make_cost("detour")(bent, ctx)
    ev0 = make_cost("detour")(traj, ctx)
    assert float(ev.value[0]) > float(ev0.value[0])


def test_paper_preset_keeps_the_paper_settings():
    cfg = MPCConfig.paper(samples=50)
    assert (cfg.cost, cfg.search.proposal, cfg.search.select, cfg.search.samples) == ("distance", "uniform", "chain", 50)
    assert cfg.model.field.sensing_range == pytest.approx(1.0 / 3.0) and cfg.model.field.boundary_range is None
    assert cfg.model.gains.k_theta == 1.0 and cfg.model.bank_limit_deg is None and not cfg.domain.extend
    assert cfg.search.chain_best == "paper" and cfg.model.gains.forward_only  # issue 15
    nf = ModelConfig.paper_nf()  # the pure-NF figures (issue 15)
    assert (nf.law, nf.field.coupling, nf.gains.k_u, nf.gains.k_b, nf.gains.k_theta) == ("dnf", "product", 0.015, 1.0, 1.0)
    default = MPCConfig()
    assert (default.cost, default.search.proposal, default.search.select) == ("detour", "local", "candidate")
    assert default.model.bank_limit_deg == 30.0 and default.domain.extend
    with pytest.raises(ConfigError, match="unknown planner option"):
        MPCConfig.paper(no_such_option=1)


def test_dense_crossing_everybody_home():
    sc = resolve_scenario("traffic-8-s4")
    base = _metrics(sc, fly_straight(sc))
    assert base.los_count > 0  # there is something to resolve
    m = MPCPlanner(samples=60, seed=0).run(sc).metrics
    assert m.los_count == 0 and m.all_arrived


def _sample(planner: MPCPlanner, scenario: Scenario, state: torch.Tensor | None = None):
    """One step's sampled half, planned from the scenario's initial ``state`` (internal) or ``state`` (nm, kt)."""
    ctx = planner.context(scenario, state, internal=state is None)
    return planner._step.sample(ctx, None, planner.generator)


def _stages(planner: MPCPlanner, scenario: Scenario, state: torch.Tensor | None = None):
    """The step's context, its search start, and its candidates after the search stage."""
    step = planner._step
    ctx = planner.context(scenario, state, internal=state is None)
    start = step.start(ctx, None)
    candidates = Candidates(step.predictor.k_wind)
    step.search(ctx, start, candidates, planner.generator)
    return ctx, start, candidates


class _RecordingLocal(LocalProposal):
    """The local proposal, recording the anchors of every round it is asked to sample around."""

    def __init__(self):
        super().__init__()
        self.anchors = []

    def sample(self, context, n, generator):
        self.anchors.append(context.anchors.clone())
        return super().sample(context, n, generator)


def test_later_search_rounds_search_around_the_best_candidates_so_far():
    sc = Scenario("head-on", 300.0, (  # passing 20 nm apart within the horizon: both aircraft involved
        Aircraft("AC1", -60.0, 10.0, 0.0, 450.0, 200.0, 10.0, 0.0),
        Aircraft("AC2", 60.0, -10.0, 180.0, 470.0, -200.0, -10.0, 180.0),
    ))
    proposal = _RecordingLocal()
    planner = MPCPlanner(MPCConfig().with_options(samples=60, search_rounds=3, round_anchors=2, proposal=proposal))
    ctx, start, candidates = _stages(planner, sc)
    assert start.sizes == [20, 20, 20] and len(proposal.anchors) == 3
    value, violation = candidates.evaluation.value, candidates.evaluation.violation
    for r, size in ((1, 20), (2, 40)):  # round r's anchors: the two best of the candidates before it
        keys = sorted(range(size), key=lambda i: (float(value[i]), float(violation[i])))[:2]
        assert torch.equal(proposal.anchors[r], candidates.z[keys].to(proposal.anchors[r]))
    # and the applied plan is the best of all rounds, feasible
    _, choice = planner._step.choose(candidates, planner.generator)
    assert choice.best == min(range(60), key=lambda i: (float(value[i]), float(violation[i])))
    assert not choice.fallback and bool(candidates.evaluation.feasible[choice.best])


def _blinded(planner: MPCPlanner, calls: int) -> MPCPlanner:
    """``planner`` whose first ``calls`` held evaluations find every candidate infeasible."""
    predictor, seen = planner._step.predictor, [0]
    evaluate = predictor.evaluate

    def blind(ctx, z, held=True, plain_field=False):
        traj, ev = evaluate(ctx, z, held=held, plain_field=plain_field)
        if held and seen[0] < calls:
            seen[0] += 1
            ev = type(ev)(torch.full_like(ev.value, math.inf), torch.zeros_like(ev.feasible), ev.violation + 1.0)
        return traj, ev

    predictor.evaluate = blind
    return planner


@pytest.mark.parametrize("repair, blind, added, fallback", [
    (0, 3, 0, True),  # no repair: the step falls back (re-scored without the hold)
    (2, 3, 1, False),  # one repair round finds a feasible candidate and the repair stops
    (2, 4, 2, False),  # two
    (2, 0, 0, False),  # a search that found a feasible candidate is not extended
    (2, 5, 2, True),  # the repair found nothing feasible: a fallback
])
def test_repair_rounds_search_on_before_a_fallback(repair, blind, added, fallback):
    sc = Scenario("head-on", 300.0, (
        Aircraft("AC1", -60.0, 10.0, 0.0, 450.0, 200.0, 10.0, 0.0),
        Aircraft("AC2", 60.0, -10.0, 180.0, 470.0, -200.0, -10.0, 180.0),
    ))
    planner = _blinded(MPCPlanner(MPCConfig().with_options(samples=60, search_rounds=3, repair_rounds=repair)), blind)
    ctx, start, candidates = _stages(planner, sc)
    assert candidates.any_feasible is (blind == 0)
    planner._step.repair(ctx, start, candidates, planner.generator)
    assert len(candidates) == 60 + 20 * added  # rounds of the last search round's size
    assert candidates.any_feasible is not fallback
    _, choice = planner._step.choose(candidates, planner.generator)
    assert choice.fallback is fallback
    if not fallback:  # a repaired step is flown held: its best candidate is the best feasible one
        assert choice.held and bool(candidates.evaluation.feasible[choice.best])
    else:  # re-scored without the hold, where the head-on pair (20 nm apart at 1 min) is resolvable
        unheld = planner._step.fall_back(ctx, candidates, choice)
        assert not unheld.held and not unheld.fallback and unheld.feasible_count > 0


@pytest.mark.parametrize("rounds, blind, escalated", [
    (4, 1, 0),  # the search cleared a plan: no escalation
    (4, 2, 1),  # the first escalation round clears one and the escalation stops
    (4, 4, 3),  # the third
    (4, 9, 4),  # none clears: every round drawn, then the repair in rounds of their size
    (0, 9, 0),  # no escalation: the repair in rounds of the last search round's size
])
def test_a_step_that_clears_nothing_escalates_its_search_before_the_repair(rounds, blind, escalated):
    sc = Scenario("head-on", 300.0, (
        Aircraft("AC1", -60.0, 10.0, 0.0, 450.0, 200.0, 10.0, 0.0),
        Aircraft("AC2", 60.0, -10.0, 180.0, 470.0, -200.0, -10.0, 180.0),
    ))
    cfg = MPCConfig().with_options(samples=40, search_rounds=2, escalate_rounds=rounds, escalate_size=25,
                                   repair_rounds=1)
    planner = _blinded(MPCPlanner(cfg), blind)
    ctx, start, candidates = _stages(planner, sc)
    after = planner._step.escalate(ctx, start, candidates, planner.generator)
    assert len(candidates) == 40 + 25 * escalated
    assert after.sizes == start.sizes + [25] * escalated
    assert candidates.any_feasible is (blind < 2 + escalated)
    planner._step.repair(ctx, after, candidates, planner.generator)
    repaired = 0 if blind < 2 + escalated else (25 if escalated else 20)
    assert len(candidates) == 40 + 25 * escalated + repaired


def test_the_default_escalates_and_the_paper_preset_does_not():
    assert (MPCConfig().search.escalate_rounds, MPCConfig().search.escalate_size) == (4, 50)
    assert MPCConfig.paper().search.escalate_rounds == 0


def _no_feasible_plan() -> tuple[Scenario, torch.Tensor]:
    """Four aircraft planned from a state where AC1 and AC2 fly 3 nm apart side by side, so that no
    plan is feasible and every repair round runs; AC3 and AC4, head-on 20 nm apart 100 nm north, are
    involved and resolvable. The least violation after a 60-sample search is about 800."""
    sc = Scenario("crossing", 300.0, (
        Aircraft("AC1", -60.0, 10.0, 0.0, 450.0, 200.0, 1.5, 0.0),
        Aircraft("AC2", -60.0, -10.0, 0.0, 450.0, 200.0, -1.5, 0.0),
        Aircraft("AC3", -60.0, 110.0, 0.0, 450.0, 200.0, 110.0, 0.0),
        Aircraft("AC4", 60.0, 90.0, 180.0, 450.0, -200.0, 90.0, 180.0),
    ))
    state = torch.tensor([[-60.0, 1.5, 0.0, 450.0], [-60.0, -1.5, 0.0, 450.0],
                          [-60.0, 110.0, 0.0, 450.0], [60.0, 90.0, math.pi, 450.0]], dtype=torch.float64)
    return sc, state


def _head_on(gap_nm: float) -> Scenario:
    return Scenario("head-on", 300.0, (Aircraft("AC1", -gap_nm / 2, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0),
                                       Aircraft("AC2", gap_nm / 2, 0.0, 180.0, 450.0, -200.0, 0.0, 180.0)))


@pytest.mark.parametrize("fallback_range", [0.1, None])
def test_a_fallback_step_is_flown_in_the_field_its_candidates_were_scored_in(fallback_range):
    # head-on 10 nm apart: no held plan keeps 5 nm, so the step re-scores its candidates without the
    # hold (in the fallback field) and every aircraft flies the chosen one that way
    sc = _head_on(10.0)
    # (on the vehicle before issue 33: fallback steps fly without the hold; the default's backup clears a plan)
    cfg = MPCConfig().with_options(samples=24, search_rounds=2, repair_rounds=0, escalate_rounds=0, max_minutes=3.0,
                                   seed=0, model=ModelConfig.legacy(fallback_heading_goal_range=fallback_range))
    result = MPCPlanner(cfg).run(sc)
    plan, info = MPCPlanner(cfg).plan(sc, initial_state(sc)[0], None, None, internal=True)
    assert not info.speed_hold and not result.plan_infos[0].speed_hold
    assert not info.plain_field and not result.plan_infos[0].plain_field  # it keeps 5 nm in the fallback field
    flown = result.trajectory.positions_nm[0].double()
    torch.testing.assert_close(flown, plan.predicted.positions_nm[0, :, : flown.shape[1]].double(), rtol=0, atol=1e-3)
    assert result.metrics.los_count == 0
    # the heading steered by a goal 30 nm ahead, not 150: the pair turns less and gets on further
    plain = MPCPlanner(replace(cfg, model=ModelConfig.legacy(fallback_heading_goal_range=None))).run(sc).trajectory
    progress = float(flown[0, -1, 0] - flown[0, 0, 0])
    plain_progress = float(plain.positions_nm[0, 0, -1, 0] - plain.positions_nm[0, 0, 0, 0])
    if fallback_range is None:
        assert progress == pytest.approx(plain_progress, abs=1e-9)
    else:
        assert progress > plain_progress + 3.0


@pytest.mark.parametrize("plain, faults", [(False, ()), (True, ()), (False, ("link-loss:0-3:AC2",))])
def test_the_closed_loop_flies_a_fallback_step_in_the_field_its_plan_names(plain, faults):
    # (an aircraft that did not receive the step's plan cannot be told to fly the fallback field: a
    # step with a lost uplink is flown in the plain field by everyone)
    from nftorch.planner.runner import run_closed_loop
    from nftorch.rollout import fallback_flight, rollout

    sc = _head_on(10.0)
    cfg = MPCConfig().with_options(samples=24, search_rounds=2, repair_rounds=0, max_minutes=3.0, seed=0)
    planner = MPCPlanner(cfg)

    def plan(scenario, state, active, previous, internal=True, **kw):  # the plan, flown as `plain` says
        chosen, info = planner.plan(scenario, state, active, previous, internal=internal, **kw)
        return chosen, replace(info, speed_hold=False, plain_field=plain)

    plant = build_closed_loop(sc, cfg.model, torch.float64)
    flown = run_closed_loop(sc, cfg, plan, plant, faults=faults).trajectory
    x0, goals = initial_state(sc, torch.float64), flown.goals[:, :, :1]
    expected = {p: rollout(fallback_flight(plant, p), x0, goals, 1, cfg.steps_per_segment).states for p in (False, True)}
    torch.testing.assert_close(flown.states, expected[plain or bool(faults)], rtol=0, atol=1e-12)
    assert float((expected[True] - expected[False]).abs().max()) > 1e-3  # the two fields fly apart


@pytest.mark.parametrize("repair", ["min-conflict", "min-conflict-merge"])
def test_min_conflict_repair_redraws_one_conflicting_aircraft_of_the_least_violating_candidate(repair):
    sc, state = _no_feasible_plan()
    planner = MPCPlanner(MPCConfig(model=ModelConfig.legacy()).with_options(samples=60, search_rounds=3, repair_rounds=2,
                                                                          repair_mode=repair))
    ctx, start, candidates = _stages(planner, sc, state)
    assert not candidates.any_feasible
    planner._step.repair(ctx, start, candidates, planner.generator)
    assert not candidates.any_feasible  # nothing is feasible from this state: both repair rounds ran
    rounds = candidates.rounds[3:]  # what the repair added, in order
    sizes = [r.stop - r.start for r in rounds]
    assert sizes == ([20, 1, 20, 1] if repair == "min-conflict-merge" else [20, 20])
    z_all, violation = candidates.z, candidates.evaluation.violation
    shares = aircraft_violation(candidates.trajectory, planner.cost_context(sc))  # (candidates, A)
    single = 0
    for k, r in enumerate(rounds):
        z = z_all[r]
        if z.shape[0] == 1:  # the merge of the previous round's best single redraws
            prev = rounds[k - 1]
            assert torch.equal(z[0], recombine(z_all[anchor], violation[anchor], z_all[prev], violation[prev]))
            continue
        anchor = int(torch.argmin(violation[: r.start]))  # the least-violating candidate so far
        conflicting = set((shares[anchor] > 0).nonzero().flatten().tolist())
        assert conflicting and conflicting <= {0, 1}  # AC1 and AC2, 3 nm apart; AC3/AC4 are resolvable
        for c in z:
            changed = set((c != z_all[anchor]).flatten(1).any(1).nonzero().flatten().tolist())
            assert changed <= conflicting and len(changed) <= 1
            single += len(changed) == 1
    assert single >= 36  # (a redraw clipped back onto the anchor's plan leaves a row unchanged)


def test_recombine_takes_each_aircrafts_best_improving_redraw():
    anchor = torch.zeros(3, 1, 2)
    z = anchor.repeat(4, 1, 1, 1)
    z[0, 0], z[1, 0], z[2, 1], z[3, 2] = 0.1, 0.2, 0.3, 0.4  # rows redraw aircraft 0, 0, 1, 2
    violation = torch.tensor([5.0, 3.0, 4.0, 9.0])  # the anchor violates 6: row 3 is worse
    merged = recombine(anchor, torch.tensor(6.0), z, violation)
    assert torch.equal(merged[:, 0, 0], torch.tensor([0.2, 0.3, 0.0]))  # aircraft 0 from row 1 (3 < 5)
    assert recombine(anchor, torch.tensor(3.5), z, violation) is None  # only aircraft 0 improves


def test_no_encounter_only_the_anchors_are_flown():
    proposal = _RecordingLocal()
    planner = MPCPlanner(MPCConfig().with_options(samples=30, search_rounds=3, proposal=proposal))
    sampled = _sample(planner, _parallel_pair(gap_nm=60.0))
    assert len(proposal.anchors) == 1  # no later rounds
    # the candidates are the warm start and the direct plans, nothing drawn around them
    assert torch.equal(sampled.z, proposal.anchors[0].to(sampled.z))
    plan, _ = planner.plan(_parallel_pair(gap_nm=60.0))
    assert torch.allclose(plan.z[..., 1], torch.full_like(plan.z[..., 1], 0.5))  # on the bearing to the destination


def test_search_rounds_are_checked():
    with pytest.raises(ConfigError, match="search rounds"):
        MPCConfig().with_options(search_rounds=0)
    with pytest.raises(ConfigError, match="search anchors"):
        MPCConfig().with_options(round_anchors=0)
    with pytest.raises(ConfigError, match="repair rounds"):
        MPCConfig().with_options(repair_rounds=-1)
    with pytest.raises(ConfigError, match="repair mode must be one of search, min-conflict, min-conflict-merge"):
        MPCConfig().with_options(repair_mode="greedy")
    assert MPCConfig.paper().search.rounds == 1


def _near_edge_approach() -> Scenario:
    """22 nm from a destination 62 nm inside the workspace boundary, heading straight at it."""
    b, rd = math.radians(32.0), 238.0
    dx, dy = rd * math.cos(math.radians(-7.7)), rd * math.sin(math.radians(-7.7))
    return Scenario("near-edge", 300.0, (
        Aircraft("AC1", dx - 22.4 * math.cos(b), dy - 22.4 * math.sin(b), 32.0, 464.0, dx, dy, 357.6),))


def test_destination_near_the_workspace_edge_is_captured_on_the_first_approach():
    m = MPCPlanner(MPCConfig(max_minutes=10.0)).run(_near_edge_approach()).metrics
    assert m.all_arrived and m.arrival_time_min["AC1"] < 4.0
    # the paper's workspace term, felt everywhere, turns the final approach 2 nm aside: it misses
    # the 2 nm arrival disc and circles (what traffic-25-s1001 did for 90 minutes)
    # (without the terminal pursuit, which steers the last 20 nm at the destination itself)
    # (on the vehicle before issue 33, whose law speed varies)
    paper_boundary = ModelConfig.legacy(field=replace(ModelConfig().field, boundary_range=None), terminal_range_nm=None)
    assert not MPCPlanner(MPCConfig(max_minutes=10.0, model=paper_boundary)).run(_near_edge_approach()).metrics.all_arrived
    pursued = replace(paper_boundary, terminal_range_nm=20.0)
    assert MPCPlanner(MPCConfig(max_minutes=10.0, model=pursued)).run(_near_edge_approach()).metrics.all_arrived


@pytest.mark.parametrize("limit, repairs", [(None, 6), (1e6, 6), (100.0, 0)])
def test_a_hopeless_repair_is_skipped(limit, repairs):
    sc, state = _no_feasible_plan()
    planner = MPCPlanner(MPCConfig().with_options(samples=60, search_rounds=3, repair_rounds=6, repair_max_violation=limit))
    ctx, start, candidates = _stages(planner, sc, state)
    assert 100.0 < candidates.least_violation < 1e6 and not candidates.any_feasible
    planner._step.repair(ctx, start, candidates, planner.generator)
    assert len(candidates) == 60 + 20 * repairs  # the rounds the repair ran
    assert _sample(MPCPlanner(planner.config), sc, state).fallback


def test_repair_max_violation_is_validated():
    for bad in (-1.0, True, "10"):
        with pytest.raises(ConfigError, match="repair max_violation"):
            MPCConfig().with_options(repair_max_violation=bad)


def test_fallback_choice_is_the_cheapest_candidate_within_the_tolerance():
    violation = torch.tensor([10.0, 11.0, 30.0, 12.4, 10.0, 12.0])
    separation = torch.tensor([4.0, 2.0, 0.0, 4.0, 4.0, 5.0])  # candidate 5: more intrusion than the least-violating
    performance = torch.tensor([5.0, 3.0, 1.0, 2.0, 4.0, 0.5])
    assert fallback_choice(violation, separation, performance, 0.0) == 4  # the least violation, cheapest on ties
    assert fallback_choice(violation, separation, performance, 0.25) == 3  # within 12.5 and no more intrusion
    assert fallback_choice(violation, separation, performance, 0.05) == 4  # within 10.5: 0, 4
    assert fallback_choice(violation, separation, performance, 2.0) == 2
    # a non-finite performance never wins; with none finite, the least-violating candidate
    assert fallback_choice(violation, separation, torch.tensor([5.0, math.nan, 1.0, -math.inf, 4.0, 0.5]), 0.25) == 4
    assert fallback_choice(violation, separation, torch.full((6,), math.nan), 0.25) == 0


@pytest.mark.parametrize("tolerance", [0.0, 0.25])
def test_a_fallback_step_flies_the_fallback_choice_of_its_unheld_candidates(tolerance, monkeypatch):
    import nftorch.planner.step as step_module

    calls = []

    def choice(violation, separation, performance, tol):  # records its inputs, picks the last candidate
        calls.append((violation, separation, performance, tol))
        return violation.shape[0] - 1

    monkeypatch.setattr(step_module, "fallback_choice", choice)
    sc, state = _no_feasible_plan()
    planner = MPCPlanner(MPCConfig(model=ModelConfig.legacy()).with_options(samples=60, search_rounds=3,
                                                                          fallback_tolerance=tolerance))
    sampled = _sample(planner, sc, state)
    assert sampled.fallback and not sampled.held  # re-scored without the speed hold, as flown
    # AC1 and AC2 start 3 nm apart: in the fallback field the plan intrudes within the first segment,
    # so the step is re-scored (and chosen, and flown) in the plain field
    assert sampled.plain_field
    if tolerance == 0.0:  # the least-violating candidate, without asking
        assert not calls and sampled.best == int(torch.argmin(sampled.evaluation.violation))
        return
    assert len(calls) == 2  # in the fallback field, then in the plain field
    violation, separation, performance, tol = calls[-1]
    ctx = planner.cost_context(sc)
    assert tol == 0.25 and sampled.best == violation.shape[0] - 1
    assert torch.equal(violation, sampled.evaluation.violation)
    head = sampled.trajectory.head(sampled.trajectory.steps_per_segment)  # the first segment
    assert torch.equal(separation, separation_violation(head, ctx))
    assert torch.equal(performance, planner.cost.performance(sampled.trajectory, ctx))
    whole = separation_violation(sampled.trajectory, ctx)
    assert bool((separation <= whole).all()) and bool((separation < whole).any())  # later intrusion is not counted


def test_fallback_tolerance_is_validated_and_the_paper_preset_keeps_the_least_violating_plan():
    for bad in (-0.1, math.inf, math.nan, True, "0.25", None):
        with pytest.raises(ConfigError, match="fallback tolerance"):
            MPCConfig().with_options(fallback_tolerance=bad)
    assert MPCConfig().fallback.tolerance == 0.25
    assert MPCConfig.paper().fallback.tolerance == 0.0
