"""Non-cooperative aircraft with a recorded track fly it (issue 36): the scenario's ``track`` key, its
replay in ``simulate`` and the MPC plant, the others' avoidance of it, and ``import-adsb --non-cooperative``
writing it.

The geometry: N (non-cooperative) enters at 1 min at (-100, 0), flies east at 450 kt along a recorded
track sampled every 10 s, turns north-east at the origin (at 14.33 min) and leaves at 30 min; C
(cooperative) flies north through the origin, timed to meet N there.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from cli_helpers import one_error_line

from nftorch import cli, simulate
from nftorch.errors import ConfigError, ScenarioError
from nftorch.planner import MPCPlanner
from nftorch.rollout import rollout
from nftorch.scenario import Aircraft, Scenario, load_scenario
from nftorch.simulation import build_closed_loop, initial_state

SPEED_NM_MIN = 7.5  # 450 kt
ENTER = 1.0
TURN = ENTER + 100.0 / SPEED_NM_MIN  # at the origin


def n_track(end_min: float = 30.0) -> list[list[float]]:
    """N's track after its entry: every 10 s (and a last sample at ``end_min``)."""
    rows = []
    for t in list(np.arange(ENTER + 1.0 / 6.0, end_min, 1.0 / 6.0)) + [end_min]:
        s = (t - ENTER) * SPEED_NM_MIN
        x, y = (-100.0 + s, 0.0) if t < TURN else ((s - 100.0) / math.sqrt(2.0), (s - 100.0) / math.sqrt(2.0))
        rows.append([round(float(t), 6), float(x), float(y)])
    return rows


def n_aircraft(**kw) -> Aircraft:
    track = kw.pop("track", n_track())
    return Aircraft("N", -100.0, 0.0, 0.0, 450.0, track[-1][1], track[-1][2], 45.0, enter_min=ENTER,
                    cooperative=False, track=track, **kw)


def c_aircraft(heading: float = 90.0) -> Aircraft:
    """C reaches the origin at TURN, coming from ``heading + 180``."""
    d = SPEED_NM_MIN * TURN
    h = math.radians(heading)
    return Aircraft("C", -d * math.cos(h), -d * math.sin(h), heading, 450.0, 100.0 * math.cos(h),
                    100.0 * math.sin(h), heading)


def expected_nm(ac: Aircraft, times: np.ndarray) -> np.ndarray:
    pts = np.array([[ac.enter_min, ac.x_nm, ac.y_nm]] + [list(r) for r in ac.track])
    return np.stack((np.interp(times, pts[:, 0], pts[:, 1]), np.interp(times, pts[:, 0], pts[:, 2])), -1)


