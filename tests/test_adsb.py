"""nftorch.adsb: scenarios from recorded ADS-B state vectors (issue 16).

Synthetic recordings with known geometry, written by the tests as CSV / Parquet: flights flown
along geodesics from points placed in the sector's plane, sampled every 10 s.
"""

from __future__ import annotations

import math
import socket
import warnings

import numpy as np
import pytest

pd = pytest.importorskip("pandas")
pyproj = pytest.importorskip("pyproj")

from cli_helpers import one_error_line  # noqa: E402

from nftorch import cli, load_scenario  # noqa: E402
from nftorch.adsb import _deps, import_adsb  # noqa: E402
from nftorch.adsb.project import SectorPlane, edge_scale_factor  # noqa: E402
from nftorch.adsb.snapshot import ADSBWarning  # noqa: E402
from nftorch.adsb.times import snapshot_times  # noqa: E402
from nftorch.errors import ConfigError, ScenarioError  # noqa: E402
from nftorch.io import read_trajectory_csv  # noqa: E402

CENTER = (47.0, 8.0)
PLANE = SectorPlane(*CENTER)
T0 = pd.Timestamp("2024-05-01T12:00:00Z")
GEOD = pyproj.Geod(ellps="WGS84")
NM = 1852.0


def latlon(x_nm: float, y_nm: float) -> tuple[float, float]:
    """The point ``hypot(x, y)`` nm from the centre at bearing ``atan2(x, y)`` (the definition of the
    azimuthal equidistant plane, computed on the ellipsoid without the projection under test)."""
    lon, lat, _ = GEOD.fwd(CENTER[1], CENTER[0], math.degrees(math.atan2(x_nm, y_nm)), math.hypot(x_nm, y_nm) * NM)
    return lat, lon


def flight(icao: str, x_nm: float, y_nm: float, track_deg: float | None = None, speed_kt: float = 480.0,
           alt_ft=36000.0, minutes: tuple[float, float] = (-5.0, 40.0), vrate=0.0,
           callsign: str | None = None, aim: tuple[float, float] = (0.0, 0.0)) -> pd.DataFrame:
    """State vectors of a flight that is at planar ``(x, y)`` at T0 with ``track`` (default: the
    geodesic through the planar point ``aim``, the centre: a straight radial line in the plane),
    flying a geodesic at constant ground speed, sampled every 10 s over ``minutes`` around T0."""
    lat0, lon0 = latlon(x_nm, y_nm)
    if track_deg is None:
        track_deg = GEOD.inv(lon0, lat0, *latlon(*aim)[::-1])[0] % 360.0
    t = np.arange(minutes[0] * 60.0, minutes[1] * 60.0 + 1e-9, 10.0)
    dist = speed_kt * NM / 3600.0 * t
    lon, lat, back = GEOD.fwd(np.full(t.shape, float(lon0)), np.full(t.shape, float(lat0)),
                              np.where(dist >= 0, track_deg, track_deg + 180.0), np.abs(dist))
    track = np.where(dist >= 0, np.asarray(back) + 180.0, np.asarray(back)) % 360.0
    alt = alt_ft(t) if callable(alt_ft) else np.full(t.shape, float(alt_ft))
    vr = vrate(t) if callable(vrate) else np.full(t.shape, float(vrate))
    return pd.DataFrame({
        "timestamp": [(T0 + pd.Timedelta(seconds=float(s))).isoformat() for s in t],
        "icao24": icao, "callsign": callsign or icao.upper(), "latitude": lat, "longitude": lon,
        "altitude": alt, "groundspeed": speed_kt, "track": track, "vertical_rate": vr})


def recording(tmp_path, *flights: pd.DataFrame, name: str = "rec.csv"):
    frame = pd.concat(flights, ignore_index=True)
    path = tmp_path / name
    if name.endswith(".parquet"):
        frame.to_parquet(path)
    else:
        frame.to_csv(path, index=False)
    return path


def angle_diff(a, b):
    """``a - b`` wrapped to [-180, 180) degrees."""
    return (np.asarray(a, float) - np.asarray(b, float) + 180.0) % 360.0 - 180.0


