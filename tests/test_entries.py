"""Aircraft that enter over time (issue 36): the schema (``enter_min``, ``cooperative``), the plant and
the rollout's entry masks, what the ground knows, and the metrics between entry and arrival."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import pytest

from cli_helpers import one_error_line
from nftorch import cli
from nftorch.errors import ScenarioError
from nftorch.scenario import Aircraft, Scenario, load_scenario, resolve_scenario


def _digest(scenario: Scenario) -> str:
    return hashlib.sha256(json.dumps(scenario.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def _late(scenario: Scenario, **entries: float) -> Scenario:
    """``scenario`` with the named aircraft entering at the given minutes."""
    acs = tuple(dataclasses.replace(a, enter_min=entries.get(a.id, a.enter_min)) for a in scenario.aircraft)
    return dataclasses.replace(scenario, aircraft=acs)


# --------------------------------------------------------------------------- schema
def test_closed_encounters_are_written_and_digested_as_before() -> None:
    # the digests of Scenario.to_dict at 811eb3a, before enter_min and cooperative existed
    before = {"paper3": "ea88989f955d2586", "paper6": "115ce60bf06bc494", "ring-8": "96ba0a215ffe8ad8",
              "traffic-10-s1": "5ee2b827e0381f7c", "random-6-s3": "92e23d3d467cea98"}
    for name, digest in before.items():
        s = resolve_scenario(name)
        assert all(a.enter_min == 0.0 and a.cooperative is True for a in s.aircraft)
        assert not s.has_entries and s.last_entry_min == 0.0
        assert _digest(s) == digest, name


def test_entries_and_cooperative_round_trip(tmp_path) -> None:
    s = resolve_scenario("paper3")
    acs = list(s.aircraft)
    acs[1] = dataclasses.replace(acs[1], enter_min=12.5)
    acs[2] = dataclasses.replace(acs[2], cooperative=False)
    s = dataclasses.replace(s, aircraft=tuple(acs))
    d = s.to_dict()
    assert d["aircraft"][1]["enter_min"] == 12.5 and "cooperative" not in d["aircraft"][1]
    assert d["aircraft"][2]["cooperative"] is False and "enter_min" not in d["aircraft"][2]
    assert "enter_min" not in d["aircraft"][0] and "cooperative" not in d["aircraft"][0]
    assert Scenario.from_dict(d) == s
    back = load_scenario(s.save(tmp_path / "s.json"))
    assert back == s and back.has_entries and back.last_entry_min == 12.5
    assert back.entry_times_min().tolist() == [0.0, 12.5, 0.0]
    assert back.cooperative_mask().tolist() == [True, True, False]


@pytest.mark.parametrize("value, words", [
    (-1.0, "enter_min must be >= 0"), (float("nan"), "enter_min must be finite"),
    ("10", "enter_min must be a number"), (True, "enter_min must be a number"),
    (None, "enter_min must be a number"), (float("inf"), "enter_min must be finite"),
])
def test_a_bad_entry_time_is_refused(value, words) -> None:
    d = resolve_scenario("paper3").to_dict()
    d["aircraft"][1]["enter_min"] = value
    with pytest.raises(ScenarioError, match=f"aircraft 'AC2': {words}"):
        Scenario.from_dict(d)


@pytest.mark.parametrize("value", [1, 0, "true", None, 1.0])
def test_a_cooperative_that_is_not_a_boolean_is_refused(value) -> None:
    d = resolve_scenario("paper3").to_dict()
    d["aircraft"][0]["cooperative"] = value
    with pytest.raises(ScenarioError, match="aircraft 'AC1': cooperative must be a boolean"):
        Scenario.from_dict(d)


def test_start_overlap_is_checked_only_between_aircraft_entering_together() -> None:
    d = resolve_scenario("paper3").to_dict()
    d["aircraft"][1].update(x_nm=d["aircraft"][0]["x_nm"] + 1.0, y_nm=d["aircraft"][0]["y_nm"])
    with pytest.raises(ScenarioError, match="protected zones overlap at the start"):
        Scenario.from_dict(d)
    d["aircraft"][1]["enter_min"] = 20.0  # the same start 20 min later: the first is long gone
    assert Scenario.from_dict(d).aircraft[1].enter_min == 20.0
    d["aircraft"][0]["enter_min"] = 20.0
    with pytest.raises(ScenarioError, match="protected zones overlap at the start"):
        Scenario.from_dict(d)


def test_an_entry_at_or_after_the_end_is_refused() -> None:
    s = _late(resolve_scenario("paper3"), AC2=30.0)
    s.check_entries_before(30.5)
    with pytest.raises(ScenarioError, match="aircraft 'AC2': enter_min 30 min is not before the end of the run"):
        s.check_entries_before(30.0)


def test_cli_bad_entry_is_one_error_line(tmp_path, capsys) -> None:
    d = resolve_scenario("paper3").to_dict()
    d["aircraft"][2]["enter_min"] = -3
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    assert cli.main(["simulate", "--scenario", str(path), "--out", str(tmp_path / "o")]) == 2
    one_error_line(capsys.readouterr().err, "bad.json", "AC3", "enter_min must be >= 0")
    d["aircraft"][2]["enter_min"] = 0
    d["aircraft"][2]["cooperative"] = "no"
    path.write_text(json.dumps(d))
    assert cli.main(["simulate", "--scenario", str(path), "--out", str(tmp_path / "o")]) == 2
    one_error_line(capsys.readouterr().err, "bad.json", "AC3", "cooperative must be a boolean")
    d["aircraft"][2]["cooperative"] = True
    d["aircraft"][2]["enter_min"] = 10.0  # after the run's end
    path.write_text(json.dumps(d))
    assert cli.main(["simulate", "--scenario", str(path), "--out", str(tmp_path / "o"), "--minutes", "5"]) == 2
    one_error_line(capsys.readouterr().err, "AC3", "enter_min 10 min is not before the end of the simulation")
    assert cli.main(["run", "--scenario", str(path), "--out", str(tmp_path / "o"), "--max-minutes", "6"]) == 2
    one_error_line(capsys.readouterr().err, "AC3", "not before the end of the run (max_minutes) at 6 min")


def test_aircraft_defaults() -> None:
    a = Aircraft("X", 0.0, 0.0, 0.0, 450.0, 10.0, 0.0, 0.0)
    assert a.enter_min == 0.0 and a.cooperative is True
    assert Aircraft("X", 0.0, 0.0, 0.0, 450.0, 10.0, 0.0, 0.0, enter_min=-0.0).enter_min == 0.0


# --------------------------------------------------------------------------- the plant: entries as masks
import math  # noqa: E402

import torch  # noqa: E402

from nftorch import MPCPlanner, simulate  # noqa: E402
from nftorch.planner.prediction import Announced  # noqa: E402
from nftorch.planner.runner import run_closed_loop  # noqa: E402
from nftorch.rollout import rollout  # noqa: E402
from nftorch.physics import adjoint  # noqa: E402
from nftorch.simulation import ModelConfig, build_closed_loop, initial_state  # noqa: E402


def _crossing(enter: float = 30.0) -> Scenario:
    """A flies east along y = 0 (C far away). B and D enter at ``enter`` min: B 6 nm off A's route
    where A passed at about 20 min, heading north; D at (0, 200) nm heading south, across A's route at
    the origin, where A is at about 27 min (D flying from t = 0 would meet A there)."""
    a = Aircraft("A", -200.0, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0)
    b = Aircraft("B", -50.0, 6.0, 90.0, 450.0, -50.0, 200.0, 90.0, enter_min=enter)
    c = Aircraft("C", 150.0, -150.0, 135.0, 450.0, -150.0, 150.0, 135.0)
    d = Aircraft("D", 0.0, 200.0, 270.0, 450.0, 0.0, -200.0, 270.0, enter_min=enter)
    return Scenario("crossing", 300.0, (a, b, c, d))


def _without(scenario: Scenario, ac_id: str) -> Scenario:
    return dataclasses.replace(scenario, aircraft=tuple(a for a in scenario.aircraft if a.id != ac_id))


def test_an_aircraft_is_not_in_the_air_before_its_entry() -> None:
    s = _crossing()
    r, alone = simulate(s, minutes=40), simulate(_without(_without(s, "B"), "D"), minutes=40)
    near = simulate(_crossing(0.0), minutes=40)  # B and D from the start: D turns A
    k = 300  # B enters at sample 300 (30 min)
    act = r.trajectory.active[0]
    assert not act[1, :k].any() and act[1, k:].all()
    assert (r.trajectory.states[0, 1, :k + 1] == r.trajectory.states[0, 1, 0]).all()  # frozen until it enters
    assert (r.trajectory.inputs[0, 1, :k] == 0).all()
    assert r.trajectory.states[0, 1, k + 10, 1] > r.trajectory.states[0, 1, k, 1]  # then it flies north
    # before B's entry, A and C fly exactly as if B did not exist (not sensed by the field nor the backup)
    assert torch.equal(r.trajectory.states[0, [0, 2], :k + 1], alone.trajectory.states[0, :, :k + 1])
    assert not r.trajectory.active[0, 3, :k].any() and r.trajectory.active[0, 3, k]
    assert (near.trajectory.states[0, 0, :k, 1] - alone.trajectory.states[0, 0, :k, 1]).abs().max() > 0.01


def test_an_aircraft_arrives_and_leaves_after_entering() -> None:
    s = Scenario("short", 300.0, (Aircraft("A", 0.0, 0.0, 0.0, 450.0, 60.0, 0.0, 0.0, enter_min=10.0),
                                  Aircraft("B", 0.0, 100.0, 180.0, 450.0, 0.0, -100.0, 180.0)))
    r = simulate(s, minutes=60)
    act = r.trajectory.active[0, 0]
    first, last = int(act.nonzero()[0]), int(act.nonzero()[-1])
    assert first == 100 and 100 + 70 < last < 100 + 90  # ~58 nm at 450 kt: about 8 min
    assert not act[last + 1:].any() and bool((r.trajectory.states[0, 0, last + 1:] ==
                                              r.trajectory.states[0, 0, last + 1]).all())


def test_a_simulation_waits_for_late_entries() -> None:
    s = _late(resolve_scenario("paper3"), AC1=70.0, AC2=70.0, AC3=70.0)
    r = simulate(s, minutes=200)
    assert not r.trajectory.active[0, :, :700].any() and r.trajectory.active[0, :, 700].all()
    with pytest.raises(ScenarioError, match="not before the end of the simulation"):
        simulate(s, minutes=70)


def test_rollout_entry_path_is_the_closed_path_when_no_one_enters_inside() -> None:
    s = resolve_scenario("traffic-10-s1")
    loop = build_closed_loop(s)
    x0 = initial_state(s).expand(3, -1, -1).contiguous()
    goals = loop.destinations[None, :, None, :].expand(3, -1, 2, -1)
    plain = rollout(loop, x0, goals, 2, 30)
    # an aircraft entering after the horizon (K = 60) is an aircraft not flying, through the entry path
    beyond = rollout(loop, x0, goals, 2, 30, entry_step=torch.tensor([0, 0, 61] + [0] * 7))
    absent = torch.ones(3, 10, dtype=torch.bool)
    absent[:, 2] = False
    masked = rollout(loop, x0, goals, 2, 30, absent)
    for t in ("states", "inputs", "active"):
        assert torch.equal(getattr(masked, t), getattr(beyond, t)), t
    assert not beyond.active[:, 2].any()
    with_none = rollout(loop, x0, goals, 2, 30, entry_step=torch.zeros(10, dtype=torch.long))
    assert torch.equal(plain.states, with_none.states) and torch.equal(plain.active, with_none.active)
    with pytest.raises(Exception, match="entry_step must be an integer"):
        rollout(loop, x0, goals, 2, 30, entry_step=torch.zeros(10))


def test_rollout_entry_per_candidate_and_backward() -> None:
    s = _crossing(3.0)
    loop = build_closed_loop(s, ModelConfig.paper())  # a vehicle with the hand-written backward
    assert adjoint.supported(loop) is None
    x0 = initial_state(s).expand(2, -1, -1).contiguous().requires_grad_(True)
    goals = loop.destinations[None, :, None, :].expand(2, -1, 1, -1)
    entry = torch.tensor([[0, 30, 0, 0], [0, 10, 0, 0]])  # (B, A): B enters at 3 min in one candidate, 1 in the other
    traj = rollout(loop, x0, goals, 1, 50, entry_step=entry)
    act = traj.active[:, 1]
    assert int(act[0].nonzero()[0]) == 30 and int(act[1].nonzero()[0]) == 10
    traj.states[..., 0].sum().backward()  # the autograd backward (the manual one has no entries)
    assert torch.isfinite(x0.grad).all()
    with pytest.raises(Exception, match="not available for aircraft entering"):
        rollout(loop, x0, goals, 1, 50, entry_step=entry, backward="manual")


def _digest_run(*tensors: torch.Tensor) -> str:
    m = hashlib.sha256()
    for t in tensors:
        m.update(t.detach().contiguous().cpu().numpy().tobytes())
    return m.hexdigest()[:16]


# digests of runs at 811eb3a, before entries existed (this machine's torch 2.13 CPU build): a closed
# encounter must be flown and planned bit for bit as then. They are of the default vehicle and planner:
# a deliberate change of either changes them too (then recompute them at the commit before the change).
# Recomputed on 2026-12-25 when the bank limit moved to the faster end of a step (physics/dynamics.py), and
# again on 2026-12-25 when the default law became "dnf-mvp-resume" (simulation.ModelConfig.law)
_BEFORE = {"simulate paper3 300": "0326556eaa1ece69", "simulate traffic-10-s1 120": "2966585fe0f3dd3a",
           "mpc paper3 samples=20": "8e29c68940057ce8", "mpc traffic-10-s1 samples=30 15 min": "2a730e09db7d241e",
           "mpc traffic-10-s1 samples=20 6 min": "1187b774fd565d95"}


def test_closed_encounters_simulate_bit_for_bit_as_before() -> None:
    for name, minutes in (("paper3", 300.0), ("traffic-10-s1", 120.0)):
        t = simulate(resolve_scenario(name), minutes=minutes).trajectory
        assert _digest_run(t.states, t.active, t.inputs) == _BEFORE[f"simulate {name} {minutes:g}"], name


def test_a_closed_encounter_is_planned_bit_for_bit_as_before() -> None:
    # the search as it was when the reference was taken (6 rounds, no escalation)
    r = MPCPlanner(samples=20, search_rounds=6, escalate_rounds=0, max_minutes=6.0).run(resolve_scenario("traffic-10-s1"))
    assert _digest_run(r.trajectory.states, r.trajectory.active, r.applied_z) == _BEFORE[
        "mpc traffic-10-s1 samples=20 6 min"]


@pytest.mark.slow
def test_closed_encounters_are_planned_bit_for_bit_as_before_long() -> None:
    for name, kw, key in (("paper3", dict(samples=20), "mpc paper3 samples=20"),
                          ("traffic-10-s1", dict(samples=30, max_minutes=15.0), "mpc traffic-10-s1 samples=30 15 min")):
        r = MPCPlanner(search_rounds=6, escalate_rounds=0, **kw).run(resolve_scenario(name))  # the search of then
        assert _digest_run(r.trajectory.states, r.trajectory.active, r.applied_z) == _BEFORE[key], name


# --------------------------------------------------------------------------- what the ground knows
def _late_crossing() -> Scenario:
    """A flies east along y = 0; D enters at 30 min at (0, 200) nm, heading south across A's route."""
    a = Aircraft("A", -200.0, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0)
    d = Aircraft("D", 0.0, 200.0, 270.0, 450.0, 0.0, -200.0, 270.0, enter_min=30.0)
    return Scenario("late-crossing", 300.0, (a, d))