def flown(traj, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Aircraft ``k``'s sample times, positions (nm) and flags of its samples in the air."""
    return traj.times_min.numpy(), traj.positions_nm[0, k].numpy(), traj.active[0, k].numpy()


def assert_replayed(traj, k: int, ac: Aircraft) -> None:
    times, pos, active = flown(traj, k)
    air = active & (times > ac.enter_min)
    assert air.sum() > 100
    np.testing.assert_allclose(pos[air], expected_nm(ac, times[air]), rtol=0, atol=1e-9)
    # arrived at the end of its track: within Delta (2 nm) of its destination, its last sample
    arrival = int(np.flatnonzero(~active & (times > ac.enter_min))[0])
    assert math.hypot(*(pos[arrival] - [ac.dest_x_nm, ac.dest_y_nm])) < 2.0
    assert ac.track[-1][0] - 2.0 / SPEED_NM_MIN - 0.2 < times[arrival] <= ac.track[-1][0] + 0.1


def test_a_replayed_aircraft_flies_its_track_whatever_the_others_do() -> None:
    n = n_aircraft()
    trajs = []
    for c in (c_aircraft(90.0), c_aircraft(200.0)):  # C crossing N's route, or meeting it nearly head on
        # L enters at 25 min: the first chunks fly N and C alone (flying_in_chunk, ClosedLoop.select)
        late = Aircraft("L", 0.0, 150.0, 270.0, 450.0, -150.0, 150.0, 270.0, enter_min=25.0)
        sc = Scenario("replay", 300.0, (c, n, late))
        traj = simulate(sc, minutes=40.0).trajectory
        assert_replayed(traj, 1, n)
        trajs.append(traj)
    assert torch.equal(trajs[0].states[:, 1], trajs[1].states[:, 1])
    # the others moved: C's flights differ
    assert not torch.equal(trajs[0].states[:, 0], trajs[1].states[:, 0])


def test_a_cooperative_aircraft_avoids_a_replayed_one() -> None:
    sc = Scenario("replay", 300.0, (c_aircraft(90.0), n_aircraft()))
    straight = np.hypot(*(expected_nm(sc.aircraft[1], np.array([TURN]))[0]))  # N at the origin, where C is then
    assert straight < 1e-3
    m = simulate(sc, minutes=40.0).metrics
    assert m.min_separation_nm >= 5.0 and m.all_arrived


def test_the_mpc_plant_replays_the_track_and_the_ground_predicts_it_from_its_state() -> None:
    sc = Scenario("replay", 300.0, (c_aircraft(90.0), n_aircraft()))
    planner = MPCPlanner(samples=10, max_minutes=18.0)
    run = planner.run(sc)
    times, pos, active = flown(run.trajectory, 1)
    air = active & (times > ENTER)
    np.testing.assert_allclose(pos[air], expected_nm(sc.aircraft[1], times[air]), rtol=0, atol=1e-9)
    assert run.metrics.min_separation_nm >= 5.0
    # the candidates' loop predicts N at constant velocity (no replay), the plant's replays it
    ctx = planner.context(sc)
    assert not planner._predictor.loop(ctx).replays and planner.closed_loop(sc, torch.float64).replays


def test_a_rollout_that_replays_needs_its_time_and_the_subset_carries_the_track() -> None:
    sc = Scenario("replay", 300.0, (c_aircraft(90.0), n_aircraft()))
    loop = build_closed_loop(sc)
    goals = loop.destinations[None, :, None, :]
    with pytest.raises(ConfigError, match="time_min"):
        rollout(loop, initial_state(sc), goals, 1, 10)
    sub = sc.subset([1])
    assert sub.aircraft[0].track == sc.aircraft[1].track
    assert torch.equal(loop.select(torch.tensor([1])).tracks.t, build_closed_loop(sub).tracks.t)


def test_a_track_round_trips_and_is_written_one_sample_a_line(tmp_path) -> None:
    sc = Scenario("replay", 300.0, (c_aircraft(90.0), n_aircraft()))
    d = sc.to_dict()
    assert d["aircraft"][1]["track"][0] == n_track()[0] and "track" not in d["aircraft"][0]
    assert Scenario.from_dict(json.loads(json.dumps(d))) == sc
    path = sc.save(tmp_path / "s.json")
    assert load_scenario(path) == sc
    assert f"[{n_track()[0][0]!r}, {n_track()[0][1]!r}, {n_track()[0][2]!r}]" in path.read_text()


def _with_track(**changes) -> dict:
    d = Scenario("replay", 300.0, (c_aircraft(90.0), n_aircraft())).to_dict()
    d["aircraft"][1].update(changes)
    return d


BAD_TRACKS = [
    (dict(cooperative=True), "track needs cooperative: false"),
    (dict(track="east"), "track must be a non-empty list"),
    (dict(track=[]), "track must be a non-empty list"),
    (dict(track=[[2.0, 0.0]] + n_track()), "track[0] must be [t_min, x_nm, y_nm]"),
    (dict(track=[[2.0, "a", 0.0]] + n_track()), "track[0][1] must be a number"),
    (dict(track=[[2.0, 0.0, 0.0], [2.0, 1.0, 0.0]] + n_track()[12:]), "track times must increase"),
    (dict(track=[[0.5, -100.0, 0.0]] + n_track()), "before enter_min"),
    (dict(track=[[ENTER, -99.0, 0.0]] + n_track()), "not at the start"),
    (dict(track=n_track()[:-1]), "is not the destination"),
    (dict(track=[[1.1, -400.0, 0.0]] + n_track()), "outside the workspace"),
    (dict(track=[[1.1, -99.0, 0.0, 0.0, 450.0]] + n_track()), "track[1] must be 5 numbers, as track[0]"),
    (dict(track=[[1.1, -99.0, 0.0, 0.0, -1.0]]), "track[0] speed_kt must be in [0, 5000] kt"),
]


@pytest.mark.parametrize("changes, message", BAD_TRACKS)
def test_bad_tracks_are_refused_with_one_line(tmp_path, capsys, changes, message) -> None:
    d = _with_track(**changes)
    with pytest.raises(ScenarioError, match=message.replace("[", "\\[").replace("]", "\\]")):
        Scenario.from_dict(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    assert cli.main(["simulate", "--scenario", str(path), "--out", str(tmp_path / "o")]) == 2
    one_error_line(capsys.readouterr().err, "bad.json", "'N'", message)


def test_the_import_writes_a_track_for_exactly_the_non_cooperative_aircraft(tmp_path) -> None:
    pytest.importorskip("pandas")
    pytest.importorskip("pyproj")
    from test_adsb import CENTER, flight, recording
    from nftorch.adsb.importer import import_adsb_window

    flights = [flight(f"a{k:05d}", -60.0 + 12.0 * k, -40.0 + 8.0 * k, 90.0 + 3.0 * k, minutes=(-5.0, 60.0))
               for k in range(10)]
    path = recording(tmp_path, *flights)
    win = import_adsb_window(path, "2024-05-01T12:00", "2024-05-01T12:30", tmp_path / "out", center=CENTER,
                             radius_nm=100.0, non_cooperative=0.2, seed=3)
    sc = load_scenario(win.paths["scenario"])
    assert sc == win.scenario
    free = [a for a in sc.aircraft if not a.cooperative]
    assert len(free) == 2 and all(a.track is not None for a in free)
    assert all(a.track is None for a in sc.aircraft if a.cooperative)
    for a in free:
        route = win.recorded[a.id]  # [t, x, y, heading, speed] from the entry to the destination
        track = np.array(a.track)
        assert len(track) == len(route) - 1  # every recorded sample after the entry (10 s), then the end
        np.testing.assert_allclose(track[:-1], route[1:-1, :5], rtol=0, atol=1e-6)  # with the recorded velocity
        assert tuple(track[-1, 1:3]) == (a.dest_x_nm, a.dest_y_nm)
    # the scenario file alone replays them: the flown positions are the recorded ones
    traj = simulate(sc, minutes=30.0).trajectory
    for a in free:
        k = sc.ids.index(a.id)
        times, pos, active = flown(traj, k)
        air = active & (times > a.enter_min)
        route = win.recorded[a.id]
        rec = np.stack((np.interp(times[air], route[:, 0], route[:, 1]),
                        np.interp(times[air], route[:, 0], route[:, 2])), -1)
        np.testing.assert_allclose(pos[air], rec, rtol=0, atol=2e-6)
        # heading and ground speed: the recorded ones (ADS-B's velocity), interpolated
        speeds = traj.speeds_kt[0, k].numpy()[air]
        np.testing.assert_allclose(speeds, np.interp(times[air], route[:, 0], route[:, 4]), rtol=0, atol=1e-5)
        heading = np.degrees(traj.states[0, k, :, 2].numpy()[air])
        recorded = np.interp(times[air], route[:, 0], np.degrees(np.unwrap(np.radians(route[:, 3]))))
        np.testing.assert_allclose((heading - recorded + 180.0) % 360.0 - 180.0, 0.0, rtol=0, atol=1e-5)


def test_a_step_does_not_fall_back_on_two_non_cooperative_aircraft_meeting():
    # two non-cooperative aircraft head-on (no plan can part them), a cooperative one far away: the
    # step clears a plan (flow-10-s101-nc20 fell back in 53 steps on such pairs before)
    from nftorch import MPCConfig, MPCPlanner
    from nftorch.scenario import Aircraft, Scenario
    ac = [Aircraft("N1", -40.0, 0.0, 0.0, 450.0, 60.0, 0.0, 0.0, cooperative=False),
          Aircraft("N2", 40.0, 0.0, 180.0, 450.0, -60.0, 0.0, 180.0, cooperative=False),
          Aircraft("C", 0.0, -80.0, 90.0, 450.0, 0.0, 80.0, 90.0)]
    sc = Scenario("two-non-cooperative", 300.0, tuple(ac))
    plan, info = MPCPlanner(MPCConfig().with_options(samples=8, horizon=2, seed=0)).plan(sc)
    assert not info.fallback and info.feasible_count > 0
