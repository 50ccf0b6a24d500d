"""The independence Metropolis-Hastings chain of Table 2 against known targets."""

import math

import numpy as np
import pytest
import torch

from broken_planners import breakable  # noqa: F401  (a fixture)
from nftorch.errors import ConfigError
from nftorch.sampler import AnnealingSchedule, annealing_sampler, log_cost_ratio

N_BINS = 20


def _cost(z):
    return 1.0 + 4.0 * z**2


def _target_hist(j, support_max=1.0):
    """Binned pi(z) ~ C(z)^-J on [0, 1] (zero beyond support_max), by fine quadrature."""
    z = (np.arange(200_000) + 0.5) / 200_000
    w = _cost(z) ** -j * (z < support_max)
    hist = np.bincount(np.minimum((z * N_BINS).astype(int), N_BINS - 1), weights=w, minlength=N_BINS)
    return hist / hist.sum()


def _chain_hist(z, chain):
    states = z[chain.states[1000:]]  # drop burn-in
    hist = np.bincount(np.minimum((states * N_BINS).astype(int), N_BINS - 1), minlength=N_BINS)
    return hist / hist.sum()


def _draws(kind, n, seed):
    gen = np.random.default_rng(seed)
    u = gen.random(n)
    if kind == "uniform":
        return u, np.zeros(n)
    z = 1.0 - np.sqrt(u)  # density g(z) = 2 (1 - z) on [0, 1]: Beta(1, 2)
    return z, np.log(2 * (1.0 - z))


@pytest.mark.parametrize("kind", ["uniform", "beta12"])
@pytest.mark.parametrize("j", [1.0, 3.0])
def test_chain_samples_the_target_pi_proportional_to_cost_power_minus_j(kind, j):
    z, log_g = _draws(kind, 120_000, seed=1)
    chain = annealing_sampler(_cost(z), log_g, torch.Generator().manual_seed(0), AnnealingSchedule("constant", j, j))
    tv = 0.5 * np.abs(_chain_hist(z, chain) - _target_hist(j)).sum()
    assert tv < 0.02, tv


def test_printed_ratio_is_biased_for_a_non_uniform_proposal():
    """Table 2 as printed inverts g's ratio: it then targets pi * g^2, not pi (fine for uniform g)."""
    z, log_g = _draws("beta12", 120_000, seed=2)
    gen = torch.Generator().manual_seed(0)
    printed = annealing_sampler(_cost(z), log_g, gen, acceptance="printed")
    tv = 0.5 * np.abs(_chain_hist(z, printed) - _target_hist(1.0)).sum()
    assert tv > 0.1, tv
    zu, lu = _draws("uniform", 50_000, seed=3)
    a = annealing_sampler(_cost(zu), lu, torch.Generator().manual_seed(5), acceptance="printed")
    b = annealing_sampler(_cost(zu), lu, torch.Generator().manual_seed(5), acceptance="correct")
    assert np.array_equal(a.states, b.states)


def test_infinite_costs_are_never_entered_and_are_left():
    z, log_g = _draws("uniform", 60_000, seed=4)
    cost = np.where(z > 0.7, np.inf, _cost(z))
    cost[0] = np.inf  # the chain starts infeasible
    chain = annealing_sampler(cost, log_g, torch.Generator().manual_seed(1))
    first_finite = int(np.argmax(np.isfinite(cost)))
    assert not np.isfinite(cost[chain.states[:first_finite]]).any()
    # left: the first finite proposal is always accepted ...
    assert chain.states[first_finite] == first_finite and chain.accepted[first_finite]
    # ... and never entered again: no infinite proposal is accepted from a finite state
    assert np.isfinite(cost[chain.states[first_finite:]]).all()
    assert not chain.accepted[first_finite:][~np.isfinite(cost[first_finite:])].any()
    tv = 0.5 * np.abs(_chain_hist(z, chain) - _target_hist(1.0, support_max=0.7)).sum()
    assert tv < 0.03, tv


@pytest.mark.usefixtures("breakable")
def test_all_infinite_costs_do_not_crash_and_move_by_the_proposal_ratio():
    costs = np.full(100, np.inf)
    chain = annealing_sampler(costs, np.zeros(100), torch.Generator().manual_seed(0))
    # inf / inf counts as a cost ratio of 1, and so is a uniform g's: every proposal is accepted
    assert chain.acceptance_rate == 1.0 and np.array_equal(chain.states, np.arange(100))
    # every state ties: the "first" rule keeps the earliest (the warm start), "paper" the latest
    assert chain.best == 0
    paper = annealing_sampler(costs, np.zeros(100), torch.Generator().manual_seed(0), best="paper")
    assert paper.best == 99
    # with a non-uniform g the chain moves by g's ratio alone, as it does over equal finite costs
    log_g = np.log(np.random.default_rng(1).uniform(0.1, 2.0, 100))
    moved = annealing_sampler(costs, log_g, torch.Generator().manual_seed(4))
    equal = annealing_sampler(np.ones(100), log_g, torch.Generator().manual_seed(4))
    assert np.array_equal(moved.states, equal.states) and 0.3 < moved.acceptance_rate < 0.95
    assert moved.best == 0
    # finite costs among them: the first is always entered, a lower one too (80 only with
    # probability 2 / 2.5), and the best is the lowest finite cost the chain visited
    costs[[30, 60, 80]] = [3.0, 2.0, 2.5]
    mixed = annealing_sampler(costs, np.zeros(100), torch.Generator().manual_seed(0))
    visited = np.unique(mixed.states)
    finite = visited[np.isfinite(costs[visited])]
    assert {30, 60} <= set(finite.tolist()) and mixed.best == finite[np.argmin(costs[finite])] == 60


