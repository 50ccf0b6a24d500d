"""The resume rule's intent test run inside the resolution's (``mvp_components(..., intent=Intent(...))``):
one gather of the entries' ends and one rule test for both lists. It must be exact: the same flags as
:func:`~nftorch.physics.mvp.intent_conflicts`, the same resolution as without it, and the default
vehicle's rollouts bit for bit as with the two separate calls the filter made before."""

from __future__ import annotations

import pytest
import torch

from nftorch import ModelConfig, resolve_scenario
from nftorch.physics import backup
from nftorch.physics.backup import MVPFilter
from nftorch.physics.control import ControlOutput
from nftorch.physics.mvp import Intent, _consts, _scalars, candidate_pairs, intent_conflicts, mvp_components
from nftorch.rollout import rollout
from nftorch.simulation import build_closed_loop

from test_speed_mvp_pairs import LOOK_AHEAD, MARGIN, RANGE, _loop_and_goals, _traffic


def _intents(vx: torch.Tensor, vy: torch.Tensor, seed: int):
    """Intended velocities: each aircraft's turned by up to 1 rad and scaled by 0.8-1.2."""
    g = torch.Generator().manual_seed(seed)
    turn = (torch.rand(vx.shape, generator=g, dtype=torch.float64) - 0.5).to(vx)
    scale = (0.8 + 0.4 * torch.rand(vx.shape, generator=g, dtype=torch.float64)).to(vx)
    return scale * (vx * turn.cos() - vy * turn.sin()), scale * (vx * turn.sin() + vy * turn.cos())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_fused_intent_test_flags_what_intent_conflicts_flags(dtype):
    n, batch = 40, 16
    x, y, vx, vy, active, radii = _traffic(n, batch, seed=5, dtype=dtype)
    tx, ty = _intents(vx, vy, seed=6)
    changing = torch.rand(n, batch, generator=torch.Generator().manual_seed(7)) > 0.5
    kw = dict(look_ahead=LOOK_AHEAD, margin=MARGIN, sensing_range=RANGE)
    # (flying when the entries were listed, flying now): some aircraft may have arrived since the listing
    for listed, act in ((active, active), (None, None), (None, active)):
        for travel in (0.0, 0.03):
            pairs = candidate_pairs(x, y, listed, radii, margin=MARGIN, sensing_range=RANGE, travel=travel)
            plain = mvp_components(x, y, vx, vy, act, radii, pairs=pairs, **kw)
            for test in (None, changing):
                want = intent_conflicts(x, y, vx, vy, tx, ty, act, pairs, look_ahead=LOOK_AHEAD, sensing_range=RANGE,
                                        changing=test)
                assert 0 < int(want.sum()) < want.numel()
                res = mvp_components(x, y, vx, vy, act, radii, pairs=pairs, intent=Intent(tx, ty, test), **kw)
                assert torch.equal(res.intent_conflict, want)
                for a, b in zip(res[:-1], plain[:-1]):  # the resolution is untouched
                    assert torch.equal(a, b)


@pytest.mark.parametrize("conflict_now", [False, True])
def test_the_intent_flags_survive_a_batch_without_a_conflict(conflict_now):
    """Two aircraft flying side by side 0.15 apart (zone 0.11): no conflict now, but the first one's intent
    (straight at the other) is one. With them 0.10 apart they are in conflict now as well."""
    gap = 0.10 if conflict_now else 0.15
    x = torch.tensor([[0.0], [0.0]], dtype=torch.float64)
    y = torch.tensor([[0.0], [gap]], dtype=torch.float64)
    vx, vy = torch.full_like(x, 0.1), torch.zeros_like(x)
    tx, ty = torch.tensor([[0.0], [0.1]], dtype=torch.float64), torch.tensor([[0.1], [0.0]], dtype=torch.float64)
    radii = torch.tensor([0.05, 0.05], dtype=torch.float64)
    pairs = candidate_pairs(x, y, None, radii, margin=0.01, sensing_range=RANGE, travel=0.0)
    res = mvp_components(x, y, vx, vy, None, radii, look_ahead=LOOK_AHEAD, margin=0.01, sensing_range=RANGE,
                         pairs=pairs, intent=Intent(tx, ty, None))
    assert res.pair_i.numel() == (1 if conflict_now else 0)
    assert res.intent_conflict.tolist() == [[True], [conflict_now]]


