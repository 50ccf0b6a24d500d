"""nftorch.bsky.gym, the BlueSky-Gym adapter: BlueSky's state -> nftorch's picture and scenario, and a
commanded track and speed -> the environment's action (docs/bluesky.md, "BlueSky-Gym")."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bluesky_gym")

from nftorch.bsky import gym as ngym  # noqa: E402
from nftorch.bsky.plugin import NftorchController  # noqa: E402
from nftorch.bsky.scn_import import ScnPlane  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CENTRE = (51.990426702297746, 4.376124857109851)  # SectorCREnv's CENTER (TU Delft)


def great_circle_nm(a, b):
    """Distance on BlueSky's sphere (6371 km), nm."""
    p1, l1, p2, l2 = (math.radians(v) for v in (*a, *b))
    c = math.sin(p1) * math.sin(p2) + math.cos(p1) * math.cos(p2) * math.cos(l2 - l1)
    return 6371000.0 * math.acos(min(1.0, c)) / 1852.0


def state(others, *, hdg_agent=90.0, target=(52.0, 4.8)):
    """An AgentState: the agent at the centre, ``others`` as (lat, lon, compass heading) at 290 kt."""
    n = 1 + len(others)
    lat = np.array([CENTRE[0]] + [o[0] for o in others])
    lon = np.array([CENTRE[1]] + [o[1] for o in others])
    hdg = np.array([hdg_agent] + [o[2] for o in others])
    return ngym.AgentState(["KL001"] + [str(i + 1) for i in range(len(others))], lat, lon, hdg, np.full(n, 296.0),
                           150.0, 480.0, 25.0, 3.9, target, 296.0)


def test_the_picture_is_the_agent_cooperative_to_its_waypoint_and_the_others_not_in_a_centred_plane():
    plane = ScnPlane(*CENTRE)
    east = (CENTRE[0], CENTRE[1] + 0.2)  # 7.4 nm east at 52 N (12 nm with a plain lon / 60)
    north = (CENTRE[0] + 0.1, CENTRE[1])
    pic = ngym.picture(state([(*east, 270.0), (*north, 180.0)]), plane)
    assert pic.ids == ["KL001", "1", "2"]
    assert pic.cooperative.tolist() == [True, False, False]
    assert np.isnan(pic.dest_x_nm[1:]).all() and np.isnan(pic.dest_y_nm[1:]).all()
    assert (pic.dest_x_nm[0], pic.dest_y_nm[0]) == pytest.approx(plane.xy_nm(52.0, 4.8))
    # the environments' 5 nm between the agent and any other aircraft, and the planning buffer, are the
    # pair's r_i + r_j
    assert pic.radius_nm[0] + pic.radius_nm[1:] == pytest.approx([ngym.INTRUSION_NM + ngym.SEPARATION_BUFFER_NM] * 2)
    assert ngym.SEPARATION_BUFFER_NM > 0
    # distances in the plane are BlueSky's (the sphere's) to well under 1 %, east-west as north-south
    for j, where in ((1, east), (2, north)):
        d = math.hypot(pic.x_nm[j] - pic.x_nm[0], pic.y_nm[j] - pic.y_nm[0])
        assert d == pytest.approx(great_circle_nm(CENTRE, where), rel=5e-3)
    # compass headings become nftorch's (counter-clockwise from east): east 0, west 180, south 270
    assert pic.heading_deg == pytest.approx([0.0, 180.0, 270.0], abs=0.5)
    assert (pic.lo_kt[0], pic.hi_kt[0]) == (150.0, 480.0)
    held = ngym.picture(state([(*east, 270.0)]), plane, speed_hold=True)
    assert (held.lo_kt[0], held.hi_kt[0]) == (295.5, 296.5)


