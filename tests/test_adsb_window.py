"""nftorch.adsb.day: a recorded window as one scenario with entries (issue 36, ``import-adsb --from --to``).

Synthetic recordings from test_adsb's helpers: flights along geodesics through points of the
sector's plane, sampled every 10 s, at times relative to T0 = 2024-05-01T12:00Z.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("pyproj")

from cli_helpers import one_error_line  # noqa: E402
from test_adsb import CENTER, T0, angle_diff, flight, recording  # noqa: E402

from nftorch import cli, load_scenario  # noqa: E402
from nftorch.adsb.importer import import_adsb_window, import_adsb_window_by_level  # noqa: E402
from nftorch.adsb.snapshot import ADSBWarning  # noqa: E402
from nftorch.errors import ConfigError  # noqa: E402
from nftorch.io import read_trajectory_csv  # noqa: E402

FROM, TO = "2024-05-01T12:00", "2024-05-01T12:30"
NAME = "rec-20240501T1200Z-1230Z"


def window(tmp_path, path, start=FROM, end=TO, **kw):
    kw.setdefault("center", CENTER)
    kw.setdefault("radius_nm", 100.0)
    return import_adsb_window(path, start, end, tmp_path / "out", **kw)


def test_each_flight_enters_where_and_when_it_entered(tmp_path) -> None:
    # AAA001 is in the air at T1; BBB002 is at (0, 130) at T0, but its recording starts 10 min later, at (0, 60), flying south
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, minutes=(-5.0, 60.0)),
                     flight("bbb002", 0.0, 130.0, 180.0, speed_kt=420.0, minutes=(10.0, 60.0)))
    win = window(tmp_path, path)
    sc = win.scenario
    assert sc.name == NAME and sc.ids == ("AAA001", "BBB002") and sc.has_entries
    a, b = sc.aircraft
    assert a.enter_min == 0.0 and (a.x_nm, a.y_nm) == pytest.approx((-40.0, 0.0), abs=1e-3)
    assert b.enter_min == pytest.approx(10.0) and (b.x_nm, b.y_nm) == pytest.approx((0.0, 60.0), abs=1e-3)
    assert angle_diff(b.heading_deg, 270.0) == pytest.approx(0.0, abs=1e-3)
    # AAA001 (8 nm/min east) has its protected disc leave the 100 nm workspace at x = 97.5 nm, after
    # 17.19 min: its destination is its last grid time inside, 17.1 min; BBB002 (7 nm/min south) is still
    # flying at T2, 20 min after its entry: its destination is where it was then
    assert [f.reason for f in win.flights] == ["left workspace", "window ends"]
    assert win.flights[0].destination_min == pytest.approx(17.1)
    assert (a.dest_x_nm, a.dest_y_nm) == pytest.approx((-40.0 + 8.0 * 17.1, 0.0), abs=1e-3)
    assert (b.dest_x_nm, b.dest_y_nm) == pytest.approx((0.0, 60.0 - 140.0), abs=1e-3)
    assert win.flights[1].destination_min == pytest.approx(30.0)
    assert load_scenario(win.paths["scenario"]) == sc


def test_a_climbing_flight_enters_at_its_level_off_and_a_descending_one_leaves_the_layer(tmp_path) -> None:
    def climb(t):  # in the layer at T1 (FL340), climbing 2000 ft/min, level at FL370 from 1.5 min on
        return np.minimum(34000.0 + 2000.0 * t / 60.0, 37000.0)

    def climb_rate(t):
        return np.where(34000.0 + 2000.0 * t / 60.0 < 37000.0, 2000.0, 0.0)

    def descend(t):  # level until 5 min, then 2000 ft/min down: below FL340 - 200 ft after 6 min
        return np.where(t < 300.0, 35000.0, 35000.0 - 2000.0 * (t - 300.0) / 60.0)

    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, alt_ft=climb, vrate=climb_rate),
                     flight("bbb002", 0.0, 40.0, 180.0, alt_ft=descend,
                            vrate=lambda t: np.where(t < 300.0, 0.0, -2000.0)))
    win = window(tmp_path, path)
    assert win.scenario.ids == ("BBB002", "AAA001")  # in order of entry
    b, a = win.scenario.aircraft
    # at 1.4 min the rate between its samples is 800 ft/min: it enters at its level-off, 1.5 min
    assert a.enter_min == pytest.approx(1.5) and win.flights[1].altitude_ft == pytest.approx(37000.0)
    # BBB002 leaves the band (FL340 - 200 ft) 36 s after it starts down at 5 min
    assert win.flights[0].reason == "left layer"
    assert win.flights[0].destination_min == pytest.approx(5.6)
    assert b.enter_min == 0.0


def test_a_flight_that_leaves_the_layer_and_comes_back_is_one_aircraft_per_stay(tmp_path) -> None:
    def dip(t):  # out of the layer (FL300) between 5 and 12 min
        return np.where((t > 300.0) & (t < 720.0), 30000.0, 36000.0)

    path = recording(tmp_path, flight("aaa001", -60.0, 0.0, alt_ft=dip))
    win = window(tmp_path, path)
    assert win.scenario.ids == ("AAA001", "AAA001-2")
    first, second = win.flights
    assert first.reason == "left layer" and first.destination_min == pytest.approx(5.0)
    assert second.enter_min == pytest.approx(12.0)


def test_a_stay_shorter_than_a_minute_is_left_out(tmp_path) -> None:
    # AAA001 flies out across the workspace's edge: inside for the window's first 34 s only
    path = recording(tmp_path, flight("aaa001", 93.0, 0.0, 90.0, minutes=(-5.0, 60.0)),
                     flight("bbb002", 0.0, 40.0, 180.0))
    assert window(tmp_path, path).scenario.ids == ("BBB002",)


def test_entries_overlapping_or_imminent_with_an_aircraft_in_the_air_are_dropped(tmp_path) -> None:
    # (a flight is at (x, y) at T0; its recording starts later.) CCC003 appears at 5 min 1 nm from
    # AAA001 (2000 ft above); DDD004 appears at 8 min 12 nm head-on of BBB002 (closing at 960 kt: 5 nm
    # apart 26 s later); EEE005 appears at 8 min far from everyone
    a = flight("aaa001", -40.0, 0.0, minutes=(-5.0, 60.0))
    c = flight("ccc003", -40.0, 1.0, 90.0, alt_ft=38000.0, minutes=(5.0, 60.0))
    b = flight("bbb002", 0.0, 60.0, 180.0, minutes=(-5.0, 60.0))
    d = flight("ddd004", 0.0, -80.0, 0.0, alt_ft=34000.0, minutes=(8.0, 60.0))
    e = flight("eee005", -114.0, -80.0, 90.0, minutes=(8.0, 60.0))
    path = recording(tmp_path, a, c, b, d, e)
    with pytest.warns(ADSBWarning) as caught:
        win = window(tmp_path, path, min_lead_min=1.0)
    assert win.scenario.ids == ("AAA001", "BBB002", "EEE005")
    text = " ".join(str(w.message) for w in caught)
    assert "CCC003" in text and "from AAA001 at its entry" in text
    assert "DDD004" in text and "from BBB002" in text and "after its entry" in text
    assert len(win.dropped) == 2


def test_the_recorded_tracks_and_metadata_are_written_beside_it(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0),
                     flight("bbb002", 0.0, 130.0, 180.0, speed_kt=420.0, minutes=(10.0, 60.0)))
    win = window(tmp_path, path)
    tracks = read_trajectory_csv(win.paths["recorded"])
    assert tracks["BBB002"][0, 0] == pytest.approx(10.0) and tracks["AAA001"][0, 0] == 0.0  # minutes from T1
    assert tracks["BBB002"][-1, 0] == pytest.approx(30.0)
    meta = json.loads(win.paths["metadata"].read_text())
    assert meta["time_utc"] == T0.isoformat() and meta["time_end_utc"] == (T0 + pd.Timedelta("30min")).isoformat()
    assert [f["enter_min"] for f in meta["aircraft"]] == [0.0, 10.0] and "horizon_min" not in meta
    assert win.most_in_the_air() == 2


def test_by_level_puts_each_level_apart(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, alt_ft=35000.0),
                     flight("bbb002", -40.0, 1.0, 90.0, alt_ft=37000.0))  # overlapping, 2000 ft apart
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        found = import_adsb_window_by_level(path, FROM, TO, tmp_path / "lv", center=CENTER, radius_nm=100.0,
                                            layer=(340, 380))
    assert not [w for w in caught if "dropped" in str(w.message)]  # each level is its own scenario
    assert sum("FL340 skipped" in str(w.message) for w in caught) == 1
    assert sorted(found) == [350, 370]
    assert found[350].scenario.ids == ("AAA001",) and found[370].scenario.ids == ("BBB002",)
    assert (tmp_path / "lv" / "fl370" / f"{NAME}.json").is_file()


def test_bad_windows_are_config_errors(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0))
    with pytest.raises(ConfigError, match="must be after"):
        window(tmp_path, path, TO, FROM)
    with pytest.raises(ConfigError, match="outside the recording"):
        window(tmp_path, path, "2030-01-01T00:00", "2030-01-01T01:00")
    with pytest.raises(ConfigError, match="expected one time"):
        window(tmp_path, path, "all", TO)


def test_cli_window(tmp_path, capsys) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0),
                     flight("bbb002", 0.0, 130.0, 180.0, speed_kt=420.0, minutes=(10.0, 60.0)))
    out = tmp_path / "scn"
    assert cli.main(["import-adsb", str(path), "--from", FROM, "--to", TO, "--out", str(out), "--center", "47", "8",
                     "--radius", "100"]) == 0
    printed = capsys.readouterr().out
    assert "2 aircraft entering between 2024-05-01T12:00:00Z and 2024-05-01T12:30:00Z" in printed
    assert "at most 2 in the air at once" in printed
    assert load_scenario(out / f"{NAME}.json").aircraft[1].enter_min == pytest.approx(10.0)
    for bad in (["--at", FROM, "--from", FROM, "--to", TO], ["--from", FROM], ["--to", TO], []):
        assert cli.main(["import-adsb", str(path), "--out", str(out)] + bad) == 2
        one_error_line(capsys.readouterr().err, "--at TIME", "--from T1", "--to T2")


def test_a_seeded_fraction_is_non_cooperative(tmp_path) -> None:
    flights = [flight(f"a{k:05d}", -60.0 + 12.0 * k, -40.0 + 8.0 * k, 90.0, minutes=(-5.0, 60.0)) for k in range(10)]
    path = recording(tmp_path, *flights)
    win = window(tmp_path, path, non_cooperative=0.2, seed=3)
    free = [a.id for a in win.scenario.aircraft if not a.cooperative]
    assert len(free) == 2 and win.scenario.name == NAME + "-nc20"
    assert free == [f.id for f in win.flights if not f.cooperative]
    again = window(tmp_path, path, non_cooperative=0.2, seed=3)
    other = window(tmp_path, path, non_cooperative=0.2, seed=4)
    assert [a.id for a in again.scenario.aircraft if not a.cooperative] == free
    assert [a.id for a in other.scenario.aircraft if not a.cooperative] != free
    assert json.loads(win.paths["metadata"].read_text())["non_cooperative"] == 0.2
    with pytest.raises(ConfigError, match="in \\[0, 1\\]"):
        window(tmp_path, path, non_cooperative=1.5)