def _spy_run(scenario: Scenario, announce_min: float | None, max_minutes: float):
    """Run the closed loop, recording what each step was told (``active``) and predicted."""
    planner = MPCPlanner(samples=20, max_minutes=max_minutes)
    seen = []

    def plan(scenario, state, active, previous, **kw):
        out = planner.plan(scenario, state, active, previous, **kw)
        seen.append((active, out[0].predicted.active[0]))
        return out

    run = run_closed_loop(scenario, planner.config, plan, planner.closed_loop(scenario, torch.float64),
                          announce_min=announce_min)
    return run, seen


def test_the_ground_plans_for_an_aircraft_from_its_announcement() -> None:
    s = _late_crossing()
    run, seen = _spy_run(s, None, 33.0)  # announced a horizon ahead: N T = 18 min, from t = 12 min
    assert len(seen) == 11
    for step, (told, predicted) in enumerate(seen[:4]):  # t = 0..9: D not announced, not planned for
        assert isinstance(told, torch.Tensor) and told.tolist() == [True, False], step
        assert not predicted[1].any() and predicted[0].all()
    for step, (told, predicted) in list(enumerate(seen))[4:10]:  # t = 12..27: D enters 180..30 samples on
        assert isinstance(told, Announced) and told.flying.tolist() == [True, False]
        k = 300 - 30 * step
        assert told.entry_step.tolist() == [0, k]
        assert not predicted[1, :k].any() and predicted[1, k:].all(), step
    told, predicted = seen[10]  # t = 30: D in the air
    assert isinstance(told, torch.Tensor) and told.tolist() == [True, True] and predicted[1].all()
    flying = run.trajectory.active[0, 1]
    assert not flying[:300].any() and flying[300:].all()


