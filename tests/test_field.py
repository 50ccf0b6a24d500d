"""Properties of the dipolar navigation function, eq. (3)-(6)."""

import math

import pytest
import torch

from nftorch.errors import ConfigError
from nftorch.physics.field import FieldParams, field_values, navigation_field

F64 = torch.float64
COUPLINGS = ["product", "sensing"]


def random_configuration(gen, batch=4, n=4, radius=0.01):
    """Random non-overlapping positions inside the unit disc, goals and headings."""
    q = torch.empty(batch, n, 2, dtype=F64)
    for b in range(batch):
        placed = []
        while len(placed) < n:
            p = (torch.rand(2, generator=gen, dtype=F64) * 2 - 1) * 0.8
            if p.norm() < 0.85 and all((p - o).norm() > 4 * radius for o in placed):
                placed.append(p)
        q[b] = torch.stack(placed)
    goal = (torch.rand(batch, n, 2, generator=gen, dtype=F64) - 0.5) * 1.2
    heading = torch.rand(batch, n, generator=gen, dtype=F64) * 2 * math.pi
    return q, goal, heading, torch.full((n,), radius, dtype=F64)


@pytest.mark.parametrize("coupling", COUPLINGS)
def test_values_lie_in_unit_interval(coupling):
    gen = torch.Generator().manual_seed(0)
    q, goal, heading, radii = random_configuration(gen, batch=64)
    phi = field_values(q, goal, heading, radii, FieldParams(coupling=coupling, f_level=0.05))
    assert torch.isfinite(phi).all()
    assert (phi >= 0).all() and (phi < 1).all()


@pytest.mark.parametrize("coupling", COUPLINGS)
def test_zero_at_own_goal_when_others_are_far(coupling):
    q = torch.tensor([[[0.1, 0.2], [-0.6, -0.5]]], dtype=F64)
    goal = q.clone()
    goal[0, 1] = torch.tensor([0.5, 0.5], dtype=F64)
    field = navigation_field(q, goal, torch.zeros(1, 2, dtype=F64), torch.full((2,), 0.01, dtype=F64),
                             FieldParams(coupling=coupling, f_level=0.01, f_threshold=1e-3))
    assert field.phi[0, 0] < 1e-12  # exactly 0 up to the clamp of s at 1e-24
    assert torch.isfinite(field.grad).all() and field.grad[0, 0].abs().max() < 1e-6


def test_f_term_keeps_phi_positive_at_goal_when_others_are_near():
    q = torch.tensor([[[0.0, 0.0], [0.03, 0.0]]], dtype=F64)
    params = FieldParams(coupling="product", f_level=0.01, f_threshold=0.1)
    phi = field_values(q, q.clone(), torch.zeros(1, 2, dtype=F64), torch.full((2,), 0.01, dtype=F64), params)
    assert phi[0, 0] > 0


@pytest.mark.parametrize("coupling", COUPLINGS)
def test_tends_to_one_at_protected_zone_contact(coupling):
    r = 0.01
    values = []
    for gap in (1e-1, 1e-2, 1e-4, 1e-7):
        q = torch.tensor([[[0.0, 0.0], [2 * r + gap, 0.0]]], dtype=F64)
        goal = torch.tensor([[[0.0, 0.5], [0.5, 0.5]]], dtype=F64)
        values.append(float(field_values(q, goal, torch.zeros(1, 2, dtype=F64), torch.full((2,), r, dtype=F64),
                                         FieldParams(coupling=coupling))[0, 0]))
    assert values == sorted(values)
    assert values[-1] > 0.99


@pytest.mark.parametrize("boundary_range", [None, 10 / 300])
def test_tends_to_one_at_workspace_boundary(boundary_range):
    r = 0.01
    values = []
    for gap in (1e-1, 1e-2, 1e-4, 1e-8):
        q = torch.tensor([[[1 - r - gap, 0.0]]], dtype=F64)
        values.append(float(field_values(q, torch.zeros(1, 1, 2, dtype=F64), torch.zeros(1, 1, dtype=F64),
                                         torch.full((1,), r, dtype=F64), FieldParams(boundary_range=boundary_range))[0, 0]))
    assert values == sorted(values)
    assert values[-1] > 0.99


