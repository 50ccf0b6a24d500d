"""BlueSky runs of traffic that enters over time (nftorch.bsky.run_bluesky, issue 36): an aircraft is
created at its nftorch entry time, a non-cooperative one gets RESOOFF, the log interval is an option.

BlueSky flies headless in a child process (skipped, with the reason, when bluesky-simulator is missing);
three runs of ~5 s each."""

from __future__ import annotations

import numpy as np
import pytest

from nftorch import Scenario
from nftorch import bsky as nbs
from nftorch.errors import ConfigError
from nftorch.metrics import scenario_metrics
from nftorch.sector_metrics import flown_sector_metrics

BLUESKY_OK, BLUESKY_WHY = nbs.bluesky_available()
needs_bluesky = pytest.mark.skipif(not BLUESKY_OK, reason=f"BlueSky runs skipped: {BLUESKY_WHY}")

#: A (east) and the non-cooperative N (north) meet at the origin at 5.3 min; L enters at 2.5 min on A's
#: track where A passed at 1.3 min (counted before its entry, L would be a loss of separation with A)
ENTRIES = Scenario.from_dict({"name": "entries-3", "workspace_radius_nm": 300.0, "aircraft": [
    {"id": "A", "x_nm": -40.0, "y_nm": 0.0, "heading_deg": 0.0, "speed_kt": 454.0, "dest_x_nm": 40.0, "dest_y_nm": 0.0},
    {"id": "N", "x_nm": 0.0, "y_nm": -40.0, "heading_deg": 90.0, "speed_kt": 454.0, "dest_x_nm": 0.0, "dest_y_nm": 40.0,
     "cooperative": False},
    {"id": "L", "x_nm": -30.0, "y_nm": 0.0, "heading_deg": 90.0, "speed_kt": 454.0, "dest_x_nm": -30.0, "dest_y_nm": 60.0,
     "enter_min": 2.5}]})
ENTRY_ROW = 300  # 2.5 min at the default log interval, simdt = 0.5 s


def _flown(run):
    return run.trajectory.positions_nm[0].numpy(), run.trajectory.active[0].numpy()


@needs_bluesky
def test_a_late_aircraft_is_created_at_its_entry_and_counted_from_there():
    run = nbs.run_bluesky(ENTRIES, "OFF", max_minutes=15.0)
    pos, act = _flown(run)
    assert run.report["created_s"] == [0.0, 0.0, 150.0] and run.report["not_created"] == []
    # not in the air before its entry; at its start point at its time; then flown north
    assert not act[2, :ENTRY_ROW].any() and act[2, ENTRY_ROW]
    assert np.abs(pos[2, ENTRY_ROW] - [-30.0, 0.0]).max() < 1e-6
    assert pos[2, ENTRY_ROW + 120, 1] == pytest.approx(454.0 / 60.0, abs=0.02)  # one minute later
    m = run.metrics
    assert m.all_arrived and m.entry_time_min == {"A": 0.0, "N": 0.0, "L": 2.5}
    assert [e["pair"] for e in m.los_events] == [["A", "N"]]  # unresolved: A and N collide; L meets no one
    assert m.to_dict() == dict(scenario_metrics(run.trajectory, ENTRIES).to_dict(), wall_time_s=m.wall_time_s)
    assert m.path_length_nm["L"] == pytest.approx(58.0, abs=0.1)  # from its entry: no jump from anywhere
    # sector metrics: L counted from its entry only
    before, after = (flown_sector_metrics(run, window_min=w) for w in ((0.0, 2.5), (2.5, 5.0)))
    assert before.flight_hours == pytest.approx(2 * 2.5 / 60.0)
    assert after.flight_hours == pytest.approx(3 * 2.5 / 60.0)
    whole = flown_sector_metrics(run)
    assert whole.losses == 1 and [e["pair"] for e in whole.los_events] == [["A", "N"]]