def test_an_entry_announced_later_is_planned_for_later() -> None:
    run, seen = _spy_run(_late_crossing(), 6.0, 31.0)  # 6 min of notice: from t = 24
    assert [isinstance(told, Announced) for told, _ in seen] == [False] * 8 + [True, True, False]
    with pytest.raises(Exception, match="announce_min must be"):
        _spy_run(_late_crossing(), -1.0, 6.0)


def test_an_aircraft_entering_inside_a_chunk_is_sensed_from_its_entry() -> None:
    # B enters 1.5 min into a 3-min rollout 10 nm ahead of A, head on; four aircraft far away make the
    # rollout use near-pair lists (listed at the chunk's start: B must be on them from its entry)
    far = [Aircraft(f"F{k}", 150.0 * sx, 150.0 * sy, 0.0, 450.0, 150.0 * sx + 30.0, 150.0 * sy, 0.0)
           for k, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1)))]
    a = Aircraft("A", -100.0, 0.0, 0.0, 450.0, 100.0, 0.0, 0.0)
    b = Aircraft("B", -78.0, 1.0, 200.0, 450.0, -250.0, 1.0, 180.0, enter_min=1.5)  # turning at entry
    s = Scenario("head-on", 300.0, (a, b, *far))
    loop = build_closed_loop(s)
    x0 = initial_state(s)
    goals = loop.destinations[None, :, None, :]
    k = 15
    whole = rollout(loop, x0, goals, 1, 30, entry_step=torch.tensor([0, k, 0, 0, 0, 0]))
    first = rollout(loop, x0, goals, 1, k, torch.tensor([[True, False, True, True, True, True]]))
    rest = rollout(loop, first.states[:, :, -1].contiguous(), goals, 1, 30 - k)  # everyone flying from the entry
    assert torch.equal(whole.states[:, :, :k + 1], first.states)
    assert torch.allclose(whole.states[:, :, k:], rest.states, rtol=0, atol=1e-12)
    assert torch.equal(whole.active[:, :, k:], rest.active)
    turn = (rest.states[0, 0, -1, 2] - rest.states[0, 0, 0, 2]).abs()
    assert turn > 0.05  # A turned away from B: the check above discriminates