def test_best_state_is_the_lowest_cost_chain_state():
    gen = np.random.default_rng(7)
    costs = gen.random(500) + 0.1
    chain = annealing_sampler(costs, np.zeros(500), torch.Generator().manual_seed(3))
    assert costs[chain.best] == costs[chain.states].min()
    # with a uniform g a better proposal is always accepted, so the best chain state is the best proposal
    assert chain.best == int(np.argmin(costs))


def test_paper_rule_takes_the_latest_lowest_state_after_step_0():
    """Table 2's ``min{C_1, .., C_maxsteps}``, latest on ties (issue 15): with the feasibility cost (12)
    every feasible candidate ties, and the "first" rule always returns the warm start (state 0)."""
    costs = np.array([1.0, 100.0, 1.0, 1.0, 100.0, 1.0, 100.0, 100.0])
    first = annealing_sampler(costs, np.zeros(8), torch.Generator().manual_seed(0))
    paper = annealing_sampler(costs, np.zeros(8), torch.Generator().manual_seed(0), best="paper")
    assert np.array_equal(first.states, paper.states)  # the rule changes the pick, not the chain
    assert first.best == 0
    # from a feasible state an infeasible proposal is accepted with probability 1/100 only, a feasible
    # one always: the latest feasible state is candidate 5 unless a 1/100 draw moved the chain off it
    assert costs[paper.states[-1]] == 1.0 and paper.best == paper.states[-1] == 5
    # state 0 is out of the range: a chain that never leaves it still returns it (states 1.. are 0)
    stay = annealing_sampler(np.array([1.0, np.inf, np.inf]), np.zeros(3), torch.Generator().manual_seed(0),
                             best="paper")
    assert stay.best == 0
    # a lower cost still wins over later ties, the latest of the lowest is taken (a better or equal
    # proposal is always accepted, so the chain visits 1, 2, 3 and then 3 or 4)
    costs = np.array([3.0, 2.0, 1.0, 1.0, 2.5])
    assert annealing_sampler(costs, np.zeros(5), torch.Generator().manual_seed(2), best="paper").best == 3
    assert annealing_sampler(costs, np.zeros(5), torch.Generator().manual_seed(2)).best == 2
    with pytest.raises(ConfigError, match="best must be"):
        annealing_sampler(costs, np.zeros(8), torch.Generator(), best="last")


def test_log_cost_ratio_conventions():
    assert log_cost_ratio(math.inf, math.inf) == 0.0
    assert log_cost_ratio(0.0, 0.0) == 0.0
    assert log_cost_ratio(1.0, math.inf) == -math.inf
    assert log_cost_ratio(math.inf, 1.0) == math.inf
    assert log_cost_ratio(0.0, 1.0) == -math.inf
    assert log_cost_ratio(1.0, 0.0) == math.inf
    assert log_cost_ratio(2.0, 1.0) == pytest.approx(math.log(2.0))


def test_annealing_schedules():
    assert np.allclose(AnnealingSchedule().exponents(4), 1.0)
    assert np.allclose(AnnealingSchedule("linear", 1.0, 4.0).exponents(4), [1, 2, 3, 4])
    assert np.allclose(AnnealingSchedule("geometric", 1.0, 8.0).exponents(4), [1, 2, 4, 8])
    with pytest.raises(ConfigError, match="annealing kind"):
        AnnealingSchedule("cubic")
    with pytest.raises(ConfigError, match="j_end"):
        AnnealingSchedule("linear", 1.0, -1.0)


def test_increasing_j_concentrates_the_chain_on_low_costs():
    z, log_g = _draws("uniform", 20_000, seed=5)
    flat = annealing_sampler(_cost(z), log_g, torch.Generator().manual_seed(0))
    hot = annealing_sampler(_cost(z), log_g, torch.Generator().manual_seed(0), AnnealingSchedule("linear", 1.0, 50.0))
    assert _cost(z[hot.states[-5000:]]).mean() < _cost(z[flat.states[-5000:]]).mean()


def test_bad_inputs_are_refused():
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ConfigError, match="acceptance"):
        annealing_sampler(np.ones(3), np.zeros(3), gen, acceptance="nope")
    with pytest.raises(ConfigError, match="NaN"):
        annealing_sampler(np.array([1.0, np.nan]), np.zeros(2), gen)
    with pytest.raises(ConfigError, match="equal-length"):
        annealing_sampler(np.ones(3), np.zeros(2), gen)
