"""The step's candidate accumulator (nftorch.planner.step.Candidates) keeps each round's part and
joins the z, the costs and the rollouts each on its own use: what it returns is the concatenation of
the rounds, bit for bit, after every add; ranking between rounds joins the costs, not the rollouts."""

from __future__ import annotations

import torch

import nftorch.planner.step as step_module
from nftorch.costs import CostEval
from nftorch.planner.step import Candidates
from nftorch.rollout import Trajectory


def _round(n: int, k_wind: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    a, steps, segments = 3, 6, 2
    z = torch.rand(n, a, segments, 2, generator=g)
    log_g = torch.randn(n, generator=g)
    rows = n * k_wind
    traj = Trajectory(torch.randn(rows, a, steps + 1, 4, generator=g), torch.randn(rows, a, steps, 2, generator=g),
                      torch.rand(rows, a, steps + 1, generator=g) > 0.2, torch.randn(rows, a, segments, 3, generator=g),
                      0.1, 3, 300.0)
    value = torch.randn(n, generator=g)
    ev = CostEval(value, value > 0, torch.rand(n, generator=g))
    return z, log_g, traj, ev


def test_the_candidates_are_the_rounds_joined_after_every_add(monkeypatch):
    joins = []
    real = step_module._cat_trajectories
    monkeypatch.setattr(step_module, "_cat_trajectories", lambda parts: joins.append(len(parts)) or real(parts))
    k_wind = 2
    cands, rounds = Candidates(k_wind), []
    for r, n in enumerate((4, 3, 5)):
        rounds.append(_round(n, k_wind, seed=r))
        cands.add(*rounds[-1])
        want_z = torch.cat([p[0] for p in rounds])
        want_ev = CostEval(*(torch.cat(t) for t in zip(*(p[3] for p in rounds))))
        assert len(cands) == want_z.shape[0]
        assert torch.equal(cands.z, want_z) and torch.equal(cands.log_g, torch.cat([p[1] for p in rounds]))
        assert all(torch.equal(a, b) for a, b in zip(cands.evaluation, want_ev))
        order = cands.ranking()
        assert sorted(order) == list(range(len(cands)))
    assert joins == []  # ranking and z between rounds never join the rollouts
    traj = cands.trajectory
    assert joins == [3]
    for name in ("states", "inputs", "active", "goals"):
        assert torch.equal(getattr(traj, name), torch.cat([getattr(p[2], name) for p in rounds]))
    assert cands.trajectory is traj and joins == [3]  # joined once
    # a candidate's rows, one per wind realisation, from its round's part
    row = cands.rows(5)  # round 1, its second candidate
    assert torch.equal(row[1].states, rounds[1][2].states[3:4])
    assert cands.rounds == [slice(0, 4), slice(4, 7), slice(7, 12)]