def one(tmp_path, path, **kw):
    kw.setdefault("center", CENTER)
    kw.setdefault("radius_nm", 100.0)
    kw.setdefault("horizon_min", 10.0)
    snaps = import_adsb(path, T0, tmp_path / "out", **kw)
    assert len(snaps) == 1
    return snaps[0]


# ------------------------------------------------------------------------------- projection
def test_projection_keeps_distances_and_bearings_from_the_centre() -> None:
    for dist_nm, az in ((30.0, 0.0), (60.0, 90.0), (90.0, 225.0), (100.0, 300.0)):
        lon, lat, _ = GEOD.fwd(CENTER[1], CENTER[0], az, dist_nm * NM)
        x, y = PLANE.xy_nm(lat, lon)
        assert PLANE.latlon(x, y) == pytest.approx((lat, lon), abs=1e-9)
        assert float(x) == pytest.approx(dist_nm * math.sin(math.radians(az)), abs=1e-6)
        assert float(y) == pytest.approx(dist_nm * math.cos(math.radians(az)), abs=1e-6)
    # by hand: one degree of latitude north of 47 N is 111.2 km of meridian = 60.04 nm
    x, y = PLANE.xy_nm(CENTER[0] + 1.0, CENTER[1])
    assert abs(float(x)) < 1e-9 and float(y) == pytest.approx(111_200.0 / NM, abs=0.05)


def test_edge_distortion_is_the_spherical_scale_factor() -> None:
    for r_nm in (100.0, 300.0):
        lo, hi = edge_scale_factor(PLANE, r_nm)
        rho = r_nm * NM / 6_371_000.0
        assert lo == pytest.approx(rho / math.sin(rho), rel=2e-5) and hi == pytest.approx(lo, rel=1e-5)
    assert edge_scale_factor(PLANE, 100.0)[1] < 1.0002


def test_heading_from_track_at_the_centre_and_with_meridian_convergence() -> None:
    h = PLANE.heading_deg([CENTER[0]] * 4, [CENTER[1]] * 4, [0.0, 90.0, 180.0, 270.0])
    np.testing.assert_allclose(angle_diff(h, [90.0, 0.0, 270.0, 180.0]), 0.0, atol=1e-6)
    # 100 nm east of the centre true north is turned by the meridian convergence (~dlon sin(lat))
    lat, lon = PLANE.latlon(100.0, 0.0)
    h_north = float(PLANE.heading_deg(lat, lon, 0.0))
    dlon = float(lon) - CENTER[1]
    assert h_north - 90.0 == pytest.approx(dlon * math.sin(math.radians(CENTER[0])), abs=0.05)
    assert h_north - 90.0 > 1.5
    # and it is the direction the projected positions move in
    lon2, lat2, _ = GEOD.fwd(float(lon), float(lat), 0.0, 2000.0)
    x1, y1 = PLANE.xy_nm(lat, lon)
    x2, y2 = PLANE.xy_nm(lat2, lon2)
    assert math.degrees(math.atan2(y2 - y1, x2 - x1)) == pytest.approx(h_north, abs=0.01)
    assert angle_diff(PLANE.track_deg(100.0, 0.0, h_north), 0.0) == pytest.approx(0.0, abs=1e-6)


# --------------------------------------------------------------------------------- snapshot
def test_start_and_destination_after_the_horizon(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0),
                     flight("aaa002", 0.0, 30.0, speed_kt=420.0, alt_ft=35000.0))
    snap = one(tmp_path, path)
    sc = snap.scenario
    assert sc.ids == ("AAA001", "AAA002")
    a, b = sc.aircraft
    # AAA001 flies east along the x axis (a geodesic through the centre is a straight radial line)
    assert (a.x_nm, a.y_nm) == pytest.approx((-40.0, 0.0), abs=1e-4)
    assert angle_diff(a.heading_deg, 0.0) == pytest.approx(0.0, abs=1e-3) and a.speed_kt == pytest.approx(480.0)
    # 10 min at 480 kt = 80 nm on: destination (40, 0), still heading east there
    assert (a.dest_x_nm, a.dest_y_nm) == pytest.approx((40.0, 0.0), abs=1e-3)
    assert angle_diff(a.dest_heading_deg, 0.0) == pytest.approx(0.0, abs=1e-3)
    assert (b.x_nm, b.y_nm, b.heading_deg) == pytest.approx((0.0, 30.0, 270.0), abs=1e-3)
    assert (b.dest_x_nm, b.dest_y_nm) == pytest.approx((0.0, 30.0 - 70.0), abs=1e-3)
    assert [f.destination_reason for f in snap.flights] == ["horizon", "horizon"]
    assert sc.workspace_radius_nm == 100.0 and sc.speed_limits_kt == (366.0, 540.0)
    assert load_scenario(snap.paths["scenario"]) == sc


