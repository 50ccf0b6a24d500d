"""Faster must not mean different (issue 6): the optimised rollout, field, law and costs against
the frozen pre-optimisation torch code and the per-candidate NumPy loop of tests/reference.py.

No timings here; those are in ``python experiments/bench.py``.
"""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from nftorch.costs import CostContext, constraint_violation, make_cost
from nftorch.errors import ConfigError
from nftorch.goals import GoalDomain, ParamGoals
from nftorch.physics.control import ControlGains, DipolarNFLaw, make_control_law
from nftorch.physics.field import FieldParams, navigation_field
from reference import (
    _navigation_field_v0,
    constraint_violation_v0,
    numpy_constraint_violation,
    numpy_rollout,
    rollout_v0,
)
from nftorch.rollout import rollout
from nftorch.scenario import paper3, paper6, random_encounter
from nftorch.simulation import ModelConfig, build_closed_loop, initial_state

F64 = torch.float64
TOL = dict(rtol=1e-10, atol=1e-10)


def _problem(scenario, batch, n_segments, seed, dtype=F64, model=None, jitter=True):
    loop = build_closed_loop(scenario, model or MODELS["default"], dtype)
    gen = torch.Generator().manual_seed(seed)
    x0 = initial_state(scenario, dtype).expand(batch, -1, -1).clone()
    if jitter:  # different starts per candidate, some aircraft close to each other
        x0[..., :2] += 0.05 * (torch.rand(batch, scenario.n_aircraft, 2, generator=gen, dtype=dtype) - 0.5)
        x0[..., 3] *= 1 + 0.2 * torch.rand(batch, scenario.n_aircraft, generator=gen, dtype=dtype)
    z = torch.rand(batch, scenario.n_aircraft, n_segments, 2, generator=gen, dtype=dtype)
    return loop, x0, z


# the frozen code predates the bank limit, and its field overflows at sensing ranges far below
# the paper's: compare on the paper's loop (ModelConfig.paper) and its variants
MODELS = {
    "default": ModelConfig.paper(),
    "product": ModelConfig.paper(field=FieldParams(coupling="product")),
    "f-term": ModelConfig.paper(field=FieldParams(f_level=0.05, f_threshold=1.0, sensing_range=1.0 / 3.0)),
    "dnf-reversing": ModelConfig.paper(law="dnf", gains=ControlGains(k_theta=1.0, forward_only=False)),
}


@pytest.mark.parametrize("model", sorted(MODELS))
@pytest.mark.parametrize("seed", [0, 1])
def test_rollout_matches_frozen_pre_optimisation_code(model, seed):
    sc = random_encounter(5, seed=seed)
    loop, x0, z = _problem(sc, 6, 3, seed, model=MODELS[model])
    active0 = torch.ones(6, 5, dtype=torch.bool)
    active0[1, 2] = active0[4, 0] = False
    domain = GoalDomain(extend=False)  # the frozen code's goal rule
    new = rollout(loop, x0, ParamGoals(z, loop, domain), 3, 20, active0)
    old = rollout_v0(loop, x0, ParamGoals(z, loop, domain), 3, 20, active0)
    torch.testing.assert_close(new.states, old.states, **TOL)
    torch.testing.assert_close(new.inputs, old.inputs, **TOL)
    torch.testing.assert_close(new.goals, old.goals, **TOL)
    assert torch.equal(new.active, old.active)