def test_an_entering_aircraft_flies_on_from_its_own_heading() -> None:
    # the substep's carry holds cos/sin of the heading for the next substep: an aircraft entering now
    # must carry those of its frozen heading, not of a turn computed for it while it was not flying
    from nftorch.physics.substep import substep
    from nftorch.rollout import _prepare

    s = _crossing(3.0)
    loop = build_closed_loop(s)
    lp = _prepare(loop, torch.float64, None)
    x, y, theta, u = initial_state(s)[0].t().unsqueeze(-1).unbind(0)  # (A, 1) each
    theta = theta + torch.tensor([[0.0], [0.7], [0.0], [-0.7]], dtype=torch.float64)  # B and D off their goals
    active = torch.tensor([[True], [False], [True], [False]])
    seg = (lp.dest_x, lp.dest_y, torch.ones_like(x), torch.zeros_like(x))
    carry = (x, y, theta, u, torch.cos(theta), torch.sin(theta), active)
    enters = torch.tensor([[False], [True], [False], [True]])
    (nx, ny, nth, nu, cos_t, sin_t, act), accel, omega = substep(lp, carry, seg, enters=enters)
    assert act.all() and torch.equal(nth[[1, 3]], theta[[1, 3]]) and torch.equal(nx[[1, 3]], x[[1, 3]])
    assert torch.equal(cos_t[[1, 3]], torch.cos(theta[[1, 3]])) and torch.equal(sin_t[[1, 3]], torch.sin(theta[[1, 3]]))
    assert (omega[[1, 3]] == 0).all() and (accel[[1, 3]] == 0).all()
    (_, _, _, _, cos_n, _, act_n), _, _ = substep(lp, carry, seg)  # not entering: stays out
    assert act_n.tolist() == active.tolist() and not torch.equal(cos_n[[1, 3]], torch.cos(theta[[1, 3]]))