def test_sensed_boundary_is_not_felt_far_inside():
    """110 nm inside the boundary, flying at a goal 40 nm away 60 deg off the outward radius, the
    paper's workspace term turns the descent direction inwards; the sensed one (d_b = 10 nm) does not."""
    q = torch.tensor([[[0.6, 0.2]]], dtype=F64)  # |q| = 0.63 R, 110 nm inside
    psi = math.atan2(0.2, 0.6) + math.radians(60)
    goal = q + (40 / 300) * torch.tensor([math.cos(psi), math.sin(psi)], dtype=F64)
    heading = torch.full((1, 1), psi, dtype=F64)
    radii = torch.full((1,), 2.5 / 300, dtype=F64)

    def off_axis_deg(params):
        g = navigation_field(q, goal, heading, radii, params).grad[0, 0]
        d = -(g / g.norm())
        axis = (goal - q)[0, 0] / (goal - q)[0, 0].norm()
        return math.degrees(math.acos(float((d * axis).sum()).__round__(12)))

    assert off_axis_deg(FieldParams(boundary_range=None)) > 1.0
    assert off_axis_deg(FieldParams(boundary_range=10 / 300)) < 1e-3
    with pytest.raises(ConfigError, match="boundary_range"):
        FieldParams(boundary_range=0.0)


@pytest.mark.parametrize("coupling", COUPLINGS)
@pytest.mark.parametrize("f_level,boundary_range", [(0.0, None), (0.05, None), (0.0, 0.2)])
def test_closed_form_gradient_matches_autograd(coupling, f_level, boundary_range):
    gen = torch.Generator().manual_seed(1)
    q, goal, heading, radii = random_configuration(gen, batch=8, n=5)
    params = FieldParams(coupling=coupling, f_level=f_level, f_threshold=1.0, boundary_range=boundary_range)
    q.requires_grad_(True)
    field = navigation_field(q, goal, heading, radii, params)
    own = torch.zeros_like(q)
    for i in range(q.shape[1]):
        (g,) = torch.autograd.grad(field.phi[:, i].sum(), q, retain_graph=True)
        own[:, i] = g[:, i]
    torch.testing.assert_close(field.grad, own, rtol=1e-9, atol=1e-12)


def test_gradient_is_twice_differentiable_gradcheck():
    """The rollout backpropagates through the closed-form gradient: check its derivative too."""
    gen = torch.Generator().manual_seed(2)
    q, goal, heading, radii = random_configuration(gen, batch=2, n=3)
    params = FieldParams()
    q.requires_grad_(True)
    goal.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda q_, g_: navigation_field(q_, g_, heading, radii, params).grad, (q, goal), eps=1e-6, atol=1e-5
    )