def test_rollout_matches_the_numpy_loop_with_arrivals():
    """paper3 over 60 min: aircraft arrive and leave the sector; fixed goals = destinations."""
    sc = paper3()
    loop, x0, _ = _problem(sc, 3, 1, 0)
    goals = loop.destinations[None, :, None, :].expand(3, -1, 2, -1)
    new = rollout(loop, x0, goals, 2, 300)
    ref = numpy_rollout(loop, x0, 2, 300, goals=goals)
    assert not ref.active[..., -1].all(), "some aircraft should have arrived"
    np.testing.assert_allclose(new.states.numpy(), ref.states, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(new.inputs.numpy(), ref.inputs, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(new.active.numpy(), ref.active)


@pytest.mark.parametrize("model", ["default", "product", "dnf-reversing"])
def test_rollout_matches_the_numpy_loop_with_mpc_goals(model):
    sc = paper6()
    loop, x0, z = _problem(sc, 3, 3, 2, model=MODELS[model])
    domain = GoalDomain(extend=False)  # the frozen code's goal rule
    new = rollout(loop, x0, ParamGoals(z, loop, domain), 3, 30)
    ref = numpy_rollout(loop, x0, 3, 30, z=z, domain=domain, candidates=[2, 0])
    np.testing.assert_allclose(new.states[[2, 0]].numpy(), ref.states, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(new.goals[[2, 0]].numpy(), ref.goals, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("checkpoint", [True, 7])
def test_checkpointing_changes_neither_values_nor_gradients(checkpoint):
    sc = paper3()
    loop, x0, z = _problem(sc, 4, 3, 3)
    domain = GoalDomain(extend=False)  # the frozen code's goal rule
    results = []
    for ck in (False, checkpoint):
        zz = z.clone().requires_grad_(True)
        traj = rollout(loop, x0, ParamGoals(zz, loop, domain), 3, 20, checkpoint=ck)
        loss = traj.states[:, :, -1, :2].square().sum() + traj.states[..., 3].mean() + traj.inputs[..., 1].square().mean()
        (g,) = torch.autograd.grad(loss, zz)
        results.append((traj.states.detach(), g))
    torch.testing.assert_close(results[0][0], results[1][0], rtol=0, atol=0)
    torch.testing.assert_close(results[0][1], results[1][1], rtol=1e-12, atol=1e-14)


def test_gradients_match_the_frozen_code():
    sc = random_encounter(4, seed=5)
    loop, x0, z = _problem(sc, 3, 2, 4)
    domain = GoalDomain(extend=False)  # the frozen code's goal rule
    grads = []
    for fn in (rollout, rollout_v0):
        zz = z.clone().requires_grad_(True)
        traj = fn(loop, x0, ParamGoals(zz, loop, domain), 2, 25)
        (g,) = torch.autograd.grad(traj.states[..., :2].square().sum() + traj.inputs.square().sum(), zz)
        grads.append(g)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("p_axis", ["heading", "desired"])
def test_custom_law_takes_the_generic_path_with_the_same_result(p_axis):
    class Wrapped:  # a plain callable law: not a DipolarNFLaw
        name = "dnf-saturated"

        def __init__(self, gains):
            self.inner = make_control_law("dnf-saturated", gains)
            self.gains = self.inner.gains

        def __call__(self, state, field, goal):
            assert goal.shape[-1] == 3  # the goal's theta_id reaches a custom law (issue 15)
            return self.inner(state, field, goal)

    sc = random_encounter(4, seed=1)
    loop, x0, z = _problem(sc, 3, 2, 5)
    gains = dataclasses.replace(loop.law.gains, forward_only=False, p_axis=p_axis)  # p_i on theta_id needs it
    loop = dataclasses.replace(loop, law=make_control_law("dnf-saturated", gains))
    custom = dataclasses.replace(loop, law=Wrapped(gains))
    domain = GoalDomain(extend=False)  # the frozen code's goal rule
    a = rollout(loop, x0, ParamGoals(z, loop, domain), 2, 20)
    b = rollout(custom, x0, ParamGoals(z, custom, domain), 2, 20)
    torch.testing.assert_close(a.states, b.states, **TOL)
    torch.testing.assert_close(a.inputs, b.inputs, **TOL)


def test_law_subclass_changing_only_the_goal_term_is_honoured():
    class Doubled(DipolarNFLaw):
        name = "doubled"

        def goal_term(self, k_z):
            return 2.0 * self.gains.k_u * torch.tanh(k_z)

    sc = paper3()
    loop, x0, z = _problem(sc, 2, 2, 6)
    doubled = dataclasses.replace(loop, law=Doubled())
    domain = GoalDomain(extend=False)  # the frozen code's goal rule
    fast = rollout(doubled, x0, ParamGoals(z, doubled, domain), 2, 15)

    class AsCallable:  # the same law through the generic path
        def __init__(self, law):
            self.law = law

        def __call__(self, state, field, goal):
            return self.law(state, field, goal)

    generic = dataclasses.replace(loop, law=AsCallable(Doubled()))
    slow = rollout(generic, x0, ParamGoals(z, generic, domain), 2, 15)
    torch.testing.assert_close(fast.states, slow.states, **TOL)


@pytest.mark.parametrize("coupling", ["sensing", "product"])
@pytest.mark.parametrize("f_level", [0.0, 0.05])
def test_navigation_field_matches_frozen_code(coupling, f_level):
    gen = torch.Generator().manual_seed(7)
    q = (torch.rand(5, 2, 6, 2, generator=gen, dtype=F64) - 0.5) * 1.4  # extra leading dimension
    goal = (torch.rand(5, 2, 6, 2, generator=gen, dtype=F64) - 0.5) * 1.2
    heading = torch.rand(5, 2, 6, generator=gen, dtype=F64) * 2 * math.pi
    radii = torch.full((6,), 0.02, dtype=F64)
    active = torch.rand(5, 2, 6, generator=gen) > 0.3
    params = FieldParams(coupling=coupling, f_level=f_level, f_threshold=1.0)
    for act in (None, active):
        new = navigation_field(q, goal, heading, radii, params, act)
        phi, grad = _navigation_field_v0(q, goal, heading, radii, params, act)
        torch.testing.assert_close(new.phi, phi, **TOL)
        torch.testing.assert_close(new.grad, grad, rtol=1e-10, atol=1e-12)


def test_constraint_violation_matches_frozen_code_and_numpy():
    sc = random_encounter(6, seed=2)
    loop, x0, z = _problem(sc, 8, 2, 8)
    traj = rollout(loop, x0, ParamGoals(z, loop, GoalDomain(extend=False)), 2, 30)
    for radius_factor, speeds, limit in ((8.0, (380.0, 470.0), None), (8.0, (380.0, 470.0), 0.3), (1.0, (0.0, 1e4), None)):
        ctx = CostContext(sc.destinations(F64)[:, :2], sc.radii(F64) * radius_factor, speeds, turn_rate_limit=limit)
        new, old = constraint_violation(traj, ctx), constraint_violation_v0(traj, ctx)
        assert (old > 0).any() if radius_factor > 1 else (old == 0).any()
        torch.testing.assert_close(new, old, rtol=1e-10, atol=1e-10)
        assert torch.equal(new == 0, old == 0)
        ref = numpy_constraint_violation(numpy_rollout(loop, x0, 2, 30, z=z, domain=GoalDomain(extend=False)),
                                         loop.length_scale_nm, loop.dt, ctx)
        np.testing.assert_allclose(new.numpy(), ref, rtol=1e-9, atol=1e-9)


def test_separation_check_skips_only_pairs_that_cannot_intrude():
    """The bounding-box cull drops most pairs of spread-out traffic and changes no violation."""
    from nftorch.costs import _boxes_within
    from nftorch.rollout import Trajectory

    gen = torch.Generator().manual_seed(3)
    b, a, k = 4, 12, 25
    start = torch.rand(1, a, 1, 2, generator=gen, dtype=F64) * 600.0 - 300.0  # nm
    heading = torch.rand(1, a, 1, generator=gen, dtype=F64) * 2 * math.pi
    t = torch.arange(k + 1, dtype=F64).view(1, 1, -1)
    wiggle = torch.randn(b, a, k + 1, generator=gen, dtype=F64).cumsum(-1) * 0.05
    pos = start + 7.5 * t.unsqueeze(-1) * torch.stack((torch.cos(heading + wiggle), torch.sin(heading + wiggle)), -1)
    pos[1, 1] = pos[1, 0] + torch.tensor([3.0, 1.0], dtype=F64)  # candidate 1: aircraft 1 flies 3.2 nm off aircraft 0
    north = pos[3, 2, :1] + 7.5 * t[0, 0].unsqueeze(-1) * torch.tensor([0.0, 1.0], dtype=F64)
    pos[3, 2], pos[3, 3] = north, north + torch.tensor([4.0, 0.0], dtype=F64)  # candidate 3: boxes 4 nm apart in x
    pos[3, 7], pos[3, 6] = north + 100.0, north + torch.tensor([104.0, 100.0], dtype=F64)  # and the other way round
    active = torch.ones(b, a, k + 1, dtype=torch.bool)
    active[2, 0, 10:] = False  # candidate 2: aircraft 0 arrives half way (parked far away afterwards)
    active[:, 5] = False  # aircraft 5 never flies
    R = 300.0
    states = torch.cat((pos / R, torch.zeros(b, a, k + 1, 1, dtype=F64), torch.full((b, a, k + 1, 1), 450.0 / 60 / R, dtype=F64)), -1)
    traj = Trajectory(states, torch.zeros(b, a, k, 2, dtype=F64), active, torch.zeros(b, a, k, 3, dtype=F64), 1.0, 1, R)
    radii = torch.full((a,), 2.5, dtype=F64)
    ctx = CostContext(torch.zeros(a, 2, dtype=F64), radii, (0.0, 1e4))
    i, j = torch.triu_indices(a, a, 1)
    near = _boxes_within(states[:, :, 1:, 0], states[:, :, 1:, 1], active[:, :, :-1], i, j,
                         torch.full((i.numel(),), 5.0 / R, dtype=F64))
    assert 0 < int(near.sum()) < i.numel() // 2
    new, old = constraint_violation(traj, ctx), constraint_violation_v0(traj, ctx)
    assert float(old[1]) > 0 and float(old[3]) > 0
    assert torch.equal(new == 0, old == 0)
    torch.testing.assert_close(new, old, rtol=1e-12, atol=0)


def test_separation_check_is_chunked_without_changing_values(monkeypatch):
    import nftorch.costs as costs

    sc = random_encounter(5, seed=4)
    loop, x0, z = _problem(sc, 4, 2, 9)
    traj = rollout(loop, x0, ParamGoals(z, loop, GoalDomain(extend=False)), 2, 30)
    ctx = CostContext(sc.destinations(F64)[:, :2], sc.radii(F64) * 10.0, (300.0, 600.0))
    whole = constraint_violation(traj, ctx)
    monkeypatch.setattr(costs, "_PAIR_CHUNK", 7)  # a few samples per chunk
    torch.testing.assert_close(constraint_violation(traj, ctx), whole, rtol=1e-12, atol=0)
    value = make_cost("straightness")(traj, ctx).value
    assert value.shape == (4,)


def test_bad_checkpoint_values_are_refused():
    sc = paper3()
    loop, x0, z = _problem(sc, 1, 1, 0)
    for bad in (-1, 1.5, "yes"):
        with pytest.raises(ConfigError, match="checkpoint"):
            rollout(loop, x0, ParamGoals(z, loop, GoalDomain(extend=False)), 1, 5, checkpoint=bad)


def test_bench_quick_smoke(tmp_path):
    """``nftorch bench --quick``: the checkout's experiments/bench.py, with the references, every section."""
    from nftorch import cli

    with pytest.raises(SystemExit) as exit_info:
        cli.main(["bench", "--quick", "--out", str(tmp_path)])
    assert exit_info.value.code == 0
    report = json.loads((tmp_path / "bench.json").read_text())
    assert report["command"].startswith("nftorch bench --threads 1 --quick")
    assert report["reference"]["max_state_difference"] < 1e-8
    assert {"throughput", "e2e", "memory", "accuracy", "machine"} <= set(report)
    assert not [r for r in report["memory"] if r.get("error")], report["memory"]  # its spawned probes ran
    assert (tmp_path / "bench.md").exists()
