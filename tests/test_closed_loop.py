"""The control law, the integrator and the batched rollout (eq. (2), (7)-(11))."""

import dataclasses
import math

import pytest
import torch

from nftorch.errors import ConfigError
from nftorch.physics.control import CONTROL_LAWS, ControlGains, ControlOutput, make_control_law
from nftorch.physics.field import FieldParams, navigation_field
from nftorch.rollout import rollout
from nftorch.scenario import Aircraft, Scenario, paper3, paper6, random_encounter, resolve_scenario
from nftorch.simulation import ModelConfig, build_closed_loop, initial_state, simulate

F64 = torch.float64


def test_law_is_finite_exactly_at_the_goal_and_with_zero_speed():
    sc = paper3()
    loop = build_closed_loop(sc)
    x0 = initial_state(sc).clone()
    x0[..., 3] = 0.0
    goal = x0[..., :2].clone()  # every aircraft sits on its goal
    heading = torch.zeros(1, 3, dtype=F64)
    x0.requires_grad_(True)
    field = navigation_field(x0[..., :2], goal, heading, loop.radii, loop.field)
    for name in CONTROL_LAWS:
        out = make_control_law(name)(x0, field, goal)
        total = sum(t.sum() for t in out)
        (g,) = torch.autograd.grad(total, x0, retain_graph=True)
        assert all(torch.isfinite(t).all() for t in out) and torch.isfinite(g).all(), name


def test_unknown_law_and_bad_gains_are_refused():
    with pytest.raises(ConfigError, match="unknown control law"):
        make_control_law("nope")
    with pytest.raises(ConfigError, match="k_u"):
        ControlGains(k_u=-1.0)
    with pytest.raises(ConfigError, match="k_theta"):
        ModelConfig(gains=ControlGains(k_theta=20.0), dt_min=0.1) and build_closed_loop(paper3(), ModelConfig(gains=ControlGains(k_theta=20.0)))


def test_saturated_law_bounds_the_far_field_speed():
    """Far goals cannot command absurd speeds: u* <= K_u / (K_b + M)."""
    law = make_control_law("dnf-saturated")
    cap_kt = law.cruise_speed() * 300.0 * 60.0
    assert 500.0 < cap_kt < 560.0
    sc = paper3()
    loop = build_closed_loop(sc)
    x0 = initial_state(sc)
    far_goal = -x0[0, :, :2].unsqueeze(0) * 1.0  # the antipodal point, 400 nm away
    goals = torch.cat((far_goal, x0[..., 2:3]), -1).unsqueeze(2)
    traj = rollout(loop, x0, goals, 1, 100)
    assert traj.speeds_kt.max() <= cap_kt + 1e-6


def test_batched_rollout_equals_one_candidate_at_a_time():
    sc = random_encounter(4, seed=3)
    loop = build_closed_loop(sc)
    gen = torch.Generator().manual_seed(0)
    x0 = initial_state(sc).expand(5, -1, -1).clone()
    x0[..., 3] *= 1 + 0.1 * torch.rand(5, 4, generator=gen, dtype=F64)
    goals = (torch.rand(5, 4, 2, 3, generator=gen, dtype=F64) - 0.5) * 1.2
    batched = rollout(loop, x0, goals, 2, 30)
    for b in range(5):
        single = rollout(loop, x0[b : b + 1], goals[b : b + 1], 2, 30)
        torch.testing.assert_close(batched.states[b : b + 1], single.states, rtol=1e-12, atol=1e-12)


def test_rollout_is_differentiable_end_to_end():
    sc = paper3()
    loop = build_closed_loop(sc)
    x0 = initial_state(sc)
    goals = torch.cat((x0[..., :2] * 0.5, x0[..., 2:3]), -1).unsqueeze(2).repeat(1, 1, 2, 1)
    goals.requires_grad_(True)
    traj = rollout(loop, x0, goals, 2, 20)
    loss = traj.states[:, :, -1, :2].square().sum() + traj.states[..., 3].mean()
    (g,) = torch.autograd.grad(loss, goals)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