def test_float32_agrees_with_float64():
    gen = torch.Generator().manual_seed(3)
    q, goal, heading, radii = random_configuration(gen, batch=16, n=6)
    f64 = navigation_field(q, goal, heading, radii, FieldParams())
    f32 = navigation_field(q.float(), goal.float(), heading.float(), radii.float(), FieldParams())
    torch.testing.assert_close(f32.phi.double(), f64.phi, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(f32.grad.double(), f64.grad, rtol=1e-3, atol=1e-4)


def test_many_aircraft_do_not_overflow():
    """30 aircraft: G spans many orders of magnitude; the log-space evaluation stays finite."""
    gen = torch.Generator().manual_seed(4)
    q, goal, heading, radii = random_configuration(gen, batch=2, n=30, radius=0.005)
    for dtype in (torch.float32, F64):
        field = navigation_field(q.to(dtype), goal.to(dtype), heading.to(dtype), radii.to(dtype), FieldParams())
        assert torch.isfinite(field.phi).all() and torch.isfinite(field.grad).all()


def _approach_cosines(theta_d, eps_nh, stop_radius=0.01):
    """Follow -grad Phi (unit steps) from five starts; |cos| between final offset and theta_d."""
    normal = torch.tensor([math.cos(theta_d), math.sin(theta_d)], dtype=F64)
    q = torch.tensor([[0.5, 0.1], [-0.4, 0.4], [0.2, -0.6], [-0.3, -0.2], [0.6, 0.5]], dtype=F64).unsqueeze(1)
    goal = torch.zeros_like(q)
    heading = torch.full((5, 1), theta_d, dtype=F64)
    radii = torch.full((1,), 1e-3, dtype=F64)
    params = FieldParams(eps_nh=eps_nh)
    for _ in range(3000):
        grad = navigation_field(q, goal, heading, radii, params).grad
        direction = -grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        near = q.norm(dim=-1, keepdim=True) < stop_radius
        q = torch.where(near, q, q + 1e-3 * direction)
    assert (q.norm(dim=-1) < stop_radius).all(), "every integral line reaches the goal"
    return (q[:, 0] @ normal).abs() / q[:, 0].norm(dim=-1)


@pytest.mark.parametrize("heading_deg", [90.0, 0.0, 210.0])
def test_dipolar_integral_lines_arrive_along_the_desired_heading(heading_deg):
    """Integral lines of -grad Phi reach the goal parallel to theta_d (paper Fig. 1).

    The alignment holds down to distances of about sqrt(eps_nh) (closer in, H ~ eps_nh is
    isotropic), so it is checked at 0.01 R with eps_nh = 1e-4, and shown to sharpen as eps_nh -> 0.
    """
    theta_d = math.radians(heading_deg)
    sharp = _approach_cosines(theta_d, 1e-4)
    assert (sharp > 0.95).all(), sharp
    default = _approach_cosines(theta_d, 1e-2)
    assert sharp.mean() > default.mean()


def _heading_and_gradient(goal_nm: float, heading_goal_nm: float | None):
    """The angle (deg) between -grad Phi and the direction the law steers to, and each one's angle
    from the goal bearing, for aircraft 1 at the origin flying east to a goal ``goal_nm`` east with a
    neighbour 6.5 nm north-east (R = 300 nm)."""
    from nftorch.physics.field import field_components, field_constants

    r = 300.0
    p = FieldParams(heading_goal_range=None if heading_goal_nm is None else heading_goal_nm / r)
    x = torch.tensor([[0.0], [4.6 / r]], dtype=torch.float64)
    y = torch.tensor([[0.0], [4.6 / r]], dtype=torch.float64)
    gx = torch.tensor([[goal_nm / r], [-200.0 / r]], dtype=torch.float64)
    gy = torch.zeros_like(gx)
    f = field_components(x, y, gx, gy, torch.ones_like(gx), torch.zeros_like(gx),
                         field_constants(torch.full((2,), 2.5 / r, dtype=torch.float64), p))
    hx, hy = (f.grad_x, f.grad_y) if f.heading_x is None else (f.heading_x, f.heading_y)
    steer = math.degrees(math.atan2(-float(hy[0, 0]), -float(hx[0, 0])))
    plain = math.degrees(math.atan2(-float(f.grad_y[0, 0]), -float(f.grad_x[0, 0])))
    return steer, plain


def test_a_near_heading_goal_weakens_a_neighbours_pull_on_the_heading_only():
    steer_far, plain = _heading_and_gradient(150.0, None)
    assert steer_far == plain and steer_far < -120.0  # a goal 150 nm ahead: turned 128 deg away
    steer_30, plain_30 = _heading_and_gradient(150.0, 30.0)
    steer_10, plain_10 = _heading_and_gradient(150.0, 10.0)
    assert plain_30 == pytest.approx(plain, abs=1e-12) and plain_10 == pytest.approx(plain, abs=1e-12)  # speed law's
    assert -90.0 < steer_30 < -70.0 and -25.0 < steer_10 < -10.0  # still away from it, by less
    # a goal already within L_h: the heading is the plain field's
    near, plain_near = _heading_and_gradient(20.0, 30.0)
    assert near == pytest.approx(plain_near, abs=1e-9)


@pytest.mark.parametrize("bad", [0.0, -0.1, 11.0, True, "0.1"])
def test_heading_goal_range_is_validated(bad):
    with pytest.raises(ConfigError, match="heading_goal_range"):
        FieldParams(heading_goal_range=bad)
