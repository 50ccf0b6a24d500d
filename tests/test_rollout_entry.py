"""The public rollout's door: dtypes are refused, not promoted; torch.compile falls back to eager."""

import pytest
import torch

from nftorch.errors import ConfigError
from nftorch.goals import GoalDomain, ParamGoals
from nftorch.rollout import rollout
from nftorch.scenario import paper3
from nftorch.simulation import build_closed_loop, initial_state


def _problem(dtype=torch.float32, batch=2, n_segments=2):
    sc = paper3()
    loop = build_closed_loop(sc, dtype=dtype)
    x0 = initial_state(sc, dtype).expand(batch, -1, -1).clone()
    z = torch.rand(batch, sc.n_aircraft, n_segments, 2, generator=torch.Generator().manual_seed(0), dtype=dtype)
    return loop, x0, z


@pytest.mark.parametrize("what", ["x0", "z", "goals", "goal_fn"])
def test_a_float64_input_to_a_float32_loop_is_refused_by_name(what):
    loop, x0, z = _problem()
    param = ParamGoals(z, loop, GoalDomain())
    goals = param
    if what == "x0":
        x0 = x0.double()
        match = "initial states x0 are torch.float64, but the closed loop is torch.float32"
    elif what == "z":
        goals = ParamGoals(z.double(), loop, GoalDomain())
        match = "goal parameters z are torch.float64, but the closed loop is torch.float32"
    elif what == "goals":
        goals = torch.zeros(2, 3, 2, 3, dtype=torch.float64)
        match = "goals are torch.float64, but the closed loop is torch.float32"
    else:
        def goals(segment, state, active):
            return param(segment, state, active).double()

        match = "goal function returned torch.float64 goals for segment 0, but the closed loop is torch.float32"
    with pytest.raises(ConfigError, match=match):
        rollout(loop, x0, goals, 2, 5)


def test_matching_dtypes_roll_out_in_that_dtype():
    for dtype in (torch.float32, torch.float64):
        loop, x0, z = _problem(dtype)
        traj = rollout(loop, x0, ParamGoals(z, loop, GoalDomain()), 2, 5)
        assert traj.states.dtype == dtype


@pytest.mark.parametrize("where", ["first call", "wrapping"])
def test_compile_failure_falls_back_to_eager_with_one_warning(monkeypatch, where):
    """torch.compile compiles lazily: a failure shows at the first call, which must be inside the fallback."""
    loop, x0, z = _problem(torch.float64)
    goals = ParamGoals(z, loop, GoalDomain())
    eager = rollout(loop, x0, goals, 2, 5)
    calls = []

    def broken_compile(fn, **kwargs):
        if where == "wrapping":
            raise RuntimeError("no compiler")

        def compiled(*args):
            calls.append(1)
            raise RuntimeError("inductor: no C compiler found")

        return compiled

    monkeypatch.setattr(torch, "compile", broken_compile)
    with pytest.warns(RuntimeWarning, match="torch.compile is unavailable here.*rollout runs eagerly") as record:
        traj = rollout(loop, x0, goals, 2, 5, compile=True)
    assert len([w for w in record if issubclass(w.category, RuntimeWarning)]) == 1
    assert len(calls) == (1 if where == "first call" else 0)  # tried once, then eager for every substep
    assert torch.equal(traj.states, eager.states)