def test_other_aircraft_close_to_each_other_still_make_a_scenario_and_one_of_two_on_top_is_left_out():
    """Intruders 1 nm apart (common at the sector's density) must not make nftorch refuse the plan step;
    two within 2 OTHER_RADIUS_NM: the one farther from the agent is left out."""
    plane = ScnPlane(*CENTRE)
    a = (CENTRE[0] + 0.2, CENTRE[1])
    b = (CENTRE[0] + 0.2 + 1.0 / 60.0, CENTRE[1])  # 1 nm north of a
    c = (CENTRE[0] + 0.2 + 1.0 / 60.0 + 0.02 / 60.0, CENTRE[1])  # 0.02 nm north of b, farther from the agent
    pic = ngym.picture(state([(*a, 180.0), (*b, 180.0), (*c, 90.0)]), plane)
    assert pic.ids == ["KL001", "1", "2"]
    ctrl = NftorchController()
    seen = np.ones(3, dtype=bool)
    sc = ctrl.scenario(pic, seen, pic.cooperative & seen)  # raises ScenarioError if discs overlap
    assert [x.cooperative for x in sc.aircraft] == [True, False, False]
    assert sc.aircraft[0].dest_x_nm == pytest.approx(pic.dest_x_nm[0])


def test_a_track_and_speed_become_the_action_the_environment_turns_back_into_them():
    sector, horizontal = ngym.SPECS["SectorCREnv-v0"], ngym.SPECS["HorizontalCREnv-v0"]
    cas, tas = 150.0, 152.4
    a = ngym.action_for(sector, 350.0, cas, tas, 1.25, tas * 1.02)  # 11.25 deg right, across north
    assert a.shape == (2,)
    assert a[0] == pytest.approx(0.5)
    # the environment commands SPD (cas + a * 20/3) * 1.94384 kt: the target's CAS at the same CAS/TAS ratio
    assert (cas + a[1] * 20.0 / 3.0) == pytest.approx(tas * 1.02 * cas / tas)
    big = ngym.action_for(sector, 90.0, cas, tas, 200.0, tas * 2.0)  # beyond one action: clipped
    assert big.tolist() == [1.0, 1.0]
    assert ngym.action_for(sector, 90.0, cas, tas, 90.0, None).tolist() == [0.0, 0.0]
    h = ngym.action_for(horizontal, 10.0, cas, tas, 340.0, tas * 1.5)  # no speed action; 30 deg left
    assert h.shape == (1,) and h[0] == pytest.approx(-30.0 / 45.0)


def test_the_planes_compass_goes_back_to_true_north_away_from_the_centre():
    plane = ScnPlane(*CENTRE)
    where = (CENTRE[0] + 0.3, CENTRE[1] + 0.8)  # ~30 nm east: the plane's north is turned ~0.6 deg there
    turn = plane.north_turn_deg(*where)
    assert abs(turn) > 0.3
    for compass in (0.0, 45.0, 200.0):
        back = plane.compass_deg(*where, plane.heading_deg(*where, compass))
        assert back == pytest.approx(compass, abs=1e-9)