# --------------------------------------------------------------------------- metrics and run files
from nftorch.audit import audit_run  # noqa: E402
from nftorch.io import read_trajectory_csv, write_run  # noqa: E402
from nftorch.metrics import encounter_summary  # noqa: E402


def _past_start() -> Scenario:
    """A flies east along y = 0 and passes 3 nm from B's start at 20 min; B enters there at 30 min,
    heading north: before its entry, B is not there to lose separation with."""
    a = Aircraft("A", -200.0, 0.0, 0.0, 450.0, 200.0, 0.0, 0.0)
    b = Aircraft("B", -50.0, 3.0, 90.0, 450.0, -50.0, 200.0, 90.0, enter_min=30.0)
    return Scenario("past-start", 300.0, (a, b))


def test_metrics_count_an_aircraft_between_its_entry_and_its_arrival() -> None:
    s = _past_start()
    r = simulate(s, minutes=120)
    m = r.metrics
    pos = r.trajectory.positions_nm[0]
    both = r.trajectory.active[0].all(0)
    assert not both[:300].any() and both[300]
    d = torch.linalg.vector_norm(pos[0] - pos[1], dim=-1)
    assert float(d[:300].min()) < 3.5  # A passed B's (future) start: not a loss, B was not in the air
    assert m.los_count == 0 and m.min_separation_nm == pytest.approx(float(d[both].min()), abs=0.6)
    assert m.min_separation_nm > 70.0
    assert m.entry_time_min == {"A": 0.0, "B": 30.0}
    assert m.to_dict()["entry_time_min"] == {"A": 0.0, "B": 30.0}
    flight_b = (197.0 - 2.0) / 450.0 * 60.0  # 195 nm to the arrival disc at 450 kt
    assert m.arrival_time_min["B"] == pytest.approx(30.0 + flight_b, abs=0.5)
    assert m.flight_time_min("B") == pytest.approx(flight_b, abs=0.5)
    assert m.extra_path_fraction["B"] == pytest.approx(0.0, abs=1e-3)
    assert m.path_length_nm["B"] == pytest.approx(195.0, abs=0.5)
    summary = encounter_summary(r.trajectory, m, (450.0, 450.0), 2.0)
    assert summary.n_arrived == 2 and abs(summary.max_delay_min) < 0.5
    assert summary.max_time_ratio == pytest.approx(1.0, abs=0.02)
    assert "entry_time_min" not in simulate(resolve_scenario("paper3"), minutes=5).metrics.to_dict()


