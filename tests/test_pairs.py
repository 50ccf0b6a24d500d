"""Near pairs (nftorch.physics.pairs): the field's pair terms evaluated on the pairs that can be in
reach over a chunk give the trajectory of every pair, where a speed bound makes that exact."""

from __future__ import annotations

import pytest
import torch

import nftorch.rollout as rollout_module
from nftorch import ModelConfig, resolve_scenario
from nftorch.physics.pairs import near_pairs, pair_reach, tanh_one
from nftorch.planner.prediction import Predictor
from nftorch.planner.config import MPCConfig
from nftorch.rollout import rollout
from nftorch.simulation import build_closed_loop, initial_state


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tanh_is_exactly_one_from_the_cutoff_on(dtype):
    x = tanh_one(dtype) + torch.arange(0, 200, dtype=torch.float64) / 10.0
    assert bool((torch.tanh(x.to(dtype)) == 1.0).all())
    assert bool(torch.tanh(torch.tensor([tanh_one(dtype) - 1.0], dtype=dtype)) < 1.0)


def test_near_pairs_lists_the_close_ordered_pairs_in_any_candidate():
    px = torch.tensor([[0.0, 0.0], [0.1, 0.5], [0.9, 0.9]])  # (A=3, B=2)
    py = torch.zeros_like(px)
    offset = torch.arange(9, dtype=torch.float32).view(3, 3, 1)
    pairs = near_pairs(px, py, offset, 0.2)
    assert sorted(zip(pairs.i.tolist(), pairs.j.tolist())) == [(0, 1), (1, 0)]  # close in candidate 0 only
    assert pairs.offset.flatten().tolist() == [1.0, 3.0]


def _rollouts(scenario, model, dtype, segments=4, batch=6, seed=0):
    loop = build_closed_loop(scenario, model, dtype=dtype)
    x0 = initial_state(scenario, dtype=dtype).expand(batch, -1, -1).contiguous()
    g = torch.Generator().manual_seed(seed)
    dest = loop.destinations.to(dtype)
    # goals scattered around the destinations: candidates that differ and converge
    goals = dest.expand(batch, segments, -1, -1).transpose(1, 2).clone()
    goals[..., :2] += 0.15 * torch.randn(goals[..., :2].shape, generator=g, dtype=torch.float64).to(dtype)
    near = rollout(loop, x0, goals, segments, 30, near_pairs=True)
    dense = rollout(loop, x0, goals, segments, 30, near_pairs=False)
    return near, dense


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_near_pair_rollout_flies_the_dense_one(dtype, monkeypatch):
    used = []
    real = rollout_module._near_pairs
    monkeypatch.setattr(rollout_module, "_near_pairs", lambda *a: used.append(real(*a)) or used[-1])
    near, dense = _rollouts(resolve_scenario("traffic-24-s3"), ModelConfig(), dtype)
    assert used and all(p.i.numel() < 24 * 23 for p in used)  # a strict subset of the pairs each chunk
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(near.states, dense.states, rtol=0, atol=tol)
    assert torch.equal(near.active, dense.active)


def test_without_a_speed_bound_every_pair_is_evaluated(monkeypatch):
    used = []
    monkeypatch.setattr(rollout_module, "_near_pairs", lambda *a: used.append(a))
    _rollouts(resolve_scenario("traffic-8-s3"), ModelConfig(speed_envelope="off"), torch.float32, segments=1)
    assert not used


def test_the_pair_reach_grows_with_the_radii_and_the_sensing_range():
    r = torch.tensor([2.5, 2.5]) / 300.0
    base = pair_reach(r, 3.5 / 300.0, torch.float32)
    assert 11.0 / 300.0 < base < 13.0 / 300.0  # about 12 nm
    assert pair_reach(r, 7.0 / 300.0, torch.float32) > base and pair_reach(2 * r, 3.5 / 300.0, torch.float32) > base