def test_recorded_trajectory_is_written_beside_the_scenario(tmp_path) -> None:
    snap = one(tmp_path, recording(tmp_path, flight("aaa001", -40.0, 0.0), flight("bbb002", 0.0, 40.0)))
    path = snap.paths["recorded"]
    assert path.parent == snap.paths["scenario"].parent and path.name.endswith(".recorded.csv")
    lines = path.read_text().splitlines()
    assert lines[0] == "t_min,id,x_nm,y_nm,heading_deg,speed_kt"
    rows = [line.split(",") for line in lines[1:]]
    assert [r[1] for r in rows[:4]] == ["AAA001", "BBB002", "AAA001", "BBB002"]  # by time, then aircraft
    assert all(float(a[0]) <= float(b[0]) for a, b in zip(rows, rows[1:]))
    track = read_trajectory_csv(path)["AAA001"]
    track[:, 3] = angle_diff(track[:, 3], 0.0)
    assert track[0] == pytest.approx([0.0, -40.0, 0.0, 0.0, 480.0], abs=1e-4)
    assert track[-1] == pytest.approx([10.0, 40.0, 0.0, 0.0, 480.0], abs=1e-3)
    assert np.all(np.diff(track[:, 0]) > 0) and len(track) == 61  # every 10 s for 10 min
    # the x coordinate moves 8 nm a minute, as flown
    np.testing.assert_allclose(track[:, 1], -40.0 + 8.0 * track[:, 0], atol=1e-3)


def test_without_the_replay_only_the_scenario_and_its_metadata_are_written(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0), flight("bbb002", 0.0, 40.0))
    snap = one(tmp_path, path, write_recorded=False)
    assert "recorded" not in snap.paths and snap.recorded  # still returned, not written
    assert sorted(f.name for f in (tmp_path / "out").iterdir()) == ["rec-20240501T1200Z.adsb.json",
                                                                    "rec-20240501T1200Z.json"]


def test_unix_seconds_and_no_optional_columns(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0), flight("bbb002", 0.0, 40.0))
    frame = pd.read_csv(path).drop(columns=["callsign", "vertical_rate"])
    frame["timestamp"] = pd.to_datetime(frame["timestamp"]).astype("int64") / 1e9
    frame.to_csv(path, index=False)
    sc = one(tmp_path, path).scenario
    assert sc.ids == ("aaa001", "bbb002")  # no callsign: the icao24
    assert (sc.aircraft[0].dest_x_nm, sc.aircraft[0].dest_y_nm) == pytest.approx((40.0, 0.0), abs=1e-3)


def test_parquet_gives_the_same_scenario(tmp_path) -> None:
    pytest.importorskip("pyarrow")
    fl = (flight("aaa001", -40.0, 0.0, 90.0), flight("aaa002", 10.0, 30.0, 200.0, 400.0))
    a = one(tmp_path, recording(tmp_path, *fl))
    b = one(tmp_path, recording(tmp_path, *fl, name="rec.parquet"))
    assert a.scenario.ids == b.scenario.ids
    for x, y in zip(a.scenario.aircraft, b.scenario.aircraft):  # CSV text keeps ~15 digits
        assert list(x.to_dict().values())[1:] == pytest.approx(list(y.to_dict().values())[1:], abs=1e-9)


def test_only_level_flights_inside_the_layer_and_workspace(tmp_path) -> None:
    path = recording(
        tmp_path,
        flight("lev360", -40.0, 0.0, 90.0, alt_ft=36000.0),
        flight("lev330", -40.0, 20.0, 90.0, alt_ft=33000.0),          # below FL340
        flight("lev400", -40.0, -20.0, 90.0, alt_ft=40000.0),         # above FL380
        flight("clb360", 0.0, 40.0, 180.0, alt_ft=36000.0, vrate=1500.0),   # climbing through
        flight("edge00", 99.0, 0.0, 0.0, alt_ft=36000.0),            # disc not inside 100 nm
        flight("fl3380", 0.0, -40.0, 0.0, alt_ft=33850.0))            # FL340 held 150 ft low
    snap = one(tmp_path, path)
    assert snap.scenario.ids == ("FL3380", "LEV360")


