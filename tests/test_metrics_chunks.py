"""compute_metrics' separation in chunks of samples (a day of traffic): the dense minimum's values."""

from __future__ import annotations

import math

import pytest
import torch

from nftorch import metrics
from nftorch.physics.geometry import masked_pairwise_distances


def dense(pos, flying):
    d = masked_pairwise_distances(pos[..., 0], pos[..., 1], flying)  # (A, A, K)
    return d.min(-1)


def traffic(n=9, k=700, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(n, k, 2, generator=g, dtype=torch.float64).cumsum(1) * 0.7
    enter = torch.randint(0, k // 2, (n,), generator=g)
    leave = enter + torch.randint(20, k, (n,), generator=g)
    t = torch.arange(k)
    flying = (t >= enter[:, None]) & (t < leave[:, None])
    flying[n - 1] = False  # one never flies
    return pos, flying


@pytest.mark.parametrize("per_chunk", [1 << 22, 50, 7])
def test_closest_approaches_are_the_dense_minimum_and_its_first_sample(monkeypatch, per_chunk) -> None:
    monkeypatch.setattr(metrics, "PAIR_SAMPLES_PER_CHUNK", per_chunk)  # 7: one sample a chunk
    monkeypatch.setattr(metrics, "SAMPLES_PER_CHUNK", 64)
    pos, flying = traffic()
    pos[0, 100:400] = pos[1, 100:400] + torch.tensor([3.0, 4.0], dtype=torch.float64)  # a tie at 5 over 300 samples
    flying[0, 100:400] = flying[1, 100:400] = True
    best, when = metrics.closest_approaches(pos, flying)
    want, want_k = dense(pos, flying)
    assert torch.equal(best, want)
    finite = torch.isfinite(want)
    assert torch.equal(when[finite], want_k[finite])
    assert not bool(torch.isfinite(best[-1]).any())  # the aircraft that never flies


def test_metrics_of_a_long_trajectory_stay_within_bounded_memory(monkeypatch) -> None:
    # the dense (A, A, K) tensor of this trajectory would be 400 x 400 x 3000 x 8 bytes = 3.8 GB; the
    # chunks hold at most PAIR_SAMPLES_PER_CHUNK pair-samples of the aircraft flying in them
    seen = []
    real = metrics.masked_pairwise_distances

    def spy(x, y, active, **kw):
        seen.append(x.shape[0] ** 2 * x.shape[1])
        return real(x, y, active, **kw)

    monkeypatch.setattr(metrics, "masked_pairwise_distances", spy)
    n, k = 400, 3000
    t = torch.arange(k)
    enter = torch.arange(n) * (k // n)
    flying = (t >= enter[:, None]) & (t < enter[:, None] + 60)  # ~8 in the air at once
    pos = torch.zeros(n, k, 2, dtype=torch.float64)
    pos[..., 0] = torch.arange(n, dtype=torch.float64)[:, None] * 10.0
    best, _ = metrics.closest_approaches(pos, flying)
    assert max(seen) <= metrics.PAIR_SAMPLES_PER_CHUNK and sum(seen) < n * n * k / 50
    assert float(best.min()) == pytest.approx(10.0) and math.isinf(float(best[0, 399]))