@pytest.mark.parametrize("seed", [0, 1])
def test_integration_step_converges_at_first_order(seed):
    """dt = 0.1 min against a dt = 0.0125 min reference over 30 minutes: under 1 nm, halving with dt.

    (Symmetric encounters such as paper3 pass through a bifurcation, where any step size picks a
    side; convergence is a property of the regular cases checked here.)
    """
    sc = random_encounter(4, seed)
    ref = simulate(sc, 30.0, ModelConfig.paper(dt_min=0.0125)).trajectory.positions_nm[0, :, -1]
    err = {dt: float((simulate(sc, 30.0, ModelConfig.paper(dt_min=dt)).trajectory.positions_nm[0, :, -1] - ref).norm(dim=-1).max())
           for dt in (0.1, 0.05)}
    assert err[0.1] < 1.0
    assert 1.6 < err[0.1] / err[0.05] < 2.8, err


def test_arrived_aircraft_leave_the_sector():
    sc = paper3()
    res = simulate(sc, 200.0)
    traj = res.trajectory
    arrival = traj.arrival_step()[0]
    assert (arrival <= traj.n_steps).all()
    for i in range(3):
        k = int(arrival[i])
        frozen = traj.states[0, i, k:]
        assert torch.equal(frozen, frozen[:1].expand_as(frozen))
        assert not traj.active[0, i, k:].any()


def test_paper3_pure_navigation_function_reproduces_fig3_4():
    """Fig. 3-4 with the paper preset's (saturated) law: conflict-free, speeds decaying far below 366 kt at
    the goal. The figure's aircraft need over 300 min and never exceed 454 kt; this model arrives
    after about an hour, cruising at up to the law's bound K_u / (K_b + M) = 531 kt
    (docs/model.md, departure 2), and brakes only in the last ~3 minutes."""
    res = simulate(paper3(), 300.0, model=ModelConfig.paper())
    m = res.metrics
    assert m.los_count == 0 and 70.0 < m.min_separation_nm < 80.0
    assert m.all_arrived
    assert m.arrival_time_min == pytest.approx({"AC1": 62.0, "AC2": 62.3, "AC3": 60.2}, abs=1.5)
    assert 30.0 < m.min_speed_kt < 0.5 * 366.0  # Fig. 4: decays towards zero
    assert 520.0 < m.max_speed_kt < 531.0
    traj = res.trajectory
    per_min = round(1.0 / traj.dt)
    for i, k in enumerate(traj.arrival_step()[0].tolist()):
        speed = traj.speeds_kt[0, i, :k]
        cruise, approach = speed[: k - round(3.5 * per_min)], speed[k - 2 * per_min:]
        assert ((cruise >= 366.0) & (cruise <= 540.0)).all(), i  # inside the envelope until the final approach
        assert (approach.diff() <= 1e-9).all(), i  # then a monotonic decay ...
        assert 200.0 < float(approach[0]) < 260.0 and float(approach[-1]) < 50.0, i  # ... to below 50 kt


def test_forward_only_never_flies_backwards():
    for seed in range(3):
        traj = simulate(random_encounter(6, seed), 120.0).trajectory
        assert (traj.speeds_kt[traj.active] >= 0).all()


@pytest.mark.parametrize("n_aircraft", [2, 3, 5, 8])
def test_random_encounters_pure_closed_loop_keep_separation(n_aircraft):
    for seed in range(5):
        sc = random_encounter(n_aircraft, seed=100 + seed)
        m = simulate(sc, 150.0).metrics
        assert m.los_count == 0, (sc.name, m.los_events)
        assert math.isfinite(m.min_separation_nm)


_THETA_ID = dataclasses.replace(ModelConfig.paper().gains, forward_only=False, p_axis="desired")


