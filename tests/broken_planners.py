"""Broken planners, for tests that must tell planning from no planning (issue 35).

A test of the planner should fail when the planner does not plan. Each breakage below replaces one
piece of it, through pytest's ``monkeypatch`` (undone after the test):

- ``direct-plan``: :meth:`MPCPlanner.plan` returns the nominal plan (every goal at mid range,
  straight at the destination: the first step's warm start) at every step, whatever the search
  found. The aircraft fly it with the speed hold when it is conflict-free and, when it is not, as a
  fallback step in the plain field, so what is left is the navigation field's own avoidance:
  roughly ``nftorch.simulate`` with intermediate goals on the direct route.
- ``anchors-only``: the local proposal draws nothing new, only copies of its anchors (the warm
  start and the direct plans): the planner picks among the direct plans' speeds.
- ``random-chain``: :func:`nftorch.sampler.annealing_sampler` runs the chain but returns a random
  candidate as its best.

Use the fixtures ``direct_planner``, ``anchors_only``, ``random_chain`` in a test that shows an
encounter is discriminating (the broken planner fails it). The fixture ``breakable`` installs the
breakage named by the environment variable ``NFTORCH_BREAK`` (none when unset): a test that uses
it can be seen failing on a broken planner without editing it::

    NFTORCH_BREAK=direct-plan python -m pytest tests/test_reliability.py -k thirty
"""

from __future__ import annotations

import os
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

import nftorch.sampler
from nftorch import MPCPlanner
from nftorch.planner import select_candidate
from nftorch.proposals import LocalProposal
from nftorch.simulation import initial_state
from nftorch.units import state_to_internal

#: the nominal plan's goal parameters: mid range, on the bearing to the destination
NOMINAL_Z = 0.5


def nominal_z(like: torch.Tensor) -> torch.Tensor:
    """The nominal plan shaped as ``like`` (``(..., A, N, 2)``)."""
    return torch.full_like(like, NOMINAL_Z)


def break_plan_step(monkeypatch, module=None) -> None:
    """``MPCPlanner.plan`` returns the nominal plan, with its own predicted trajectory and cost."""
    original = MPCPlanner.plan

    def plan(self, scenario, state=None, active=None, previous=None, *, internal=False, **kw):
        planned, info = original(self, scenario, state, active, previous, internal=internal, **kw)
        if state is None:
            x = initial_state(scenario, torch.float64)[0]
        elif internal:
            x = state
        else:
            x = state_to_internal(torch.as_tensor(state, dtype=torch.float64), scenario.workspace_radius_nm)
        z = nominal_z(planned.z)
        traj, ev = self.evaluate(scenario, x, z.unsqueeze(0), active)
        chosen, clear = select_candidate(traj, 0), bool(ev.feasible[0])
        planned = replace(planned, z=z, goals_nm=chosen.goals_nm[0],
                          goal_headings_deg=torch.rad2deg(chosen.goals[0, :, :, 2]), predicted=chosen)
        cost = float(ev.value[0])
        info = replace(info, best_cost=cost, sampled_cost=cost, fallback=not clear, speed_hold=clear,
                       plain_field=not clear, refined=False)
        return planned, info

    monkeypatch.setattr(MPCPlanner, "plan", plan)


def break_proposal(monkeypatch, module=None) -> None:
    """The local proposal's draws are copies of its anchors, in turn."""

    def sample(self, context, n, generator):
        anchors = context.anchors.to(context.state.dtype)
        z = anchors[torch.arange(n) % anchors.shape[0]]
        return z, torch.zeros(n, dtype=z.dtype)

    monkeypatch.setattr(LocalProposal, "sample", sample)


def random_best_sampler(real):
    """``annealing_sampler`` with a seeded random candidate as the chain's best."""
    rng = np.random.default_rng(35)

    def sampler(costs, log_g, generator, *args, **kw):
        chain = real(costs, log_g, generator, *args, **kw)
        return chain._replace(best=int(rng.integers(len(chain.states))))

    return sampler


def break_chain(monkeypatch, module=None) -> None:
    """``annealing_sampler`` returns a random best, wherever it was imported (the planner, ``module``)."""
    real = nftorch.sampler.annealing_sampler
    broken = random_best_sampler(real)
    holders = [m for name, m in list(sys.modules.items()) if name.startswith("nftorch") and m is not None]
    for holder in holders + ([module] if module is not None else []):
        if getattr(holder, "annealing_sampler", None) is real:
            monkeypatch.setattr(holder, "annealing_sampler", broken)


BREAKAGES = {"direct-plan": break_plan_step, "anchors-only": break_proposal, "random-chain": break_chain}


@pytest.fixture
def direct_planner(monkeypatch):
    break_plan_step(monkeypatch)


@pytest.fixture
def anchors_only(monkeypatch):
    break_proposal(monkeypatch)


@pytest.fixture
def random_chain(monkeypatch, request):
    break_chain(monkeypatch, request.module)


@pytest.fixture
def breakable(monkeypatch, request):
    """The breakage named by ``NFTORCH_BREAK`` (one of :data:`BREAKAGES`), or none when it is unset."""
    name = os.environ.get("NFTORCH_BREAK")
    if name:
        if name not in BREAKAGES:
            raise KeyError(f"NFTORCH_BREAK={name!r}: known {sorted(BREAKAGES)}")
        BREAKAGES[name](monkeypatch, request.module)
