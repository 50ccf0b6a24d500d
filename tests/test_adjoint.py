"""The hand-written backward of the rollout (nftorch.physics.adjoint) against autograd.

The manual path must give the same trajectory (bit for bit: same operations in the same order) and
the same gradients (to rounding) as recording every operation, on every case it covers, and must
hand everything else to autograd.
"""

import dataclasses

import pytest
import torch

from nftorch.errors import ConfigError
from nftorch.goals import GoalDomain, ParamGoals
from nftorch.physics import adjoint
from nftorch.physics.control import ControlGains
from nftorch.physics.field import FieldParams
from nftorch.rollout import rollout
from nftorch.scenario import paper3, random_encounter
from nftorch.simulation import ModelConfig, build_closed_loop, initial_state
from nftorch.wind import WindConfig, WindField

F64 = torch.float64


#: the model the hand-written backward covers: the default without the vehicle's bank limit and speed hold
MANUAL = ModelConfig.legacy(bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None)


def _problem(scenario, batch, n_segments, seed, dtype=F64, model=MANUAL):
    loop = build_closed_loop(scenario, model, dtype)
    gen = torch.Generator().manual_seed(seed)
    x0 = initial_state(scenario, dtype).expand(batch, -1, -1).clone()
    x0[..., :2] += 0.05 * (torch.rand(batch, scenario.n_aircraft, 2, generator=gen, dtype=dtype) - 0.5)
    x0[..., 3] *= 1 + 0.2 * torch.rand(batch, scenario.n_aircraft, generator=gen, dtype=dtype)
    z = torch.rand(batch, scenario.n_aircraft, n_segments, 2, generator=gen, dtype=dtype)
    return loop, x0, z


def _loss(traj):
    """A scalar touching every output: positions, headings (through sin), speeds, both inputs."""
    return (traj.states[..., :2].square().sum() + traj.states[..., 2].sin().sum() + traj.states[..., 3].sum()
            + 1e-3 * traj.inputs.square().sum())


def _both(loop, x0, goals_of, n_segments, steps, active0=None, **kw):
    """Trajectory and gradients (goal parameters, initial state) with the manual and autograd backward."""
    out = {}
    for mode in ("manual", "autograd"):
        xx = x0.clone().requires_grad_(True)
        goals, leaf = goals_of()
        traj = rollout(loop, xx, goals, n_segments, steps, active0, backward=mode, **kw)
        grads = torch.autograd.grad(_loss(traj), (leaf, xx))
        out[mode] = (traj, grads)
    return out["manual"], out["autograd"]


def _param_goals(loop, z):
    def make():
        zz = z.clone().requires_grad_(True)
        return ParamGoals(zz, loop, GoalDomain()), zz
    return make


def _assert_same(manual, auto, rtol=1e-9, atol=1e-11):
    (tm, gm), (ta, ga) = manual, auto
    assert torch.equal(tm.states, ta.states) and torch.equal(tm.inputs, ta.inputs)
    assert torch.equal(tm.active, ta.active) and torch.equal(tm.goals, ta.goals)
    for a, b in zip(gm, ga):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, rtol=rtol, atol=atol)


MODELS = {
    # the hand-written backward covers the vehicle without a bank limit or speed hold (the default
    # model's limits fall back to autograd: see test_unsupported_models_fall_back)
    "default": ModelConfig.legacy(bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None),
    "dnf-linear": ModelConfig.legacy(law="dnf", bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None),
    "dnf-reversing": ModelConfig.legacy(law="dnf", gains=ControlGains(forward_only=False), bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None),
    "saturated-reversing": ModelConfig.legacy(gains=ControlGains(forward_only=False), bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None),
    # eq. (11) with p_i on the desired orientation theta_id (issue 15)
    "saturated-desired-axis": ModelConfig.legacy(gains=ControlGains(forward_only=False, p_axis="desired"),
                                          bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None),
}


@pytest.mark.parametrize("model", sorted(MODELS))
@pytest.mark.parametrize("seed", [0, 1])
def test_manual_backward_matches_autograd(model, seed):
    sc = random_encounter(5, seed=seed)
    loop, x0, z = _problem(sc, 4, 3, seed, model=MODELS[model])
    _assert_same(*_both(loop, x0, _param_goals(loop, z), 3, 20))