def test_level_flight_from_altitudes_without_vertical_rate(tmp_path) -> None:
    climbing = flight("clb360", 0.0, 40.0, 180.0, alt_ft=lambda t: 36000.0 + 25.0 * t)  # 1500 ft/min
    path = recording(tmp_path, flight("lev360", -40.0, 0.0, 90.0), climbing)
    frame = pd.read_csv(path).drop(columns=["vertical_rate"])
    frame.to_csv(path, index=False)
    assert one(tmp_path, path).scenario.ids == ("LEV360",)


def test_destination_where_the_flight_leaves_the_layer_or_workspace(tmp_path) -> None:
    descent = flight("dsc001", -40.0, 0.0, alt_ft=lambda t: np.where(t < 180.0, 36000.0, 36000.0 - 20.0 * (t - 180.0)))
    leaving = flight("out001", 60.0, 10.0, 90.0)  # reaches x = 97.5 nm after ~4.6 min
    snap = one(tmp_path, recording(tmp_path, descent, leaving))
    d, o = snap.scenario.aircraft
    info = {f.id: f for f in snap.flights}
    # level to 3 min, then 1200 ft/min down: the band's floor 33800 ft is reached at 290 s, left after it
    assert info["DSC001"].destination_reason == "left layer"
    assert info["DSC001"].destination_min == pytest.approx(290 / 60.0, abs=1e-4)  # at 33800 ft: 110 s at 1200 ft/min
    assert d.dest_x_nm == pytest.approx(-40.0 + 8.0 * info["DSC001"].destination_min, abs=1e-3)
    assert info["OUT001"].destination_reason == "left workspace"
    assert math.hypot(o.dest_x_nm, o.dest_y_nm) < 100.0 - 2.5
    assert math.hypot(o.dest_x_nm, o.dest_y_nm) > 100.0 - 2.5 - 8.0 / 6.0 - 1e-6  # the last sample inside


def test_overlapping_aircraft_are_dropped_with_a_warning_naming_them(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0, alt_ft=35000.0),
                     flight("bbb002", -40.0, 1.5, 90.0, alt_ft=36000.0),
                     flight("ccc003", 20.0, 30.0, 180.0))
    with pytest.warns(ADSBWarning, match=r"dropped 1 aircraft .*BBB002 \(1\.50 nm from AAA001; 36000 ft vs 35000 ft\)"):
        snap = one(tmp_path, path)
    assert snap.scenario.ids == ("AAA001", "CCC003")
    assert snap.dropped and "BBB002" in snap.dropped[0]
    assert "BBB002" in snap.paths["metadata"].read_text()


