"""The on-board filter's candidate pairs listed once per run of substeps (nftorch.physics.mvp.candidate_pairs,
MVPFilter.for_substeps, the rollout's listing every _ONBOARD_PAIR_STEPS substeps): exact, so the filter,
the rollouts and the plan step are the same bit for bit as with the filter's own culls every call."""

from __future__ import annotations

import math

import pytest
import torch

from nftorch import MPCConfig, MPCPlanner, ModelConfig, resolve_scenario
from nftorch.physics.backup import MVPFilter
from nftorch.physics.mvp import _slack, candidate_pairs, mvp_components
from nftorch.rollout import rollout
from nftorch.simulation import build_closed_loop, initial_state

RANGE, MARGIN, LOOK_AHEAD = 0.4, 0.01, 5.0


def _traffic(n: int, batch: int, seed: int, dtype=torch.float64):
    """``(A, B)`` positions in a unit square, velocities of about 0.1 per minute, some not flying."""
    g = torch.Generator().manual_seed(seed)
    x, y = (torch.rand(n, batch, generator=g, dtype=torch.float64).to(dtype) for _ in range(2))
    heading = 2 * math.pi * torch.rand(n, batch, generator=g, dtype=torch.float64)
    speed = 0.05 + 0.1 * torch.rand(n, batch, generator=g, dtype=torch.float64)
    vx, vy = (speed * heading.cos()).to(dtype), (speed * heading.sin()).to(dtype)
    active = torch.rand(n, batch, generator=g) > 0.1
    radii = (0.01 + 0.01 * torch.rand(n, generator=g, dtype=torch.float64)).to(dtype)
    return x, y, vx, vy, active, radii


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_every_entry_in_range_after_moves_within_the_travel_is_listed(dtype):
    n, batch, travel = 30, 20, 0.05
    x, y, _, _, active, radii = _traffic(n, batch, seed=1, dtype=dtype)
    pairs = candidate_pairs(x, y, active, radii, margin=MARGIN, sensing_range=RANGE, travel=travel)
    listed = set(map(tuple, pairs.index[2:].t().tolist()))
    g = torch.Generator().manual_seed(2)
    limit = RANGE * RANGE * (1.0 + _slack(dtype))  # mvp_components' range test
    hits_near_edge = 0
    for trial in range(40):
        # every aircraft moves by at most travel; half the trials head-on towards aircraft 0's candidates
        if trial % 2:
            angle = 2 * math.pi * torch.rand(n, batch, generator=g, dtype=torch.float64)
            step = travel * torch.rand(n, batch, generator=g, dtype=torch.float64)
        else:
            angle = torch.atan2(y[:1] - y, x[:1] - x).double()
            step = torch.full((n, batch), travel, dtype=torch.float64)
        mx = (x.double() + step * angle.cos()).to(dtype)
        my = (y.double() + step * angle.sin()).to(dtype)
        mx[0], my[0] = x[0], y[0]
        dx, dy = mx.unsqueeze(0) - mx.unsqueeze(1), my.unsqueeze(0) - my.unsqueeze(1)  # [i, j, b]: j - i
        close = (dx * dx + dy * dy <= limit) & active.unsqueeze(0) & active.unsqueeze(1)
        close &= torch.ones(n, n, dtype=torch.bool).triu(1).unsqueeze(-1)
        want = set(map(tuple, close.nonzero().tolist()))
        assert want <= listed
        far = (x.unsqueeze(0) - x.unsqueeze(1)) ** 2 + (y.unsqueeze(0) - y.unsqueeze(1)) ** 2 > limit
        hits_near_edge += len(want & set(map(tuple, (far & close).nonzero().tolist())))
    assert hits_near_edge > 0  # the moves bring pairs into range that were out of it at the listing
    # and the list is a cull: not every pair of every candidate
    assert pairs.zone.numel() < 0.5 * n * (n - 1) / 2 * batch
    ii, jj, bb = pairs.index[2:]
    assert bool((ii < jj).all()) and bool(active[ii, bb].all() & active[jj, bb].all())
    key = (ii * n + jj) * batch + bb
    assert bool((key[1:] > key[:-1]).all())  # ordered by (i, j, b), as the filter's own culls


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_mvp_components_on_the_listed_pairs_is_the_culled_result_bit_for_bit(dtype):
    n, batch = 40, 16
    x, y, vx, vy, active, radii = _traffic(n, batch, seed=3, dtype=dtype)
    kw = dict(look_ahead=LOOK_AHEAD, margin=MARGIN, sensing_range=RANGE)
    for act in (active, None):
        ref = mvp_components(x, y, vx, vy, act, radii, **kw)
        assert ref.pair_i.numel() > 20  # conflicts to resolve
        for travel in (0.0, 0.03):
            pairs = candidate_pairs(x, y, act, radii, margin=MARGIN, sensing_range=RANGE, travel=travel)
            res = mvp_components(x, y, vx, vy, act, radii, pairs=pairs, **kw)
            assert res.intent_conflict is None and ref.intent_conflict is None
            for a, b in zip(res[:-1], ref[:-1]):
                assert torch.equal(a, b)


def _loop_and_goals(name: str, dtype, batch: int, segments: int, seed: int = 0):
    scenario = resolve_scenario(name)
    loop = build_closed_loop(scenario, ModelConfig(), dtype=dtype)
    x0 = initial_state(scenario, dtype=dtype).expand(batch, -1, -1).contiguous()
    g = torch.Generator().manual_seed(seed)
    goals = loop.destinations.to(dtype).expand(batch, segments, -1, -1).transpose(1, 2).clone()
    goals[..., :2] += 0.15 * torch.randn(goals[..., :2].shape, generator=g, dtype=torch.float64).to(dtype)
    return loop, x0, goals


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_rollout_with_listed_pairs_flies_the_per_call_culls_bit_for_bit(dtype, monkeypatch):
    loop, x0, goals = _loop_and_goals("traffic-30-s5001", dtype, batch=8, segments=6)
    listed = []
    real = MVPFilter.for_substeps
    monkeypatch.setattr(MVPFilter, "for_substeps", lambda self, *a: listed.append(real(self, *a)) or listed[-1])
    fast = rollout(loop, x0, goals, 6, 30)
    assert len(listed) == 6 * 3 and all(f.pairs is not None for f in listed)
    monkeypatch.setattr(MVPFilter, "for_substeps", None)  # the filter culls on every call
    slow = rollout(loop, x0, goals, 6, 30)
    plain = rollout(build_closed_loop(resolve_scenario("traffic-30-s5001"), ModelConfig(law="dnf-saturated"),
                                      dtype=dtype), x0, goals, 6, 30)
    assert not torch.equal(fast.states, plain.states)  # the backup acted
    assert torch.equal(fast.states, slow.states) and torch.equal(fast.inputs, slow.inputs)
    assert torch.equal(fast.active, slow.active)


def test_the_plan_step_is_the_same_with_listed_pairs(monkeypatch):
    scenario = resolve_scenario("traffic-20-s5001")
    plans = []
    for listing in (True, False):
        if not listing:
            monkeypatch.setattr(MVPFilter, "for_substeps", None)
        plan, info = MPCPlanner(MPCConfig()).plan(scenario)
        plans.append((plan, info))
    (a, ia), (b, ib) = plans
    assert torch.equal(a.z, b.z) and torch.equal(a.predicted.states, b.predicted.states)
    assert ia.best_index == ib.best_index and ia.cost_history == ib.cost_history
    assert ia.feasible_count == ib.feasible_count