def test_run_files_start_each_aircraft_at_its_entry_and_the_audit_passes(tmp_path) -> None:
    s = _past_start()
    r = simulate(s, minutes=120)
    write_run(tmp_path / "run", r.to_dict(), r.trajectory, s, plots=False)
    rows = read_trajectory_csv(tmp_path / "run" / "trajectory.csv")
    assert rows["A"][0, 0] == 0.0 and rows["B"][0, 0] == 30.0
    assert rows["B"][0, 1:].tolist() == [-50.0, 3.0, 90.0, 450.0]  # enters at its start state
    assert rows["B"][-1, 0] == pytest.approx(r.metrics.arrival_time_min["B"])
    audit = audit_run(tmp_path / "run")
    assert audit.passed, audit.to_dict()
    assert audit.check("separation").value > 70.0


# --------------------------------------------------------------------------- non-cooperative aircraft
def _head_on(cooperative_n: bool = False, heading_n: float = 180.0) -> Scenario:
    """A (cooperative) and N head on along y = 0 (N offset 1 nm), N non-cooperative unless told."""
    a = Aircraft("A", -150.0, 0.0, 0.0, 450.0, 150.0, 0.0, 0.0)
    n = Aircraft("N", 150.0, 1.0, heading_n, 450.0, -150.0, 1.0, 180.0, cooperative=cooperative_n)
    return Scenario("head-on", 300.0, (a, n))