def _head_on(gap_nm: float) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Two flights head-on at 480 kt along y = 0 (closing at 16 nm/min), ``gap_nm`` apart at T0,
    1000 ft apart vertically."""
    return (flight("aaa001", -gap_nm / 2, 0.0, 90.0, alt_ft=35000.0),
            flight("bbb002", gap_nm / 2, 0.0, 270.0, alt_ft=36000.0))


def test_a_pair_that_loses_separation_within_the_min_lead_is_dropped_with_a_warning(tmp_path) -> None:
    # 12 nm apart, within 5 nm after (12 - 5) / 16 = 0.44 min: flattened, no turn avoids it
    path = recording(tmp_path, *_head_on(12.0), flight("ccc003", 20.0, 30.0, 180.0))
    with pytest.warns(ADSBWarning, match=r"dropped 1 aircraft whose recorded positions come within 5 nm of "
                                         r"another's in the first 1 min .*BBB002 \(0\.\d\d nm from AAA001 at "
                                         r"0\.7\d min; 36000 ft vs 35000 ft\)"):
        snap = one(tmp_path, path)
    assert snap.scenario.ids == ("AAA001", "CCC003")
    assert "BBB002" in snap.dropped[0] and '"min_lead_min": 1.0' in snap.paths["metadata"].read_text()


def test_min_lead_zero_keeps_the_pair_and_a_later_conflict_is_kept(tmp_path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", ADSBWarning)
        kept = one(tmp_path, recording(tmp_path, *_head_on(12.0)), min_lead_min=0.0)
        later = one(tmp_path, recording(tmp_path, *_head_on(40.0), name="later.csv"))  # 5 nm at 2.2 min
    assert kept.scenario.ids == ("AAA001", "BBB002") and later.scenario.ids == ("AAA001", "BBB002")


@pytest.mark.parametrize("bad", [-1.0, float("nan")])
def test_min_lead_is_validated(tmp_path, bad) -> None:
    with pytest.raises(ConfigError, match="min lead must be a number of minutes >= 0"):
        one(tmp_path, recording(tmp_path, *_head_on(40.0)), min_lead_min=bad)


def test_a_frozen_position_is_dropped_with_a_warning(tmp_path) -> None:
    frozen = flight("frz001", 20.0, 30.0, 180.0)
    frozen[["latitude", "longitude"]] = frozen[["latitude", "longitude"]].iloc[0].to_numpy()
    with pytest.warns(ADSBWarning, match=r"FRZ001 \(inconsistent recording: positions move at 0 kt"):
        snap = one(tmp_path, recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0), frozen))
    assert snap.scenario.ids == ("AAA001",)


def test_speeds_outside_the_envelope_widen_it(tmp_path) -> None:
    snap = one(tmp_path, recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0, 340.5),
                                   flight("bbb002", 0.0, 40.0, 180.0, 551.2)))
    assert snap.scenario.speed_limits_kt == (340.0, 552.0) and snap.envelope_widened
    assert [a.speed_kt for a in snap.scenario.aircraft] == pytest.approx([340.5, 551.2])


def test_ids_fall_back_to_icao24_for_duplicate_callsigns(tmp_path) -> None:
    snap = one(tmp_path, recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0, callsign="SWR1"),
                                   flight("bbb002", 0.0, 40.0, 180.0, callsign="SWR1")))
    assert snap.scenario.ids == ("aaa001", "bbb002")


# --------------------------------------------------------------------------------- --at times
def test_snapshot_times() -> None:
    span = (pd.Timestamp("2024-05-01T05:20Z"), pd.Timestamp("2024-05-01T08:10Z"))
    assert snapshot_times("2024-05-01T06:00", span) == [pd.Timestamp("2024-05-01T06:00Z")]
    assert snapshot_times("2024-05-01T08:00+02:00", span) == [pd.Timestamp("2024-05-01T06:00Z")]
    got = snapshot_times("2024-05-01T06:00/2024-05-01T07:00/30min", span)
    assert got == [pd.Timestamp(f"2024-05-01T{s}Z") for s in ("06:00", "06:30", "07:00")]
    assert snapshot_times("all", span) == [pd.Timestamp(f"2024-05-01T0{h}:00Z") for h in (6, 7, 8)]
    assert len(snapshot_times("all/20min", span)) == 7
    # a time of day is on the recording's day (pandas alone would put it on today's)
    assert snapshot_times("06:00", span) == snapshot_times("06:00Z", span) == [pd.Timestamp("2024-05-01T06:00Z")]
    assert snapshot_times("06:00/07:00/1h", span) == [pd.Timestamp(f"2024-05-01T0{h}:00Z") for h in (6, 7)]
    with pytest.raises(ConfigError, match="more than one day"):
        snapshot_times("06:00", (span[0], pd.Timestamp("2024-05-02T01:00Z")))
    for bad, words in (("noon", "not a time"), ("2024-05-01T06:00/2024-05-01T07:00/soon", "not a positive duration"),
                       ("2024-05-01T07:00/2024-05-01T06:00/1h", "ends before it starts"), ("a/b", "expected")):
        with pytest.raises(ConfigError, match=words):
            snapshot_times(bad, span)


def test_a_range_skips_empty_times_with_a_warning(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0, minutes=(-5.0, 12.0)),
                     flight("bbb002", -60.0, 0.0, 90.0, minutes=(-5.0, 40.0), alt_ft=30000.0))
    with pytest.warns(ADSBWarning, match="at 1 of 2 times"):
        snaps = import_adsb(path, "2024-05-01T12:00/2024-05-01T12:20/20min", tmp_path / "out", center=CENTER)
    assert [s.scenario.name for s in snaps] == ["rec-20240501T1200Z"]


# ----------------------------------------------------------------------------------- errors
def test_missing_columns_name_the_file_and_columns(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0))
    pd.read_csv(path).drop(columns=["track", "groundspeed"]).to_csv(path, index=False)
    with pytest.raises(ScenarioError, match=r"rec\.csv: missing column\(s\) groundspeed, track"):
        one(tmp_path, path)


def test_unparsable_time_names_the_line_and_flight(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0), flight("bbb002", 0.0, 40.0, 180.0))
    frame = pd.read_csv(path)
    frame.loc[300, "timestamp"] = "yesterday noon"
    frame.to_csv(path, index=False)
    with pytest.raises(ScenarioError, match=rf"rec\.csv:302 \(flight {frame.icao24[300]}\): timestamp 'yesterday noon' is not a time"):
        one(tmp_path, path)


def test_nan_position_names_the_line_and_flight(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0), flight("bbb002", 0.0, 40.0, 180.0))
    frame = pd.read_csv(path)
    frame.loc[280, "longitude"] = np.nan
    frame.to_csv(path, index=False)
    with pytest.raises(ScenarioError, match=r"rec\.csv:282 \(flight bbb002\): longitude is .*not a finite number \(a NaN position\)"):
        one(tmp_path, path)


def test_time_outside_the_recording(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0))
    with pytest.raises(ScenarioError, match=r"rec\.csv: time 2024-05-02T12:00:00Z is outside the recording "
                                            r"\(2024-05-01T11:55:00Z to 2024-05-01T12:40:00Z\)"):
        import_adsb(path, "2024-05-02T12:00", tmp_path / "out", center=CENTER)


def test_a_layer_with_no_aircraft(tmp_path) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0))
    with pytest.raises(ScenarioError, match=r"rec\.csv: no aircraft at 2024-05-01T12:00:00Z in level flight in FL200-FL250"):
        one(tmp_path, path, layer=(200, 250))


# -------------------------------------------------------------------------------------- CLI
#: the subcommand is one entry of nftorch/cli.py's COMMANDS, a file several changes share
needs_subcommand = pytest.mark.skipif("import-adsb" not in cli.COMMANDS,
                                      reason="nftorch/cli.py has no import-adsb entry in this tree")


@needs_subcommand
def test_cli_import_then_scenario_loads(tmp_path, capsys) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0), flight("bbb002", 0.0, 40.0, 180.0))
    out = tmp_path / "scn"
    rc = cli.main(["import-adsb", str(path), "--at", "2024-05-01T12:00", "--out", str(out), "--center", "47", "8",
                   "--layer", "340", "380", "--radius", "100", "--horizon", "10"])
    assert rc == 0
    assert "2 aircraft" in capsys.readouterr().out
    sc = load_scenario(out / "rec-20240501T1200Z.json")
    assert sc.n_aircraft == 2 and (out / "rec-20240501T1200Z.recorded.csv").is_file()


@needs_subcommand
def test_cli_bad_input_is_one_error_line(tmp_path, capsys) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0))
    assert cli.main(["import-adsb", str(path), "--at", "2030-01-01T00:00", "--out", str(tmp_path / "o")]) == 2
    one_error_line(capsys.readouterr().err, "rec.csv", "outside the recording")
    assert cli.main(["import-adsb", str(tmp_path / "none.csv"), "--at", "all", "--out", str(tmp_path / "o")]) == 2
    one_error_line(capsys.readouterr().err, "none.csv", "no such file")


def test_import_without_the_extra_names_it(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(_deps, "find_spec", lambda name: None if name in ("pandas", "pyproj", "traffic") else 1)
    with pytest.raises(ConfigError, match=r'needs the optional dependencies pandas, pyproj: pip install -e "\.\[traffic\]"'):
        import_adsb("switzerland", "all", tmp_path)


@needs_subcommand
def test_cli_without_the_extra_names_it(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(_deps, "find_spec", lambda name: None if name in ("pandas", "pyproj", "traffic") else 1)
    rc = cli.main(["import-adsb", "switzerland", "--at", "all", "--out", str(tmp_path / "o")])
    assert rc == 2
    one_error_line(capsys.readouterr().err, 'pip install -e ".[traffic]"', "pandas, pyproj")


@needs_subcommand
def test_cli_overlap_warning_is_printed(tmp_path, capsys) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0), flight("bbb002", -40.0, 1.0, 90.0, alt_ft=37000.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the command reports the warning itself
        assert cli.main(["import-adsb", str(path), "--at", "2024-05-01T12:00", "--out", str(tmp_path / "o"),
                         "--center", "47", "8"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nftorch: warning:") and "BBB002" in err[0]


# ------------------------------------------------------------------------- a traffic sample
def test_traffic_sample_loads_offline(tmp_path, monkeypatch) -> None:
    pytest.importorskip("traffic")

    def no_network(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args!r:.80}")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ADSBWarning)
        snaps = import_adsb("switzerland", "2018-08-01T10:00", tmp_path, horizon_min=30.0)
    sc = snaps[0].scenario
    assert sc.name == "switzerland-20180801T1000Z" and sc.n_aircraft >= 10
    tracks = read_trajectory_csv(snaps[0].paths["recorded"])
    assert set(tracks) == set(sc.ids)
    for ac in sc.aircraft:  # the recorded track starts at the scenario's start and ends at its destination
        assert tracks[ac.id][0, 1:3] == pytest.approx([ac.x_nm, ac.y_nm], abs=1e-3)
        assert tracks[ac.id][-1, 1:3] == pytest.approx([ac.dest_x_nm, ac.dest_y_nm], abs=1e-3)


def test_by_level_puts_each_flight_level_in_a_folder_of_its_own(tmp_path) -> None:
    from nftorch.adsb.importer import import_adsb_by_level

    # a head-on pair 1000 ft apart (vertically separated) and a third aircraft on the upper level
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0, alt_ft=34000.0),
                     flight("bbb002", 40.0, 0.0, 270.0, alt_ft=35000.0),
                     flight("ccc003", 0.0, 40.0, 180.0, alt_ft=35050.0),
                     flight("ddd004", 0.0, -40.0, 0.0, alt_ft=35500.0))  # between levels: in neither
    flat = one(tmp_path, path)
    assert flat.scenario.n_aircraft == 4
    with pytest.warns(ADSBWarning, match="FL360 skipped: .*no aircraft"):
        by_level = import_adsb_by_level(path, T0, tmp_path / "lv", layer=(340, 360), center=CENTER,
                                        radius_nm=100.0, horizon_min=10.0)
    assert sorted(by_level) == [340, 350]
    assert [a.id for a in by_level[340][0].scenario.aircraft] == ["AAA001"]
    assert sorted(a.id for a in by_level[350][0].scenario.aircraft) == ["BBB002", "CCC003"]
    assert (tmp_path / "lv" / "fl350" / "rec-20240501T1200Z.json").is_file()
    # the same plane as the flattened import: positions agree
    flat_a = next(a for a in flat.scenario.aircraft if a.id == "AAA001")
    assert by_level[340][0].scenario.aircraft[0].x_nm == pytest.approx(flat_a.x_nm, abs=1e-9)
    with pytest.raises(ConfigError, match="FL_LO <= FL_HI"):
        import_adsb_by_level(path, T0, tmp_path / "bad", layer=(350, 340), center=CENTER)
    with pytest.raises(ScenarioError, match="no aircraft on any flight level of FL200-FL250"), \
            pytest.warns(ADSBWarning, match="FL2[0-5]0 skipped"):
        import_adsb_by_level(path, T0, tmp_path / "none", layer=(200, 250), center=CENTER, radius_nm=100.0)


@needs_subcommand
def test_cli_by_level(tmp_path, capsys) -> None:
    path = recording(tmp_path, flight("aaa001", -40.0, 0.0, 90.0, alt_ft=34000.0),
                     flight("bbb002", 40.0, 0.0, 270.0, alt_ft=35000.0))
    rc = cli.main(["import-adsb", str(path), "--at", "2024-05-01T12:00", "--out", str(tmp_path / "scn"), "--center",
                   "47", "8", "--layer", "340", "350", "--radius", "100", "--horizon", "10", "--by-level"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "2 scenario(s) on 2 flight levels (FL340, FL350)" in out
    assert load_scenario(tmp_path / "scn" / "fl350" / "rec-20240501T1200Z.json").n_aircraft == 1