def test_in_bluesky_the_horizontal_env_resets_under_the_patch_and_reads_as_a_picture():
    """In a child process (BlueSky is one simulation per process): HorizontalCREnv-v0 resets (BlueSky's wind
    field patched), its state reads as the agent plus 5 non-cooperative intruders, BlueSky's MVP finds the
    agent in conflict once it flies straight (the environment makes every intruder a conflict) and
    resolves it by turning, and nftorch plans for the agent and commands it."""
    code = r"""
import json, numpy as np, torch
torch.set_num_threads(1)
import bluesky as bs
from nftorch.bsky import gym as g
env = g.make_env("HorizontalCREnv-v0")
g.reset(env, 1)
target = g.target_latlon(env)
st = g.AgentState.from_traf(bs.traf, target, 291.6)
plane = g.plane_for(env)
pic = g.picture(st, plane, speed_hold=True)
nf = g.NftorchPolicy(); nf.reset(env, 1)
cmd = nf.command(st, 50.0)
mvp = g.MvpPolicy(); mvp.reset(env, 1)
res = None
for _ in range(20):  # every intruder loses separation within 1000 s flying straight
    res = mvp.resolution(bs.traf)
    if res is not None:
        break
    env.step(np.zeros(1))
i = bs.traf.id2idx("KL001")
print(json.dumps({"ids": pic.ids, "coop": pic.cooperative.tolist(), "dest": [pic.dest_x_nm[0], pic.dest_y_nm[0]],
                  "start": [pic.x_nm[0], pic.y_nm[0]], "hdg": float(bs.traf.hdg[i]), "mvp": res, "nf": cmd,
                  "plans": nf.controller.plans}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["ids"][0] == "KL001" and len(r["ids"]) == 6
    assert r["coop"] == [True] + [False] * 5
    assert r["start"] == pytest.approx([0.0, 0.0], abs=1e-9)  # the plane is centred on the agent's start
    assert r["dest"][0] == pytest.approx(0.0, abs=0.01) and 100 / 1.852 - 1 < r["dest"][1] < 150 / 1.852 + 1  # due north
    assert r["mvp"] is not None and abs(ngym.wrap180(r["mvp"][0] - r["hdg"])) > 1.0
    assert r["plans"] == 1 and r["nf"] is not None


def test_in_bluesky_nftorchs_heading_command_does_not_zig_zag_from_one_5_s_action_to_the_next():
    """SectorCREnv-v0 seed 4: the agent starts 6.6 nm from an aircraft on a near-parallel track. With the
    on-board MVP backup (``dnf-mvp``) in the loop the heading step alternated sign at almost every 5 s action
    (the escape and the resume test switching each other on and off: 17 reversals of about 8 deg in the
    first 24 actions with the agent's zone at 5 nm, 4 with the planning buffer); the gym's vehicle
    (:data:`~nftorch.bsky.gym.GYM_LAW` of the sector environment, no backup) turns smoothly (1 reversal,
    its first manoeuvre)."""
    code = r"""
import json, numpy as np, torch
torch.set_num_threads(1)
from nftorch.bsky import gym as g
env = g.make_env("SectorCREnv-v0")
g.reset(env, 4)
pol = g.NftorchPolicy(); pol.reset(env, 4)
a = []
for _ in range(24):
    x = pol.act(env)
    a.append(float(x[0]))
    env.step(x)
print(json.dumps(a))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=400, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    a = json.loads(out.stdout.strip().splitlines()[-1])
    turns = [v for v in a if abs(v) > 0.05]  # heading steps above 1.1 deg
    reversals = sum(1 for p, q in zip(turns, turns[1:]) if p * q < 0)
    assert reversals <= 2, a


def _policy(follow_zone=True):
    """An NftorchPolicy for the sector environment set up without BlueSky (what ``reset`` sets)."""
    pol = ngym.NftorchPolicy(follow_zone=follow_zone)
    pol.spec = ngym.SPECS["SectorCREnv-v0"]
    pol.target, pol.filed_kt, pol.t_s = (52.0, 4.8), 296.0, 0.0
    pol.plane = ScnPlane(*CENTRE)
    pol.controller = NftorchController(ngym.gym_config(0), workspace_radius_nm=300.0, mapping=pol.plane.mapping)
    pol.uncontrolled = pol.reduced_plans = pol.zone_follows = 0
    pol._reduced, pol._replan_at = False, 0.0
    return pol


def test_inside_an_intrusion_the_plan_in_force_is_flown_with_the_zone_that_fits_now():
    """The agent starts 3 nm from another aircraft: nftorch plans with the zone reduced to what fits; 5 s
    later the other aircraft is 3.6 nm away and the same plan (same goals, no new plan step) is flown with
    the zone grown to what fits then, so the field keeps pushing the agent out of the intrusion instead of
    holding it outside the zone of the plan's moment."""
    north = 3.0 / 60.0
    pol = _policy()
    assert pol.command(state([(CENTRE[0] + north, CENTRE[1], 0.0)]), 5.0) is not None
    step = pol.controller._step
    assert step.scenario.aircraft[0].radius_nm == pytest.approx(ngym.agent_radius_nm([3.0]), abs=0.02)
    assert step.scenario.aircraft[0].radius_nm < 3.0
    pol.t_s = 5.0
    pol.command(state([(CENTRE[0] + 3.6 / 60.0, CENTRE[1], 0.0)]), 5.0)
    now = pol.controller._step
    assert pol.controller.plans == 1 and now.goals is step.goals
    assert now.scenario.aircraft[0].radius_nm == pytest.approx(ngym.agent_radius_nm([3.6]), abs=0.02)
    # without following, the plan's zone stays the one it was made with
    fixed = _policy(follow_zone=False)
    fixed.command(state([(CENTRE[0] + north, CENTRE[1], 0.0)]), 5.0)
    fixed.t_s = 5.0
    fixed.command(state([(CENTRE[0] + 3.6 / 60.0, CENTRE[1], 0.0)]), 5.0)
    assert fixed.controller._step.scenario.aircraft[0].radius_nm == pytest.approx(ngym.agent_radius_nm([3.0]), abs=0.02)


def test_nftorch_mvp_flies_mvps_escape_only_over_a_fallback_plan_while_mvp_resolves(monkeypatch):
    """``nftorch-mvp``: MVP's resolution is computed at every action (its pairs and resume rule stay
    current), and flown only while the plan in force is a fallback plan and MVP has a resolution in force;
    otherwise nftorch's own command is the action."""
    from types import SimpleNamespace

    calls = []

    class FakeMvp:
        escape = None

        def resolution(self, traf):
            calls.append(traf)
            return self.escape

    nft_action = np.array([0.25, -0.5])
    monkeypatch.setattr(ngym.NftorchPolicy, "act", lambda self, env: nft_action)
    pol = ngym.NftorchMvpPolicy()
    pol._mvp, pol.mvp_steps = FakeMvp(), 0
    pol._action = lambda trk, tas: np.array([trk, tas])
    pol.controller = SimpleNamespace(_step=None)

    def act(fallback, escape):
        pol._mvp.escape = escape
        pol.controller._step = None if fallback is None else SimpleNamespace(info=SimpleNamespace(fallback=fallback))
        return pol.act(None)

    assert np.array_equal(act(True, (123.0, 150.0)), [123.0, 150.0])  # a fallback plan, MVP resolving
    assert np.array_equal(act(True, None), nft_action)  # a fallback plan, nothing for MVP to resolve
    assert np.array_equal(act(False, (123.0, 150.0)), nft_action)  # a cleared plan
    assert np.array_equal(act(None, (123.0, 150.0)), nft_action)  # no plan yet
    assert len(calls) == 4 and pol.mvp_steps == 1
    assert ngym.POLICIES["nftorch-mvp"] is ngym.NftorchMvpPolicy and pol.name == "nftorch-mvp"


def test_the_gym_table_pairs_each_nftorch_policy_with_the_others_episode_by_episode(tmp_path):
    """experiments/bluesky_gym.py's table: nftorch and nftorch-mvp each against MVP and straight, on the same
    seeds (fewer / more intrusions, reward higher), and results.json keeps both pairings."""
    from experiment_scripts import load_experiment

    script = load_experiment("bluesky_gym")

    def eps(intrusions, rewards):
        return [{"seed": s, "reward": r, "intrusions": i, "drift_rad": 0.1, "steps": 10, "reached": True,
                 "closest_nm": 5.0} for s, (i, r) in enumerate(zip(intrusions, rewards))]

    results = {"SectorCREnv-v0": {"straight": eps([5, 5, 5], [-5.0, -5.0, -5.0]), "mvp": eps([2, 0, 4], [-2.0, 0.0, -4.0]),
                                  "nftorch-mvp": eps([1, 1, 4], [-1.0, -3.0, -4.0]), "nftorch": eps([3, 0, 9], [-3.0, 0.0, -9.0])}}
    text = script.write(tmp_path, results, [0, 1, 2], [1.0])
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["variants_vs"]["SectorCREnv-v0"]["nftorch-mvp"]["mvp"] == {
        "fewer_intrusions": 1, "more_intrusions": 1, "reward_higher": 1, "reward_diff_mean": pytest.approx(-2.0 / 3.0)}
    assert data["nftorch_vs"]["SectorCREnv-v0"]["mvp"]["more_intrusions"] == 2
    assert "| SectorCREnv-v0 | nftorch-mvp | mvp | 1 | 1 | 1 |" in text
    assert "| SectorCREnv-v0 | nftorch | mvp | 0 | 2 | 0 |" in text