@pytest.mark.parametrize("name", ["paper3", "paper6", "random-8-s1"])
def test_p_on_the_desired_axis_equals_forward_only_on_the_paper_encounters(name):
    """Eq. (11) with p_i on theta_id (issue 15): an aircraft that stays on the near side of its goal's
    pseudo-obstacle line has p_i < 0, so the law is forward-only there, bit for bit; the printed
    formula (p_i on theta_i) flies backwards on the same encounters (docs/model.md)."""
    sc = resolve_scenario(name)
    minutes = 300.0 if name == "paper6" else 120.0
    fwd = simulate(sc, minutes, ModelConfig.paper()).trajectory
    desired = simulate(sc, minutes, ModelConfig.paper(gains=_THETA_ID)).trajectory
    assert torch.equal(fwd.states, desired.states)
    printed = simulate(sc, minutes, ModelConfig.paper(gains=dataclasses.replace(_THETA_ID, p_axis="heading")))
    assert float(printed.trajectory.speeds_kt.min()) < 0.0


def test_p_on_the_desired_axis_still_reverses_past_the_goal_line():
    """Past the pseudo-obstacle line (20 nm beyond its goal, flying away) theta_id gives p_i > 0 and the
    unicycle law flies backwards (below -400 kt); forward_only turns back: why the preset keeps it."""
    d = paper3().to_dict()
    d["aircraft"] = [dict(d["aircraft"][0], x_nm=0.0, y_nm=-20.0, heading_deg=270.0, dest_x_nm=0.0, dest_y_nm=0.0,
                          dest_heading_deg=270.0)]
    sc = Scenario.from_dict(d)
    desired = simulate(sc, 30.0, ModelConfig.paper(gains=_THETA_ID))
    fwd = simulate(sc, 30.0, ModelConfig.paper())
    assert float(desired.trajectory.speeds_kt.min()) < -400.0
    assert float(fwd.trajectory.speeds_kt.min()) > 0.0 and fwd.metrics.all_arrived
    with pytest.raises(ConfigError, match="p_axis"):
        ControlGains(p_axis="desired")  # forward_only fixes sgn(p): the axis would be ignored
    with pytest.raises(ConfigError, match="p_axis"):
        ControlGains(forward_only=False, p_axis="sideways")


