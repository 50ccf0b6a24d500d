"""Planar geometry shared by the metrics, the costs and the planner (nftorch.physics.geometry):
the masked pairwise distance against the inline code it replaced, bit for bit."""

from __future__ import annotations

import math

import pytest
import torch

from nftorch.costs import CostContext, SoftCostTemps, hinge, soft_barrier
from nftorch.physics.geometry import inside_turning_circle, masked_pairwise_distances, pairwise_distances
from nftorch.rollout import Trajectory


def _random_positions(shape, dtype, seed):
    """``shape + (2,)`` positions with some exactly coinciding aircraft, and a random ``active``."""
    g = torch.Generator().manual_seed(seed)
    pos = 100.0 * torch.rand(shape + (2,), generator=g, dtype=torch.float64) - 50.0
    pos[..., 1, :, :] = pos[..., 0, :, :]  # aircraft 0 and 1 at the same spot: a zero off-diagonal distance
    active = torch.rand(shape, generator=g) < 0.7
    return pos.to(dtype), active


def _old_metrics(pos, flying):
    """nftorch.metrics.compute_metrics before the shared function (``(A, K, 2)``)."""
    dist = pairwise_distances(pos[..., 0], pos[..., 1])
    both = flying.unsqueeze(1) & flying.unsqueeze(0)
    eye = torch.eye(pos.shape[0], dtype=torch.bool).unsqueeze(-1)
    return torch.where(both & ~eye, dist, torch.full_like(dist, float("inf")))


def _old_involved(pos, flying):
    """nftorch.planner.step.PlanStep.involved before the shared function (``(M, A, T, 2)``)."""
    d = pairwise_distances(pos[..., 0], pos[..., 1])
    both = flying.unsqueeze(2) & flying.unsqueeze(1)
    eye = torch.eye(pos.shape[1], dtype=torch.bool).unsqueeze(-1)
    return torch.where(both & ~eye, d, torch.full_like(d, math.inf))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_masked_pairwise_distances_equal_the_inline_code_they_replace(dtype):
    pos, active = _random_positions((5, 40), dtype, 0)
    new = masked_pairwise_distances(pos[..., 0], pos[..., 1], active)
    assert new.shape == (5, 5, 40)
    assert torch.equal(new, _old_metrics(pos, active))
    pos, active = _random_positions((3, 6, 25), dtype, 1)
    new = masked_pairwise_distances(pos[..., 0], pos[..., 1], active)
    assert new.shape == (3, 6, 6, 25)
    assert torch.equal(new, _old_involved(pos, active))
    finite = torch.isfinite(new)
    assert finite.any() and not finite.all()  # finite values compared, and masked ones
    both = active.unsqueeze(2) & active.unsqueeze(1) & ~torch.eye(6, dtype=torch.bool).unsqueeze(-1)
    assert torch.equal(finite, both)
    assert torch.equal(new, new.transpose(1, 2))


def _old_soft_separation(pos, flying, radii_nm, temps):
    """The separation term of nftorch.costs.soft_barrier before the shared function (``(B, A, K, 2)``)."""
    n = pos.shape[1]
    dist2 = (pos.unsqueeze(2) - pos.unsqueeze(1)).square().sum(-1)  # (B, A, A, K)
    eye = torch.eye(n, dtype=torch.bool, device=pos.device).unsqueeze(-1)
    dist = torch.sqrt(torch.where(eye, torch.ones_like(dist2), dist2).clamp_min(1e-12))
    limit = (radii_nm.unsqueeze(0) + radii_nm.unsqueeze(1)).to(dist).unsqueeze(-1) + temps.margin_nm
    both = flying.unsqueeze(2) & flying.unsqueeze(1) & ~eye
    pen = hinge(limit - dist, temps.tau_sep_nm)
    return torch.where(both, pen, torch.zeros_like(pen)).sum((1, 2, 3))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_soft_barrier_and_its_gradient_are_the_inline_codes(dtype):
    # the soft barrier's separation term alone (an infinite speed envelope, no turn-rate limit), with
    # aircraft 0 and 1 close enough to be penalised, and at the same spot at times (a zero distance)
    n_aircraft, length_scale, temps = 4, 300.0, SoftCostTemps()
    pos, active = _random_positions((6, n_aircraft, 31), dtype, 2)
    pos = pos / 10.0  # within +-5 nm: most pairs within the protected distance + margin
    g = torch.Generator().manual_seed(3)
    speed = (0.02 * torch.rand((6, n_aircraft, 31), generator=g, dtype=torch.float64)).to(dtype)
    radii = torch.full((n_aircraft,), 2.5, dtype=dtype)
    ctx = CostContext(destinations_nm=torch.zeros(n_aircraft, 2, dtype=dtype), radii_nm=radii,
                      speed_limits_kt=(-math.inf, math.inf))
    values, grads = [], []
    for new in (True, False):
        xy = (pos / length_scale).requires_grad_(True)
        states = torch.cat((xy, torch.zeros_like(speed).unsqueeze(-1), speed.unsqueeze(-1)), -1)
        traj = Trajectory(states, torch.zeros(6, n_aircraft, 30, 2, dtype=dtype), active,
                          torch.zeros(6, n_aircraft, 30, 3, dtype=dtype), 0.1, 1, length_scale)
        if new:
            value = soft_barrier(traj, ctx, temps)
        else:
            # the samples of an aircraft flying at the start or the end of the substep leading to them
            counted = active[:, :, :-1] | active[:, :, 1:]
            old = _old_soft_separation(traj.positions_nm[:, :, 1:], counted, radii, temps)
            value = 0.0 + temps.w_sep * old * traj.dt / 2
        (grad,) = torch.autograd.grad(value.sum(), xy)
        values.append(value.detach())
        grads.append(grad)
    assert (values[0] > 0).all() and torch.isfinite(grads[0]).all() and (grads[0] != 0).any()
    assert torch.equal(values[0], values[1])
    assert torch.equal(grads[0], grads[1])