def test_manual_backward_with_p_on_the_desired_axis():
    """``p_axis="desired"`` (eq. (11)'s p_i on theta_id) on aircraft turned away from their goals, so
    that sgn(p) on theta_id and on theta_i differ: the manual path must take theta_id too."""
    sc = random_encounter(4, seed=5)
    models = {axis: ModelConfig.legacy(gains=ControlGains(forward_only=False, p_axis=axis), bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None)
              for axis in ("desired", "heading")}
    runs = {}
    for axis, model in models.items():
        loop, x0, z = _problem(sc, 3, 2, 5, model=model)
        x0[..., 2] += torch.linspace(-2.5, 2.5, 12, dtype=F64).view(3, 4)  # up to 143 deg off course
        runs[axis] = _both(loop, x0, _param_goals(loop, z), 2, 15)
    assert not torch.equal(runs["desired"][0][0].states, runs["heading"][0][0].states), "the axes must differ here"
    _assert_same(*runs["desired"])


def test_manual_backward_with_arrivals_and_inactive_aircraft():
    """Aircraft inactive from the start, and aircraft arriving (frozen) during the rollout."""
    sc = paper3()
    loop, x0, _ = _problem(sc, 3, 1, 0)
    active0 = torch.ones(3, 3, dtype=torch.bool)
    active0[1, 2] = False
    dest = loop.destinations[None, :, None, :].expand(3, -1, 2, -1)

    def fixed():
        g = dest.clone().requires_grad_(True)
        return g, g

    manual, auto = _both(loop, x0, fixed, 2, 300, active0)
    assert not manual[0].active[..., -1].all() and manual[0].active[..., 0].sum() == 8, "some arrive"
    _assert_same(manual, auto)


@pytest.mark.parametrize("checkpoint", [True, 7])
def test_manual_backward_with_recomputation(checkpoint):
    sc = random_encounter(4, seed=3)
    loop, x0, z = _problem(sc, 3, 2, 3)
    manual, auto = _both(loop, x0, _param_goals(loop, z), 2, 25, checkpoint=checkpoint)
    _assert_same(manual, auto)


def test_manual_backward_in_float32_is_close_to_float64():
    sc = random_encounter(4, seed=2)
    loop, x0, z = _problem(sc, 3, 2, 2)
    (_, g64), _ = _both(loop, x0, _param_goals(loop, z), 2, 20)
    loop32, x32, z32 = build_closed_loop(sc, MANUAL, torch.float32), x0.float(), z.float()
    (_, g32), _ = _both(loop32, x32, _param_goals(loop32, z32), 2, 20)
    torch.testing.assert_close(g32[0].double(), g64[0], rtol=1e-3, atol=1e-3 * float(g64[0].abs().max()))


def test_manual_backward_in_contact_and_at_the_goal():
    """The clamped cases: two aircraft overlapping (pair factor at its floor), an aircraft on the
    workspace boundary and one exactly at its goal (zero field gradient: the law keeps the heading).
    Gradients stay finite and agree."""
    sc = random_encounter(3, seed=4)
    loop, x0, _ = _problem(sc, 2, 1, 4)
    x0[:, 1, :2] = x0[:, 0, :2] + 1e-3  # deep inside each other's protected zone
    x0[0, 2, :2] = torch.tensor([0.0, 0.999], dtype=F64)  # on the workspace boundary (beta0 clamped)
    goals = x0[:, :, None, :3].detach().clone().expand(-1, -1, 1, -1).contiguous()
    goals[1, 2, 0, :2] = x0[1, 2, :2]  # aircraft 2 of candidate 1 sits on its goal
    goals[0, :, 0, :2] = loop.destinations[:, :2]

    def fixed():
        g = goals.clone().requires_grad_(True)
        return g, g

    _assert_same(*_both(loop, x0, fixed, 1, 3))