def test_eq8_cross_terms_exceed_m_along_the_paper3_run():
    """Eq. (8) asks M > |sum_j grad_i Phi_j . J_i|; along paper3's pure-NF run under the paper preset
    the cross terms reach 0.93 (at 20.8 min, 78 nm from the nearest aircraft) against M = 0.1, so the
    convergence argument's premise does not hold (docs/model.md). The cross term is checked against
    central differences of Phi_j in q_i along J_i."""
    from nftorch.metrics import eq8_cross_terms, eq8_margin

    sc, model = paper3(), ModelConfig.paper()
    loop = build_closed_loop(sc, model, F64)
    traj = simulate(sc, 30.0, model).trajectory
    margin = eq8_margin(traj, loop)
    assert margin["m"] == 0.1 and not margin["holds"]
    assert margin["max_cross_term"] == pytest.approx(0.933, abs=0.01) and margin["closest_other_nm"] > 70.0
    assert 0.2 < margin["fraction_above_m"] < 0.5
    cross = eq8_cross_terms(traj, loop)
    i, k = margin["aircraft"], round(margin["time_min"] / traj.dt)
    q, goal = traj.states[0, :, k, :2].double(), traj.goals[0, :, k // traj.steps_per_segment].double()
    heading = traj.states[0, i, k, 2]
    step = 1e-6 * torch.stack((torch.cos(heading), torch.sin(heading)))
    phi = []
    for sign in (1.0, -1.0):
        qq = q.clone()
        qq[i] += sign * step
        phi.append(navigation_field(qq[None], goal[None, :, :2], goal[None, :, 2], loop.radii, loop.field).phi[0])
    fd = (phi[0] - phi[1]) / 2e-6
    fd[i] = 0.0
    assert float(cross[i, k]) == pytest.approx(abs(float(fd.sum())), rel=1e-5)
    assert torch.isnan(cross[~traj.active[0]]).all()


def test_paper_nf_preset_reproduces_fig3_4_on_paper3():
    """The pure-NF figures preset (ModelConfig.paper_nf: law dnf, K_u = 0.015, K_b = 1, product
    coupling): Fig. 3-4's slow arrival (measured 264.3-271.2 min) with the speed never above the
    initial 454 kt and decaying monotonically towards zero over the last 50 nm (down to 3 nm; inside
    the last ~0.2 nm before Delta = 2 nm the dipolar term adds at most 0.24 kt)."""
    sc = paper3()
    res = simulate(sc, 300.0, model=ModelConfig.paper_nf())
    m, traj = res.metrics, res.trajectory
    assert m.all_arrived and min(m.arrival_time_min.values()) > 200.0
    assert m.los_count == 0 and m.max_speed_kt <= 454.0 + 1e-6 and m.min_speed_kt < 5.0
    pos, speed = traj.positions_nm[0], traj.speeds_kt[0]
    for i, k in enumerate(traj.arrival_step()[0].tolist()):
        dest = torch.tensor([sc.aircraft[i].dest_x_nm, sc.aircraft[i].dest_y_nm], dtype=pos.dtype)
        d = (pos[i, :k] - dest).norm(dim=-1)
        window = speed[i, :k][(d <= 50.0) & (d > 3.0)]
        assert window.numel() > 1000 and bool((window[1:] <= window[:-1]).all()), i


def test_paper_nf_preset_fig11_roundabout_is_insensitive_to_a_1e9_degree_perturbation():
    """Fig. 11 under the pure-NF preset: the six aircraft circle at 166-169 nm from the centre and all
    arrive (246-251 min); turning AC1's initial heading by +1e-9 degrees moves no position by more
    than 1e-6 nm. (Under ModelConfig.paper(), the sensing coupling, the same perturbation changes
    every arrival, 203-285 min -> 61 min. A *negative* perturbation, -1e-12 to -1e-6 degrees, breaks
    the paper_nf roundabout too: no aircraft arrives within 600 min; docs/model.md.)"""
    sc = paper6()
    base = simulate(sc, 300.0, ModelConfig.paper_nf())
    acs = list(sc.aircraft)
    acs[0] = dataclasses.replace(acs[0], heading_deg=acs[0].heading_deg + 1e-9)
    turned = simulate(dataclasses.replace(sc, aircraft=tuple(acs)), 300.0, ModelConfig.paper_nf())
    assert base.metrics.all_arrived and base.metrics.los_count == 0
    a, b = base.trajectory, turned.trajectory
    assert a.states.shape == b.states.shape
    assert float((a.positions_nm - b.positions_nm).norm(dim=-1).max()) < 1e-6
    centre = a.positions_nm[0].norm(dim=-1)
    closest = [float(centre[i][a.active[0, i]].min()) for i in range(6)]
    assert all(160.0 < c < 175.0 for c in closest), closest


# ------------------------------------------------------------------ the vehicle's speed hold
def test_speed_hold_saturates_the_commanded_speed_and_never_pushes_an_entry_speed():
    from nftorch.physics.dynamics import step_components

    lo, hi = 1.0, 2.0
    u = torch.tensor([1.5, 1.5, 0.5, 2.5, 0.5])
    # forcing per aircraft: hard braking, hard acceleration, braking below an already-low entry speed,
    # accelerating above an already-high one, accelerating from the low one
    forcing = torch.tensor([-10.0, 10.0, -1.0, 1.0, 4.0])
    zero = torch.zeros(5)
    control = ControlOutput(forcing=forcing, damping=zero, omega=zero)
    free = step_components(zero, zero, zero, u, control, 0.1)
    held = step_components(zero, zero, zero, u, control, 0.1, speed_range=(lo, hi))
    torch.testing.assert_close(free.u, u + 0.1 * forcing)
    torch.testing.assert_close(held.u, torch.tensor([1.0, 2.0, 0.5, 2.5, 0.9]))
    torch.testing.assert_close(held.accel, (held.u - u) / 0.1)
    torch.testing.assert_close(held.x, 0.1 * held.u)  # the position follows the held speed


@pytest.mark.parametrize("held", [(True, False), (False, True)])
def test_hold_speed_keeps_only_the_held_aircraft_inside_the_envelope(held):
    from nftorch.rollout import hold_speed
    from nftorch.scenario import Aircraft

    # two aircraft 120 nm apart flying straight at goals 20 nm ahead: the law brakes them towards ~140 kt
    sc = Scenario("two", 300.0, (Aircraft("AC1", -100.0, 60.0, 0.0, 450.0, -80.0, 60.0, 0.0),
                                  Aircraft("AC2", -100.0, -60.0, 0.0, 450.0, -80.0, -60.0, 0.0)))
    loop = build_closed_loop(sc, ModelConfig.legacy(), torch.float64)
    x0, goals = initial_state(sc, torch.float64), loop.destinations[None, :, None, :]

    def min_speed(h):
        return rollout(hold_speed(loop, h), x0, goals, 1, 25).speeds_kt[0].amin(-1)

    lo = sc.speed_limits_kt[0]
    free, both, mixed = min_speed(False), min_speed(True), min_speed(torch.tensor(held))
    assert bool((free < 200.0).all()) and bool((both >= lo).all())
    for i, h in enumerate(held):
        assert float(mixed[i]) == pytest.approx(float(both[i] if h else free[i]), abs=1e-9)
    assert hold_speed(dataclasses.replace(loop, speed_range=None), torch.tensor(held)).speed_range is None


def test_a_fallback_step_flies_without_the_hold_in_the_fallback_field():
    from nftorch.errors import ConfigError
    from nftorch.rollout import fallback_flight

    sc = paper3()
    loop = build_closed_loop(sc, ModelConfig.legacy(), torch.float64)
    assert loop.speed_range is not None and loop.field.heading_goal_range is None
    flown = fallback_flight(loop)
    assert flown.speed_range is None and flown.field.heading_goal_range == 0.1 and flown.fallback_field is None
    assert flown.field.sensing_range == loop.field.sensing_range  # only the heading's goal range changes
    plain = build_closed_loop(sc, ModelConfig.legacy(fallback_heading_goal_range=None), torch.float64)
    assert fallback_flight(plain).field == plain.field and fallback_flight(plain).speed_range is None
    paper = build_closed_loop(sc, ModelConfig.paper(), torch.float64)
    assert fallback_flight(paper) is paper  # the paper's vehicle: no hold, one field
    for bad in (0.0, -0.1, 11.0, True):
        with pytest.raises(ConfigError, match="fallback_heading_goal_range"):
            ModelConfig(fallback_heading_goal_range=bad)
    with pytest.raises(ConfigError, match="fallback_heading_goal_range.*f-term"):
        ModelConfig(field=FieldParams(f_level=0.1))


def test_pure_navigation_function_flies_the_laws_speed_below_the_envelope():
    # no ground plan, no speed hold: near its destination the law slows the aircraft below 366 kt
    result = simulate(paper3(), 80.0, ModelConfig.legacy())
    speed = result.trajectory.speeds_kt[0][result.trajectory.active[0]]
    assert float(speed.min()) < 300.0


def test_a_near_heading_goal_spreads_an_abreast_pair_less():
    """Two aircraft abreast 6.5 nm apart, destinations 300 nm ahead: the field turns them apart; with
    ``heading_goal_range`` (30 nm) the neighbour's pull on the heading weighs against a goal 30 nm
    ahead instead of 300 nm, so they spread less, and still never come closer."""
    from nftorch.physics.field import FieldParams

    sc = Scenario("abreast", 300.0, (
        Aircraft("AC1", -150.0, 3.25, 0.0, 450.0, 150.0, 3.25, 0.0),
        Aircraft("AC2", -150.0, -3.25, 0.0, 450.0, 150.0, -3.25, 0.0),
    ))

    def spread(heading_goal):
        field = FieldParams(heading_goal_range=None if heading_goal is None else heading_goal / 300.0)
        result = simulate(sc, 20.0, model=ModelConfig(field=field))
        y = result.trajectory.positions_nm[0, :, :, 1]
        return float((y - y[:, :1]).abs().amax()), result.metrics.min_separation_nm

    plain, plain_closest = spread(None)
    near, near_closest = spread(30.0)
    assert plain > 1.8 and near < 0.7 * plain
    assert plain_closest == pytest.approx(6.5, abs=1e-6) and near_closest == pytest.approx(6.5, abs=1e-6)