def test_differentiable_distances_have_finite_gradients_where_hypot_has_none():
    pos, active = _random_positions((4, 10), torch.float64, 4)
    active[:2] = True  # aircraft 0 and 1 flying at the same spot
    for differentiable in (True, False):
        xy = pos.clone().requires_grad_(True)
        d = masked_pairwise_distances(xy[..., 0], xy[..., 1], active, differentiable=differentiable)
        (grad,) = torch.autograd.grad(torch.where(torch.isfinite(d), d, 0.0).sum(), xy)
        assert bool(torch.isfinite(grad).all()) == differentiable



def test_inside_turning_circle_is_the_two_circles_at_every_bearing():
    # brute force: the point in the aircraft's frame against the circles centred abeam at (0, +-R), at
    # headings and bearing errors all round (behind the aircraft included), away from the circles' edges
    g = torch.Generator().manual_seed(5)
    n = 20000
    theta = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    err = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64) - math.pi
    d = 12.0 * torch.rand(n, generator=g, dtype=torch.float64)
    radius = 2.0 + 4.0 * torch.rand(n, generator=g, dtype=torch.float64)
    px, py = d * torch.cos(err), d * torch.sin(err)  # in the aircraft's frame
    gap = torch.minimum(torch.hypot(px, py - radius), torch.hypot(px, py + radius)) - radius
    clear = gap.abs() > 1e-9
    inside = inside_turning_circle(d, torch.sin(err), radius)
    assert torch.equal(inside[clear], (gap < 0)[clear])
    # the homogeneous form of terminal_heading_goal: (d^2, cross product of the heading with the offset)
    dx, dy = d * torch.cos(theta + err), d * torch.sin(theta + err)
    cross = torch.cos(theta) * dy - torch.sin(theta) * dx
    assert torch.equal(inside_turning_circle(dx * dx + dy * dy, cross, radius)[clear], (gap < 0)[clear])
    behind = err.abs() > 0.5 * math.pi
    assert (inside & behind).any() and (~inside & behind & (d < 2 * radius)).any()  # both kinds seen
    one = torch.ones((), dtype=torch.float64)
    assert not inside_turning_circle(0.0 * one, 0.0 * one, 5.0 * one)  # the aircraft itself, (d^2, d sin e)
    assert not inside_turning_circle(4.0 * one, math.sin(math.pi) * one, 5.0 * one)  # 4 nm dead astern
    assert inside_turning_circle(4.0 * one, math.sin(math.radians(150)) * one, 5.0 * one)  # 4 < 2 R sin 150


def _capture_heading(dist_nm: float, off_deg: float) -> float:
    """The heading (deg) goals_from_params gives an aircraft at 450 kt heading ``off_deg`` away from a
    destination ``dist_nm`` east, on a capturing range (0: aimed at it; ``off_deg``: straight on)."""
    from nftorch.goals import GoalDomain, goals_from_params
    from nftorch.scenario import Aircraft, Scenario
    from nftorch.simulation import ModelConfig, build_closed_loop, initial_state

    sc = Scenario("terminal", 300.0, (Aircraft("AC1", 0.0, 0.0, off_deg, 450.0, dist_nm, 0.0, 0.0),))
    loop = build_closed_loop(sc, ModelConfig(), torch.float64)
    z = torch.tensor([[[1.0, 0.5]]], dtype=torch.float64)
    return math.degrees(float(goals_from_params(z, initial_state(sc), loop, GoalDomain())[0, 0, 2]))


def test_the_extend_rule_clamps_the_bearing_error_at_90_degrees():
    # goals_from_params tests the turning circles with the bearing error clamped at 90 deg: behind the
    # aircraft a destination within 2 R (10.2 nm at 450 kt) counts as out of reach even outside the
    # circles, where the terminal pursuit's test (tests/test_terminal.py) turns to it. Kept as flown:
    # the circles' own test changes the trajectories of such aircraft
    assert _capture_heading(6.0, 100.0) == pytest.approx(100.0)  # inside: 6 < 2 R sin 100 = 10.07
    assert _capture_heading(12.0, 150.0) == pytest.approx(0.0)  # beyond 2 R: aimed at the destination
    assert _capture_heading(8.0, 150.0) == pytest.approx(150.0)  # outside the circles (8 > 2 R sin 150), on
    assert _capture_heading(6.0, 180.0) == pytest.approx(180.0)  # dead astern, on
