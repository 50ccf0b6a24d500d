"""Non-cooperative aircraft with a recorded track in BlueSky (issue 36): ``run_bluesky`` and
``export-scn`` fly the track as waypoints with speeds (nftorch.bsky.scn.track_waypoints), not the
route, with ``RESOOFF``; the metrics leave it out of the vehicle's figures.

The geometry is tests/test_replay.py's: N enters at 1 min and replays a track east through the origin,
turning north-east there (a 45 deg turn), to 30 min; C flies north through the origin, timed to meet it.
M (non-cooperative, no track) flies its route. The BlueSky run (~7 s) is skipped, with the reason,
when bluesky-simulator is missing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from test_replay import ENTER, TURN, c_aircraft, n_aircraft

from nftorch import Aircraft, Scenario, simulate
from nftorch import bsky as nbs

BLUESKY_OK, BLUESKY_WHY = nbs.bluesky_available()
needs_bluesky = pytest.mark.skipif(not BLUESKY_OK, reason=f"BlueSky runs skipped: {BLUESKY_WHY}")

M = Aircraft("M", 0.0, -150.0, 0.0, 450.0, -100.0, -250.0, 225.0, cooperative=False)
SCENARIO = Scenario("replay-bsky", 300.0, (c_aircraft(90.0), n_aircraft(), M))
#: how far BlueSky's flight of the track may be from it: the corner of the 45 deg turn, cut by a fly-by
#: waypoint at BlueSky's 25 deg bank (turn radius 6.3 nm at 450 kt: 0.52 nm), measured 0.59 nm; after
#: it the aircraft is 0.28 nm ahead of the recording (the cut corner is that much shorter)
TRACK_TOL_NM = 0.75
#: before the turn: the mapping's 0.07 % (BlueSky's nm is 1.000674 planar nm), measured 0.06 nm at 14 min
STRAIGHT_TOL_NM = 0.1


def _track_position(ac: Aircraft, times: np.ndarray) -> np.ndarray:
    pts = np.array([[ac.enter_min, ac.x_nm, ac.y_nm]] + [list(r[:3]) for r in ac.track])
    return np.stack((np.interp(times, pts[:, 0], pts[:, 1]), np.interp(times, pts[:, 0], pts[:, 2])), -1)


def _commands(group: list[str]) -> list[list[str]]:
    return [c.split() for c in group]


def test_a_recorded_track_is_flown_as_waypoints_with_the_speeds_that_keep_its_timing():
    m = nbs.BlueSkyMapping()
    c, n, own = (_commands(g) for g in nbs.aircraft_command_groups(SCENARIO, m))
    assert [w[0] for w in c] == ["CRE", "ADDWPT"]
    assert [w[0] for w in own] == ["CRE", "ADDWPT", "RESOOFF"]  # its route: one waypoint at its destination
    kinds = [w[0] for w in n]
    assert kinds[:2] == ["CRE", "SPD"] and kinds[-2:] == ["VNAV", "RESOOFF"]
    adds = [w for w in n if w[0] == "ADDWPT"]
    wps = nbs.track_waypoints(SCENARIO.aircraft[1])
    assert len(adds) == len(wps) == math.ceil((30.0 - ENTER) / 0.5)  # every 0.5 min from the entry, and the end
    times = np.array([p[0] for p in wps])
    np.testing.assert_allclose(times[:-1], ENTER + 0.5 * np.arange(1, len(wps)), atol=1e-6)
    # on the track at those times, the last at the destination (no second waypoint there)
    flown = np.array([m.to_planar(float(w[2]), float(w[3])) for w in adds])
    np.testing.assert_allclose(flown, _track_position(SCENARIO.aircraft[1], times), atol=1e-6)
    assert flown[-1] == pytest.approx((n_aircraft().dest_x_nm, n_aircraft().dest_y_nm), abs=1e-6)
    # each waypoint's speed is the next leg's, the track's 450 kt (as CAS at FL330); SPD the first leg's
    legs = [nbs.cas_to_tas_kt(float(w[5]), m.altitude_ft) for w in adds]
    assert legs == pytest.approx([450.0] * len(adds), abs=0.05)
    assert nbs.cas_to_tas_kt(float(n[1][2]), m.altitude_ft) == pytest.approx(450.0, abs=0.05)
    # the .scn file: N under its entry's time stamp, the route replaced by its track
    text = nbs.scn_text(SCENARIO)
    assert "# Recorded tracks:" in text
    assert f"00:01:00.00>{' '.join(adds[0])}" in text.splitlines()
    assert not any(line.startswith("00:00:00.00>") and " N " in line for line in text.splitlines())


def test_a_track_without_a_sample_at_its_entry_starts_there():
    wps = nbs.track_waypoints(SCENARIO.aircraft[1], every_min=5.0)
    # the first leg runs from the start at enter_min: 5 min at 450 kt, 37.5 nm east of (-100, 0)
    assert wps[0][:3] == pytest.approx((ENTER + 5.0, -62.5, 0.0), abs=1e-6)
    assert wps[0][3] == pytest.approx(450.0, abs=1e-6)
    turn = [p for p in wps if p[0] > TURN][0]  # after the turn: north-east of the origin
    assert turn[1] == pytest.approx(turn[2], abs=1e-6) and turn[1] > 0.0


@needs_bluesky
def test_bluesky_flies_the_recorded_track_and_leaves_it_out_of_the_vehicles_figures():
    run = nbs.run_bluesky(SCENARIO, "OFF", max_minutes=40.0, log_every_s=6.0)
    nft = simulate(SCENARIO, minutes=40.0, progress=False)
    traj, k = run.trajectory, SCENARIO.ids.index("N")
    times = traj.times_min.numpy()
    air = traj.active[0, k].numpy() & (times > ENTER)
    assert air.sum() > 250
    off = np.hypot(*(traj.positions_nm[0, k].numpy()[air] - _track_position(SCENARIO.aircraft[1], times[air])).T)
    assert off.max() < TRACK_TOL_NM and off[times[air] < TURN - 0.5].max() < STRAIGHT_TOL_NM
    # it arrives at the end of its track, as nftorch's replay does
    assert run.metrics.arrival_time_min["N"] == pytest.approx(nft.metrics.arrival_time_min["N"], abs=0.2)
    assert run.metrics.replayed == ["N"] and run.metrics.all_arrived
    # unresolved, C meets it at the origin (on its route, straight from its start to its destination,
    # N would pass 41 nm from the origin)
    assert run.metrics.los_events and run.metrics.los_events[0]["pair"] == ["C", "N"]


def test_import_scn_reads_an_exported_track_back_as_a_non_cooperative_aircraft_to_its_end(tmp_path):
    from nftorch.bsky.scn_import import scn_scenario

    path = nbs.export_scn(SCENARIO, tmp_path / "tracks.scn")
    back = scn_scenario(path)
    n = back.scenario.aircraft[back.scenario.ids.index("N")]
    assert not n.cooperative and n.track is None and n.enter_min == pytest.approx(ENTER)
    assert (n.dest_x_nm, n.dest_y_nm) == pytest.approx((n_aircraft().dest_x_nm, n_aircraft().dest_y_nm), abs=1e-5)
    assert "waypoint" in back.warning.lower()


@needs_bluesky
@pytest.mark.slow
def test_reso_nftorch_keeps_clear_of_a_recorded_track_it_never_commands():
    """RESO NFTORCH (~40 s): N flies its track exactly as with no resolution (RESOOFF: the plugin never
    commands it), and C, which unresolved meets it at the origin, keeps 5 nm from it."""
    run = nbs.run_bluesky(SCENARIO, "NFTORCH", max_minutes=40.0, log_every_s=6.0)
    off = nbs.run_bluesky(SCENARIO, "OFF", max_minutes=40.0, log_every_s=6.0)
    k = min(run.trajectory.states.shape[2], off.trajectory.states.shape[2])
    for i in (1, 2):  # N (its track) and M (its route): BlueSky's autopilot alone
        np.testing.assert_array_equal(run.trajectory.states[0, i, :k].numpy(), off.trajectory.states[0, i, :k].numpy())
    assert all(p["cooperative"] == [a == "C" for a in p["aircraft"]] for p in run.report["nftorch"]["log"])
    m = run.metrics
    assert m.los_count == 0 and m.min_separation_nm >= 5.0 and m.all_arrived and m.replayed == ["N"]