def test_gradcheck_through_the_manual_backward():
    sc = random_encounter(3, seed=6)
    loop, x0, z = _problem(sc, 2, 2, 6)
    zz = z.clone().requires_grad_(True)

    def f(zv):
        return _loss(rollout(loop, x0, ParamGoals(zv, loop, GoalDomain()), 2, 6, backward="manual"))

    assert torch.autograd.gradcheck(f, (zz,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_unsupported_models_fall_back_to_autograd():
    sc = random_encounter(3, seed=1)
    cases = {
        "product": ModelConfig.legacy(field=FieldParams(coupling="product")),
        "f-term": ModelConfig.legacy(field=FieldParams(f_level=0.05), fallback_heading_goal_range=None, terminal_range_nm=None),
        "wide sensing": ModelConfig.legacy(field=FieldParams(sensing_range=1.5), bank_limit_deg=None, speed_envelope="off", terminal_range_nm=None),
        "bank limit": ModelConfig.legacy(speed_envelope="off"),
        "speed hold": ModelConfig.legacy(bank_limit_deg=None),
        "terminal pursuit": ModelConfig.legacy(bank_limit_deg=None, speed_envelope="off"),
    }
    for name, model in cases.items():
        loop, x0, z = _problem(sc, 2, 1, 1, model=model)
        assert adjoint.supported(loop) is not None, name
        zz = z.clone().requires_grad_(True)
        traj = rollout(loop, x0, ParamGoals(zz, loop, GoalDomain()), 1, 5)  # "auto": autograd
        assert torch.isfinite(torch.autograd.grad(_loss(traj), zz)[0]).all()
        with pytest.raises(ConfigError, match="backward='manual' is not available"):
            rollout(loop, x0, ParamGoals(zz, loop, GoalDomain()), 1, 5, backward="manual")
    loop, x0, z = _problem(sc, 2, 1, 1)
    windy = dataclasses.replace(loop, wind=WindField(WindConfig(), loop.length_scale_nm, 2, seed=0))
    assert "wind" in adjoint.supported(windy)
    with pytest.raises(ConfigError, match="backward must be"):
        rollout(loop, x0, ParamGoals(z, loop, GoalDomain()), 1, 5, backward="fast")


def test_inference_rollouts_do_not_use_the_manual_path():
    sc = random_encounter(3, seed=1)
    loop, x0, z = _problem(sc, 2, 1, 1)
    with torch.inference_mode():
        traj = rollout(loop, x0, ParamGoals(z, loop, GoalDomain()), 1, 5, backward="manual")
    assert traj.states.grad_fn is None
    zz = z.clone().requires_grad_(True)
    traj = rollout(loop, x0, ParamGoals(zz, loop, GoalDomain()), 1, 5)
    assert any("ManualChunk" in type(n).__name__ for n in _graph_nodes(traj.states.grad_fn))


def _graph_nodes(fn, seen=None):
    seen = set() if seen is None else seen
    if fn is None or fn in seen:
        return seen
    seen.add(fn)
    for nxt, _ in fn.next_functions:
        _graph_nodes(nxt, seen)
    return seen


def test_checkpoint_none_recomputes_only_large_backwards(monkeypatch):
    """``checkpoint=None`` (default) recomputes (chunks of 10 substeps) once the estimated tape passes
    the threshold, with the same values and gradients."""
    import nftorch.rollout as ro

    sc = random_encounter(3, seed=2)
    loop, x0, z = _problem(sc, 2, 2, 2)

    def run():
        zz = z.clone().requires_grad_(True)
        traj = rollout(loop, x0, ParamGoals(zz, loop, GoalDomain()), 2, 25)
        nodes = [n for n in _graph_nodes(traj.states.grad_fn) if "ManualChunk" in type(n).__name__]
        return traj.states.detach(), torch.autograd.grad(_loss(traj), zz)[0], len(nodes)

    threshold = ro._AUTO_CHECKPOINT_BYTES  # B=1024, A=24 (the bench's memory case) recomputes, the MPC's sizes not
    assert ro.backward_memory_bytes(1024, 24, 180, torch.float32) > threshold > ro.backward_memory_bytes(300, 12, 180,
                                                                                                        torch.float32)
    small = run()
    assert small[2] == 2  # one node per segment: stored tape
    monkeypatch.setattr(ro, "_AUTO_CHECKPOINT_BYTES", 0)
    large = run()
    assert large[2] == 6  # chunks of 10, 10, 5 substeps per segment: recomputed
    assert torch.equal(small[0], large[0])
    torch.testing.assert_close(small[1], large[1], rtol=1e-12, atol=1e-14)


def test_second_derivatives_need_autograd():
    """The hand-written backward is first order only: asking it for a graph of the gradient fails
    loudly instead of silently dropping terms; backward="autograd" gives second derivatives."""
    sc = random_encounter(3, seed=1)
    loop, x0, z = _problem(sc, 2, 1, 1)
    for mode in ("manual", "autograd"):
        zz = z.clone().requires_grad_(True)
        traj = rollout(loop, x0, ParamGoals(zz, loop, GoalDomain()), 1, 4, backward=mode)
        if mode == "manual":
            with pytest.raises(ConfigError, match="first derivatives only.*backward='autograd'"):
                torch.autograd.grad(_loss(traj), zz, create_graph=True)
        else:
            (g,) = torch.autograd.grad(_loss(traj), zz, create_graph=True)
            assert torch.isfinite(torch.autograd.grad(g.sum(), zz)[0]).all()


def test_backward_twice_with_retain_graph():
    sc = random_encounter(3, seed=1)
    loop, x0, z = _problem(sc, 2, 1, 1)
    zz = z.clone().requires_grad_(True)
    loss = _loss(rollout(loop, x0, ParamGoals(zz, loop, GoalDomain()), 1, 6))
    (g1,) = torch.autograd.grad(loss, zz, retain_graph=True)
    (g2,) = torch.autograd.grad(loss, zz)  # the tape was released: recomputed
    assert torch.equal(g1, g2)


@pytest.mark.parametrize("model", sorted(MODELS))
def test_the_taped_substep_is_the_plain_substep_with_a_tape(model):
    """The hand-written backward tapes the rollout's own substep: asking for the tape changes no
    output and fills exactly the fields of Tape (the adjoint's correctness on that tape is what the
    autograd comparisons and gradchecks test)."""
    from nftorch.physics.substep import substep
    from nftorch.rollout import _goal_components, _prepare

    sc = random_encounter(4, seed=5)
    loop, x0, _ = _problem(sc, 3, 1, 5, model=MODELS[model])
    lp = _prepare(loop, F64, None)
    x, y, theta, u = x0.permute(2, 1, 0).contiguous().unbind(0)
    active = torch.ones_like(x, dtype=torch.bool)
    active[1, 0] = False  # one aircraft not flying: its frozen branch is taped too
    carry = (x, y, theta, u, torch.cos(theta), torch.sin(theta), active)
    seg = _goal_components(loop.destinations.expand(3, -1, -1))
    plain = substep(lp, carry, seg)
    filled: dict = {}
    taped = substep(lp, carry, seg, filled)
    for a, b in zip((*plain[0], *plain[1:]), (*taped[0], *taped[1:])):
        assert torch.equal(a, b)
    assert set(filled) == set(adjoint.Tape._fields)
    tape = adjoint.Tape(**filled)
    assert torch.equal(tape.grad_x, tape.e_x * tape.factor2)  # the taped gradient is the one the law used


def test_gradcheck_of_one_manual_chunk_against_autograd():
    """ManualChunk's backward (every input: state, goal) against finite differences, arrival freeze included."""
    sc = random_encounter(3, seed=7)
    loop, x0, _ = _problem(sc, 2, 1, 7)
    from nftorch.rollout import _goal_components, _prepare

    consts = adjoint.make_consts(_prepare(loop, F64, None))
    x, y, theta, u = (v.clone().requires_grad_(True) for v in x0.permute(2, 1, 0).contiguous().unbind(0))
    active = torch.ones_like(x, dtype=torch.bool)
    active[2, 1] = False
    gx, gy, nx, ny = (v.clone().requires_grad_(True) for v in _goal_components(loop.destinations.expand(2, -1, -1)))

    def f(*args):
        out, _ = adjoint.ManualChunk.apply(consts, 4, False, *args[:4], active, *args[4:])
        return out

    assert torch.autograd.gradcheck(f, (x, y, theta, u, gx, gy, nx, ny), eps=1e-6, atol=1e-5, rtol=1e-4)