@needs_bluesky
def test_mvp_resolves_against_a_non_cooperative_aircraft_on_any_log_interval(tmp_path):
    """RESO MVP: N (RESOOFF) flies straight, A resolves alone and keeps 5 nm. The exported .scn (entries
    under their time stamps, RESOOFF) flown at a 6 s log is the same flight, sampled every 12th step."""
    run = nbs.run_bluesky(ENTRIES, "MVP", max_minutes=15.0, detection="CSTATEBASED")
    pos, act = _flown(run)
    assert "RESOOFF N" in run.report["commands"] and run.report["bluesky_conflict_pairs"] == [["A", "N"]]
    assert np.abs(pos[1, act[1], 0]).max() < 1e-9  # N: straight up x = 0
    assert np.abs(pos[0, act[0], 1]).max() > 2.0  # A: off its track
    assert run.metrics.los_count == 0 and run.report["bluesky_los_pairs"] == [] and run.metrics.all_arrived
    assert not act[2, :ENTRY_ROW].any() and act[2, ENTRY_ROW]

    scn = nbs.export_scn(ENTRIES, tmp_path / "entries.scn")
    assert "00:02:30.00>CRE L " in scn.read_text() and "00:00:00.00>RESOOFF N" in scn.read_text()
    six = nbs.run_bluesky(ENTRIES, "MVP", max_minutes=15.0, scn=scn, log_every_s=6.0)
    assert six.trajectory.dt == pytest.approx(0.1) and six.report["cd_method"] == "CStateBased"
    pos6, act6 = _flown(six)
    assert not act6[2, :25].any() and act6[2, 25]
    rows = np.arange(act6.shape[1]) * 12
    inside = rows < act.shape[1]
    both = act6[:, inside] & act[:, rows[inside]]
    assert both.sum() > 0.9 * act6.sum()  # the arrival rows differ (logged at the next sample)
    assert np.abs(pos6[:, inside][both] - pos[:, rows[inside]][both]).max() < 1e-9
    # an aircraft arriving between two 6 s samples is logged at the next one where it flies then: its
    # position at its arrival (deletion) dead-reckoned on at its speed and heading
    late = 0
    for i in range(3):
        k05 = int(np.flatnonzero(~act[i] & (np.arange(act.shape[1]) > ENTRY_ROW))[0])  # deleted at that step
        k6 = int(np.flatnonzero(~act6[i] & (np.arange(act6.shape[1]) > 25))[0])
        dt_min = k6 * 0.1 - k05 / 120.0
        assert 0.0 <= dt_min < 0.1
        late += dt_min > 0
        speed = run.trajectory.speeds_kt[0, i, k05].item() / 60.0
        theta = run.trajectory.states[0, i, k05, 2].item()
        ahead = pos[i, k05] + speed * dt_min * np.array([np.cos(theta), np.sin(theta)])
        assert np.abs(pos6[i, k6] - ahead).max() < 1e-6
    assert late  # (the test would not exercise it otherwise)


@needs_bluesky
def test_log_interval_must_be_whole_steps():
    with pytest.raises(ConfigError, match="log_every_s"):
        nbs.run_bluesky(ENTRIES, "OFF", log_every_s=0.7)


@needs_bluesky
def test_an_aircraft_resolving_past_its_destination_has_arrived():
    """BlueSky ends a route abeam its last waypoint (LNAV off): A, resolving against the non-cooperative
    N right at its destination, passes it 4.4 nm off; it has arrived there (not flown on for ever)."""
    past = Scenario.from_dict({"name": "past", "workspace_radius_nm": 300.0, "aircraft": [
        {"id": "A", "x_nm": -40.0, "y_nm": 0.0, "heading_deg": 0.0, "speed_kt": 454.0, "dest_x_nm": 0.0, "dest_y_nm": 0.0},
        {"id": "N", "x_nm": 0.0, "y_nm": -40.0, "heading_deg": 90.0, "speed_kt": 454.0, "dest_x_nm": 0.0,
         "dest_y_nm": 40.0, "cooperative": False}]})
    run = nbs.run_bluesky(past, "MVP", max_minutes=15.0)
    (end,) = run.report["arrived_past_route_end"]
    assert end["id"] == "A" and end["distance_nm"] > 2.0
    assert run.metrics.all_arrived and run.metrics.arrival_time_min["A"] == pytest.approx(end["t_s"] / 60.0)
    assert run.report["simulated_s"] < 11.0 * 60.0  # N home at 10.3 min: the run ended then