def test_a_non_cooperative_aircraft_flies_its_route_whatever_the_others_do() -> None:
    s = _head_on()
    r, alone = simulate(s, minutes=60), simulate(_without(s, "A"), minutes=60)
    k = min(r.trajectory.states.shape[2], alone.trajectory.states.shape[2])
    assert torch.equal(r.trajectory.states[0, 1, :k], alone.trajectory.states[0, 0, :k])  # as if A were not there
    assert r.metrics.arrival_time_min["N"] is not None and r.metrics.extra_path_fraction["N"] < 1e-3
    assert r.metrics.los_count == 0  # A kept away from it (the field and its backup)
    both = simulate(_head_on(True), minutes=60)  # cooperative, N would manoeuvre too
    assert not torch.equal(both.trajectory.states[0, 1, :k], alone.trajectory.states[0, 0, :k])


def test_the_ground_predicts_a_non_cooperative_aircraft_at_constant_velocity() -> None:
    s = _head_on(heading_n=190.0)  # N's route turns it 10 deg onto its destination; the ground cannot know
    planner = MPCPlanner(samples=30)
    plan, info = planner.plan(s)
    pred = plan.predicted.states[0, 1]  # (K + 1, 4) N over the horizon
    assert torch.equal(pred[:, 2], pred[:1, 2].expand_as(pred[:, 2]))  # heading held
    assert torch.allclose(pred[:, 3], pred[:1, 3].expand_as(pred[:, 3]), rtol=0, atol=1e-6)  # speed held
    assert not info.fallback
    flown = simulate(s, minutes=3).trajectory.states[0, 1]
    assert float((flown[-1, 2] - flown[0, 2]).abs()) > 0.1  # while it turns onto its route
    run = MPCPlanner(samples=30, max_minutes=45.0).run(s)
    assert run.metrics.los_count == 0 and run.metrics.min_separation_nm >= 5.0
    n_alone = simulate(_without(s, "A"), minutes=45).trajectory.states[0, 0]
    k = min(run.trajectory.states.shape[2], n_alone.shape[0])
    assert torch.equal(run.trajectory.states[0, 1, :k], n_alone[:k])  # the ground's plans do not move it
