"""Softened costs and the safeguarded gradient refinement."""

import math

import pytest
import torch

from nftorch import MPCConfig, MPCPlanner, ModelConfig, paper3

from nftorch.errors import ConfigError
from nftorch.refine import RefineConfig, SoftCostTemps, hinge, huber_abs, refine, soft_cost
from nftorch.simulation import initial_state


def test_hinge_and_huber_abs_are_c1_and_exact_outside_their_band():
    x = torch.linspace(-2, 2, 401, dtype=torch.float64, requires_grad=True)
    h = hinge(x, 0.5)
    assert (h[x <= 0] == 0).all()
    torch.testing.assert_close(h[x >= 0.5], x[x >= 0.5] - 0.25)
    (g,) = torch.autograd.grad(h.sum(), x)
    assert (g.diff().abs() <= 0.01 / 0.5 + 1e-9).all()  # slope changes by at most dx/tau: no jump
    a = huber_abs(x, 0.1)
    torch.testing.assert_close(a[x.abs() >= 0.1], x.abs()[x.abs() >= 0.1])


@pytest.mark.parametrize("cost", ["distance", "straightness", "straightness-reg", "feasibility"])
def test_surrogate_equals_hard_cost_on_feasible_plans_with_margin(cost):
    planner = MPCPlanner(samples=64, horizon=2, cost=cost, dtype="float64")
    sc = paper3()
    z = torch.rand(64, 3, 2, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    traj, ev = planner.evaluate(sc, initial_state(sc)[0], z)
    soft = soft_cost(cost, traj, planner.cost_context(sc))
    # feasible with margin: every speed at least tau inside the envelope
    speeds = traj.speeds_kt[:, :, 1:]
    margin = ((speeds > 366 + 5) & (speeds < 540 - 5)).flatten(1).all(-1)
    straight_ok = torch.ones_like(margin)
    if cost.startswith("straightness"):
        from nftorch.costs import heading_changes

        straight_ok = (heading_changes(traj) >= math.radians(0.5)).flatten(1).all(-1)
    mask = ev.feasible & margin & straight_ok
    assert mask.sum() >= 5
    torch.testing.assert_close(soft[mask], ev.value[mask], rtol=1e-9, atol=1e-9)
    assert (soft[~ev.feasible] > 0).all() and torch.isfinite(soft).all()


def test_gradcheck_through_a_small_rollout_and_softened_cost():
    planner = MPCPlanner(samples=2, horizon=2, sampling_time_min=0.5, cost="distance", dtype="float64")
    sc = paper3()
    state = initial_state(sc)[0]
    ctx = planner.cost_context(sc)
    z = torch.tensor([[[[0.4, 0.6], [0.5, 0.3]]] * 3], dtype=torch.float64, requires_grad=True)

    def f(zz):
        return soft_cost("distance", planner.predict(sc, state, zz), ctx, SoftCostTemps())

    assert torch.autograd.gradcheck(f, (z,), eps=1e-6, atol=1e-4, rtol=1e-3)


def test_refinement_lowers_the_softened_cost_from_a_non_stationary_sampled_optimum():
    planner = MPCPlanner(samples=32, cost="distance", dtype="float64")
    sc = paper3()
    state = initial_state(sc)[0]
    ctx = planner.cost_context(sc)
    z = torch.rand(32, 3, 6, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    traj, ev = planner.evaluate(sc, state, z)
    best = int(torch.argmin(ev.value))

    def objective(zz):
        return soft_cost("distance", planner.predict(sc, state, zz), ctx)

    start = objective(z[best : best + 1])
    zz = z[best : best + 1].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(objective(zz).sum(), zz)
    assert g.abs().max() > 1e-3  # the sampled optimum is not a stationary point
    refined, history = refine(z[best : best + 1], objective, RefineConfig(steps=8, lr=0.2))
    assert float(objective(refined)) < float(start)
    assert ((refined > 0) & (refined < 1)).all()
    assert len(history) == 8


def test_safeguard_refinement_never_worsens_a_step():
    sc = paper3()
    for seed in range(3):
        base = MPCPlanner(samples=24, horizon=3, seed=seed)
        ref = MPCPlanner(samples=24, horizon=3, seed=seed, refine=RefineConfig(steps=3, top_k=3, lr=2.0))
        _, info0 = base.plan(sc)
        plan, info1 = ref.plan(sc)
        assert info1.sampled_cost == info0.best_cost  # same samples
        assert info1.best_cost <= info0.best_cost
        _, ev = ref.evaluate(sc, initial_state(sc)[0], plan.z.unsqueeze(0))
        assert float(ev.value[0]) == pytest.approx(info1.best_cost, rel=1e-6)


def test_more_refinement_steps_never_give_a_worse_step():
    """Adam is deterministic, so a longer run passes through every iterate of a shorter one; the planner
    keeps the best iterate under the hard cost, so more steps can only help. On this state (paper6,
    seventh MPC step) keeping only the last iterate made 10 steps worse than 3 (1123 against 1050)."""
    from dataclasses import replace

    from nftorch import MPCConfig, paper6

    sc = paper6()
    base = MPCConfig().with_options(cost="distance", samples=300, seed=0, max_minutes=21.0)
    run = MPCPlanner(base).run(sc, progress=False)
    k = 6
    state, active, previous = run.step_states()[k], run.step_active()[k], run.applied_z[k - 1]
    costs = []
    for steps in (3, 10):
        planner = MPCPlanner(replace(base, refine=RefineConfig(steps=steps, top_k=1, lr=0.3)))
        plan, info = planner.plan(sc, state, active, previous, internal=True)
        _, ev = planner.evaluate(sc, state, plan.z.unsqueeze(0), active)
        assert float(ev.value[0]) == pytest.approx(info.best_cost, rel=1e-6)  # the plan is the one scored
        costs.append(info.best_cost)
    assert costs[1] <= costs[0], costs


def test_refine_config_validation():
    with pytest.raises(ConfigError, match="steps"):
        RefineConfig(steps=-1)
    with pytest.raises(ConfigError, match="lr"):
        RefineConfig(lr=0.0)
    with pytest.raises(ConfigError, match="optimizer"):
        RefineConfig(optimizer="sgd")
    with pytest.raises(ConfigError, match="surrogate"):
        soft_cost("nope", None, None)


# Refinement on paper3 is measured on the vehicle before issue 33 (ModelConfig.legacy()): at the filed
# speed an aircraft with nothing in conflict flies the same whatever its goals, so paper3's cost is flat
# in them (every candidate ties) and has no gradient to descend: refinement on the default is issue 34's.
LEGACY = ModelConfig.legacy()


def test_lbfgs_lowers_the_softened_cost_and_improves_planned_steps():
    planner = MPCPlanner(samples=32, cost="distance", dtype="float64", model=LEGACY)
    sc = paper3()
    state = initial_state(sc)[0]
    ctx = planner.cost_context(sc)
    z = torch.rand(32, 3, 6, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    _, ev = planner.evaluate(sc, state, z)
    best = int(torch.argmin(ev.value))

    def objective(zz):
        return soft_cost("distance", planner.predict(sc, state, zz), ctx)

    start = float(objective(z[best : best + 1]))
    refined, history = refine(z[best : best + 1], objective, RefineConfig(steps=3, optimizer="lbfgs", lr=0.5))
    assert history[0] == pytest.approx(start) and len(history) >= 3
    assert float(objective(refined)) < start - 1.0
    assert ((refined > 0) & (refined < 1)).all()
    for seed in range(2):
        cfg = dict(samples=8, horizon=2, seed=seed, model=LEGACY)
        lbfgs = MPCPlanner(**cfg, refine=RefineConfig(steps=3, optimizer="lbfgs", lr=0.5, top_k=2))
        plan, info = lbfgs.plan(sc)
        assert info.refined and info.best_cost < info.sampled_cost == MPCPlanner(**cfg).plan(sc)[1].best_cost
        _, ev = lbfgs.evaluate(sc, state, plan.z.unsqueeze(0))
        assert float(ev.value[0]) == pytest.approx(info.best_cost, rel=1e-6)  # the plan is the one scored


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_non_finite_gradients_are_counted_zeroed_and_warned_once(optimizer, recwarn):
    z0 = torch.full((2, 3, 2, 2), 0.3, dtype=torch.float64)

    def objective(zz):  # finite value; the sqrt at 0 gives an infinite gradient for entry [b, 0, 0, 0]
        first = zz[:, 0, 0, 0]
        return (zz - 0.5).square().sum((1, 2, 3)) + (first - first.detach()).sqrt()

    info = refine(z0, objective, RefineConfig(steps=3, lr=0.2, optimizer=optimizer))
    assert info.nonfinite_grads == 2 * len(info.history) and len(info.history) >= 3
    [warning] = [w for w in recwarn.list if issubclass(w.category, RuntimeWarning)]
    assert f"zeroed {info.nonfinite_grads} non-finite gradient entries" in str(warning.message)
    assert torch.isfinite(info.z).all()
    torch.testing.assert_close(info.z[:, 0, 0, 0], z0[:, 0, 0, 0])  # its gradient zeroed: not moved
    assert ((info.z - 0.5).abs()[:, 1:] < 0.2 - 1e-3).all()  # the others moved towards 0.5
    z, history = info  # unpacks as before
    assert z is info.z and history is info.history


def test_finite_gradients_count_zero_and_do_not_warn(recwarn):
    info = refine(torch.full((1, 3, 2, 2), 0.3, dtype=torch.float64), lambda zz: (zz - 0.5).square().sum((1, 2, 3)),
                  RefineConfig(steps=3, lr=0.2))
    assert info.nonfinite_grads == 0 and not [w for w in recwarn.list if issubclass(w.category, RuntimeWarning)]


@pytest.mark.parametrize("optimizer, lr", [("adam", 1.0), ("adam", 3.0), ("lbfgs", 1.0)])
def test_the_refiner_returns_its_best_iterate_and_never_a_plan_worse_than_its_start(optimizer, lr):
    """The refiner's typed result: its history covers every objective evaluation, its best iteration
    points at the iterate it returns, and that iterate is the best under the hard cost of all it
    saw, never worse than the sampled plan. With lr 1 Adam's best iterate is an early one; with lr 3
    refinement only makes things worse and the sampled plan is kept."""
    from nftorch.costs import make_cost
    from nftorch.costs import ranking
    from nftorch.planner import LoopCache, PlanStep, Predictor, RefinementResult, Refiner
    from nftorch.proposals import make_proposal

    sc = paper3()
    # the paper's uniform proposal: 16 drawn candidates (the default's local proposal flies only its
    # anchors here, paper3 having no encounter within a 3-segment horizon)
    cfg = MPCConfig(model=LEGACY).with_options(samples=16, horizon=3, cost="distance", dtype="float64",
                                               proposal="uniform",
                                               refine=RefineConfig(steps=6, top_k=3, lr=lr, optimizer=optimizer))
    predictor = Predictor(cfg, make_cost(cfg.cost), LoopCache(cfg))
    ctx = predictor.context(sc, initial_state(sc)[0])
    sampled = PlanStep(cfg, make_proposal(cfg.search.proposal), predictor).sample(ctx, None,
                                                                                  torch.Generator().manual_seed(0))
    result = Refiner(cfg.cost, cfg.refine, predictor).refine(sampled)
    assert isinstance(result, RefinementResult)
    ev = sampled.evaluation
    assert result.candidates == ranking(ev)[:3]
    evaluations = len(result.cost_history)
    assert evaluations == 6 if optimizer == "adam" else evaluations >= 6
    assert result.hard_history.shape == (evaluations + 1, 3)
    assert result.start_cost == float(ev.value[sampled.best])
    # never worse than the start, and the best of every iterate the refiner saw
    assert result.cost <= result.start_cost
    seen = float(result.hard_history.min())
    assert result.cost <= seen + 1e-9 * abs(seen) or seen >= result.start_cost
    assert result.refined == (result.best_iteration >= 0) == (seen < result.start_cost)
    if result.refined:
        assert 0 <= result.best_iteration <= evaluations and result.origin in result.candidates
        at = float(result.hard_history[result.best_iteration, result.candidates.index(result.origin)])
        assert result.cost == pytest.approx(at, rel=1e-12)
    else:
        assert result.origin == sampled.best and torch.equal(result.z, sampled.z[sampled.best])
    _, check = predictor.evaluate(sampled.context, result.z.unsqueeze(0))
    assert float(check.value[0]) == pytest.approx(result.cost, rel=1e-12)  # the plan is the one scored
    if (optimizer, lr) == ("adam", 1.0):
        assert 0 <= result.best_iteration < evaluations  # an earlier iterate beats the last ones
    if (optimizer, lr) == ("adam", 3.0):
        assert not result.refined


def test_a_fallback_step_is_refined_on_the_loop_it_is_flown_in():
    """A fallback step is flown without the speed hold (the vehicle before issue 33): its refined
    plans must be predicted and scored that way too, not with the hold of a cleared plan."""
    from nftorch.costs import make_cost
    from nftorch.planner import LoopCache, PlanStep, Predictor, Refiner
    from nftorch.proposals import make_proposal
    from nftorch.scenario import Aircraft, Scenario

    sc = Scenario("head-on", 300.0, (Aircraft("AC1", -5.0, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0),
                                     Aircraft("AC2", 5.0, 0.0, 180.0, 450.0, -200.0, 0.0, 180.0)))
    cfg = MPCConfig(model=LEGACY).with_options(samples=24, search_rounds=2, repair_rounds=0, horizon=3, seed=0,
                                               dtype="float64", refine=RefineConfig(steps=2, top_k=2, lr=0.5))
    predictor = Predictor(cfg, make_cost(cfg.cost), LoopCache(cfg))
    ctx = predictor.context(sc, initial_state(sc)[0])
    sampled = PlanStep(cfg, make_proposal(cfg.search.proposal), predictor).sample(ctx, None,
                                                                                  torch.Generator().manual_seed(0))
    assert sampled.fallback and not sampled.held  # no held plan keeps 5 nm 10 nm head-on
    result = Refiner(cfg.cost, cfg.refine, predictor).refine(sampled)
    flown = predictor.predict(ctx, result.z.unsqueeze(0), held=sampled.held, plain_field=sampled.plain_field)
    torch.testing.assert_close(result.trajectory.states, flown.states, rtol=0, atol=1e-9)
    _, check = predictor.evaluate(ctx, result.z.unsqueeze(0), held=sampled.held, plain_field=sampled.plain_field)
    assert float(check.violation[0]) == pytest.approx(result.violation, rel=1e-9, abs=1e-9)


def test_the_softened_cost_has_finite_gradients_through_an_arrival_on_the_default_vehicle():
    """An aircraft that arrives within the horizon is frozen: its remaining steps have zero length,
    where ``torch.hypot``'s gradient is NaN (``0 * NaN`` survives any mask). The default vehicle's
    gradient must be finite there (``nftorch.physics.geometry.hypot``)."""
    from nftorch import Aircraft, Scenario

    sc = Scenario("arrives", 300.0, (Aircraft("A", -20.0, 0.0, 0.0, 450.0, 0.0, 0.0, 0.0),
                                     Aircraft("B", -140.0, 40.0, 0.0, 450.0, 140.0, 40.0, 0.0)))
    planner = MPCPlanner(MPCConfig(dtype="float64", horizon=2))
    state = initial_state(sc)[0]
    z = torch.full((2, 2, 2, 2), 0.5, dtype=torch.float64) + 0.1 * torch.rand(
        2, 2, 2, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    z.requires_grad_(True)
    traj = planner.predict(sc, state, z)
    assert not bool(traj.active[:, 0, -1].any())  # A has arrived before the end of the horizon
    soft_cost("detour", traj, planner.cost_context(sc)).sum().backward()
    assert torch.isfinite(z.grad).all()
    assert bool((z.grad[:, 1] != 0).any())  # B's goals still steer the cost


def _two_aircraft(crossing: bool):
    from nftorch import Aircraft, Scenario

    b = (Aircraft("B", 0.0, -40.0, 90.0, 450.0, 0.0, 100.0, 90.0) if crossing
         else Aircraft("B", -40.0, 150.0, 0.0, 450.0, 100.0, 150.0, 0.0))
    return Scenario("two", 300.0, (Aircraft("A", -40.0, 0.0, 0.0, 450.0, 100.0, 0.0, 0.0), b))


@pytest.mark.parametrize("when, crossing, expected", [
    ("always", False, True),
    ("manoeuvre", False, False),  # nothing in conflict: the anchors fly, no manoeuvre to polish
    ("manoeuvre", True, True),
    ("fallback", True, False),  # the crossing is cleared by sampling
])
def test_refine_when_selects_the_steps_refined(when, crossing, expected):
    planner = MPCPlanner(MPCConfig(seed=0, horizon=3).with_options(
        samples=40, refine=RefineConfig(steps=1, top_k=1, when=when)))
    calls = []
    inner = planner._refiner.refine
    planner._refiner.refine = lambda sampled: calls.append(sampled) or inner(sampled)
    _, info = planner.plan(_two_aircraft(crossing))
    assert not info.fallback
    assert bool(calls) == expected


def test_refine_when_is_validated_and_read_from_options():
    assert MPCConfig().with_options(refine_when="manoeuvre").refine.when == "manoeuvre"
    with pytest.raises(ConfigError, match="when"):
        RefineConfig(when="sometimes")
    with pytest.raises(ConfigError, match="min_manoeuvre_nm"):
        RefineConfig(min_manoeuvre_nm=-1.0)
    cfg = MPCConfig(refine=RefineConfig(steps=2, when="manoeuvre", min_manoeuvre_nm=1.5))
    assert MPCConfig.from_dict(cfg.to_dict()).refine == cfg.refine


def test_default_vehicle_gradients_are_finite_through_the_backup_and_match_finite_differences():
    """A symmetric crossing the on-board backup resolves (the default vehicle, float64): the
    softened cost's gradient is finite everywhere (``torch.hypot`` of an aircraft's zero net push
    gave NaN) and matches central differences on the second segment's goals, where the cost is
    smooth (the first segment's goals move the backup's conflict test, a discontinuity)."""
    from nftorch import Aircraft, Scenario

    sc = Scenario("cross", 300.0, (Aircraft("A", -30.0, 0.0, 0.0, 450.0, 100.0, 0.0, 0.0),
                                   Aircraft("B", 0.0, -30.0, 90.0, 450.0, 0.0, 100.0, 90.0)))
    planner = MPCPlanner(MPCConfig(dtype="float64", horizon=2))
    state, ctx = initial_state(sc)[0], planner.cost_context(sc)
    z = torch.full((1, 2, 2, 2), 0.5, dtype=torch.float64, requires_grad=True)
    traj = planner.predict(sc, state, z)
    plain = MPCPlanner(MPCConfig(dtype="float64", horizon=2, model=ModelConfig(law="dnf-saturated")))
    assert not torch.allclose(traj.states, plain.predict(sc, state, z.detach()).states)  # the backup acted
    soft_cost("detour", traj, ctx)[0].backward()
    assert torch.isfinite(z.grad).all()
    h = 1e-6
    for a in range(2):
        for c in range(2):
            zp, zm = z.detach().clone(), z.detach().clone()
            zp[0, a, 1, c] += h
            zm[0, a, 1, c] -= h
            with torch.no_grad():
                fd = (soft_cost("detour", planner.predict(sc, state, zp), ctx)
                      - soft_cost("detour", planner.predict(sc, state, zm), ctx))[0] / (2 * h)
            torch.testing.assert_close(z.grad[0, a, 1, c], fd, rtol=1e-4, atol=1e-6)