def test_an_intent_without_the_candidate_pairs_is_refused():
    x, y, vx, vy, active, radii = _traffic(4, 2, seed=1)
    with pytest.raises(ValueError, match="candidate pairs"):
        mvp_components(x, y, vx, vy, active, radii, look_ahead=LOOK_AHEAD, margin=MARGIN, sensing_range=RANGE,
                       intent=Intent(vx, vy, None))


_FILTER = MVPFilter.__call__  # the filter's own code, for the escape


def _two_calls(self, x, y, theta, u, cos_t, sin_t, active, control):
    """MVPFilter.__call__'s resume rule as it was before the fused test: the resolution, then
    intent_conflicts on the same entries, then the escape (unchanged: the filter's own code from there)."""
    if self.pairs is not None and self.pairs.zone.numel() == 0:
        return control
    g = self.gains
    vx, vy = u * cos_t, u * sin_t
    res = mvp_components(x, y, vx, vy, active, self.radii, look_ahead=self.look_ahead, margin=self.margin,
                         sensing_range=self.sensing_range, pairs=self.pairs)
    pairs = self.pairs if self.pairs is not None else candidate_pairs(
        x, y, active, self.radii, margin=self.margin, sensing_range=self.sensing_range, travel=0.0)
    speed = control.forcing / control.damping
    turn = control.omega / g.k_theta
    tol = _scalars(x, backup.RESUME_TOLERANCE)[0]
    changing = (turn.abs() > tol) | ((speed - u).abs() > tol * u)
    heading = theta + turn
    hold = intent_conflicts(x, y, vx, vy, speed * torch.cos(heading), speed * torch.sin(heading), active, pairs,
                            look_ahead=self.look_ahead, sensing_range=self.sensing_range, changing=changing)
    hold &= ~res.conflict
    control = ControlOutput(torch.where(hold, control.damping * u, control.forcing), control.damping,
                            torch.where(hold, _consts(x).zero, control.omega))
    plain = MVPFilter(self.gains, self.radii, self.look_ahead, self.margin, self.sensing_range, self.speed_range,
                      self.speed_reach, self.cancel_ratio, self.pairs, resume_when_clear=False)
    return _FILTER(plain, x, y, theta, u, cos_t, sin_t, active, control)  # the escape on the held commands


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("listing", [True, False])
def test_the_default_vehicle_flies_the_two_call_filter_bit_for_bit(dtype, listing, monkeypatch):
    assert ModelConfig().law == "dnf-mvp-resume"
    loop, x0, goals = _loop_and_goals("traffic-30-s5001", dtype, batch=8, segments=6)
    if not listing:  # the filter culls on every call, and lists the intent test's entries itself
        monkeypatch.setattr(MVPFilter, "for_substeps", None)
    fused = rollout(loop, x0, goals, 6, 30)
    monkeypatch.setattr(MVPFilter, "__call__", _two_calls)
    separate = rollout(loop, x0, goals, 6, 30)
    monkeypatch.undo()
    unheld = rollout(build_closed_loop(resolve_scenario("traffic-30-s5001"), ModelConfig(law="dnf-mvp"), dtype=dtype),
                     x0, goals, 6, 30)
    assert not torch.equal(fused.states, unheld.states)  # the resume rule acted
    assert torch.equal(fused.states, separate.states) and torch.equal(fused.inputs, separate.inputs)
    assert torch.equal(fused.active, separate.active)
