"""nftorch.bsky.scn_import (``nftorch import-scn``) and nftorch.bsky.super (``super-N``), issue 37.

No BlueSky needed: the files are written by the tests or by ``export-scn``; distances are checked
against great circles on BlueSky's sphere (6371 km)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import warnings

import pytest
from cli_helpers import one_error_line

from nftorch import Scenario, cli, load_scenario, resolve_scenario
from nftorch.bsky import export_scn
from nftorch.bsky.mapping import (KTS_MS, R_EARTH_M, BlueSkyMapping, cas_to_tas_kt, mach_to_tas_kt,
                                  mapping_error_bounds)
from nftorch.bsky.scn_import import NoTrafficError, ScnPlane, parse_speed, scn_scenario, split_args
from nftorch.errors import ScenarioError

NM_M = 1852.0


def _write(tmp_path, text: str, name: str = "t.scn"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _import(path, **options):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = scn_scenario(path, **options)
    assert not caught, [str(w.message) for w in caught]
    return result


def _great_circle_nm(lat1, lon1, lat2, lon2) -> float:
    p1, p2, dl = math.radians(lat1), math.radians(lat2), math.radians(lon2 - lon1)
    c = math.sin(p1) * math.sin(p2) + math.cos(p1) * math.cos(p2) * math.cos(dl)
    return R_EARTH_M * math.acos(max(-1.0, min(1.0, c))) / NM_M


# ------------------------------------------------------------------------------ round trip
def _mixed_scenario() -> Scenario:
    base = resolve_scenario("traffic-8-s3")
    acs = list(base.aircraft)
    acs[2] = dataclasses.replace(acs[2], radius_nm=3.0, heading_deg=acs[2].heading_deg + 20.0)
    return Scenario("mixed", base.workspace_radius_nm, tuple(acs))


def _entries_scenario() -> Scenario:
    """traffic-8-s3 with aircraft entering over time (on nftorch's 0.1 min grid and off it) and two
    non-cooperative ones, one of them entering late."""
    base = resolve_scenario("traffic-8-s3")
    acs = list(base.aircraft)
    acs[1] = dataclasses.replace(acs[1], enter_min=2.0)
    acs[3] = dataclasses.replace(acs[3], enter_min=75.3567, cooperative=False)
    acs[5] = dataclasses.replace(acs[5], cooperative=False)
    acs[6] = dataclasses.replace(acs[6], enter_min=2.0)
    return Scenario("entries", base.workspace_radius_nm, tuple(acs))


_BUILT = {"mixed": _mixed_scenario, "entries": _entries_scenario}


@pytest.mark.parametrize("spec, level", [("traffic-8-s3", 330), ("mixed", 350), ("super-12", 200), ("entries", 330)])
def test_export_then_import_gives_back_the_scenario(tmp_path, spec, level):
    original = _BUILT[spec]() if spec in _BUILT else resolve_scenario(spec)
    scn = export_scn(original, tmp_path / "x.scn", mapping=BlueSkyMapping(flight_level=level))
    assert cli.main(["import-scn", str(scn), "--out", str(tmp_path / "in")]) == 0
    back = load_scenario(tmp_path / "in" / f"{original.name}.json")
    lo, hi = mapping_error_bounds(original.workspace_radius_nm)
    assert back.name == original.name and back.speed_limits_kt == original.speed_limits_kt
    assert back.workspace_radius_nm == original.workspace_radius_nm
    # in creation order: the file's time stamps sort the late ones after those at t = 0, as BlueSky does
    in_order = sorted(original.aircraft, key=lambda a: a.enter_min)
    assert [a.id.upper() for a in in_order] == list(back.ids)
    for a, b in zip(in_order, back.aircraft):
        for (x, y), (bx, by) in (((a.x_nm, a.y_nm), (b.x_nm, b.y_nm)),
                                 ((a.dest_x_nm, a.dest_y_nm), (b.dest_x_nm, b.dest_y_nm))):
            assert math.hypot(bx - x, by - y) <= (hi - lo) * math.hypot(x, y) + 1e-6
        assert abs((b.heading_deg - a.heading_deg + 180.0) % 360.0 - 180.0) < 1e-5
        assert abs((b.dest_heading_deg - a.dest_heading_deg + 180.0) % 360.0 - 180.0) < 1e-5
        assert b.speed_kt == pytest.approx(a.speed_kt, abs=1e-3)
        assert b.radius_nm == a.radius_nm
        assert b.enter_min == pytest.approx(a.enter_min, abs=0.005 / 60.0)  # time stamps to 0.01 s
        assert b.cooperative == a.cooperative
    if spec == "entries":  # the entries are under their time stamps, RESOOFF with the aircraft it names
        lines = scn.read_text().splitlines()
        assert "00:02:00.00>CRE" in "\n".join(lines) and "01:15:21.40>RESOOFF" in "\n".join(lines)
        assert sum(line.endswith(">RESOOFF " + original.aircraft[5].id.upper()) for line in lines) == 1


def test_super_n_is_bluesky_syn_super(tmp_path):
    """SYN SUPER N (bluesky/plugins/synthetic.py gensuper): lat -0.5 cos a, lon 0.5 sin a, compass
    heading 360 - 360 k / N, FL200, CAS 200 m/s; exported at FL200 the file says exactly that."""
    n = 8
    sc = resolve_scenario(f"super-{n}")
    assert sc.name == "super-8" and sc.ids == tuple(f"SUP{k}" for k in range(n))
    text = (export_scn(sc, tmp_path / "s.scn", mapping=BlueSkyMapping(flight_level=200))).read_text()
    cre = [line.split(">", 1)[1].split() for line in text.splitlines() if ">CRE " in line]
    assert len(cre) == n
    for k, (_, cs, _, lat, lon, hdg, fl, cas) in enumerate(cre):
        a = 2.0 * math.pi * k / n
        assert cs == f"SUP{k}" and fl == "FL200"
        assert float(lat) == pytest.approx(-0.5 * math.cos(a), abs=1e-8)
        assert float(lon) == pytest.approx(0.5 * math.sin(a), abs=1e-8)
        assert (float(hdg) - (360.0 - 360.0 * k / n)) % 360.0 == pytest.approx(0.0, abs=1e-6)
        assert float(cas) * KTS_MS == pytest.approx(200.0, abs=1e-4)
    for a in sc.aircraft:
        assert (a.dest_x_nm, a.dest_y_nm) == (-a.x_nm, -a.y_nm)
        assert math.hypot(a.x_nm, a.y_nm) == pytest.approx(30.0)
    with pytest.raises(ScenarioError, match="at most 37"):
        resolve_scenario("super-38")


# ----------------------------------------------------------------------- the plane, anywhere
def test_distances_are_bluesky_great_circles_at_any_latitude(tmp_path):
    """Around Schiphol (52.3 N) planar distances are BlueSky's great-circle distances within the
    mapping's stated error bound of the extent (a plain lat/lon scaling would be 39 % off east-west)."""
    pts = [(52.3, 4.76), (53.9, 4.76), (52.3, 7.4), (50.6, 2.1), (54.1, 1.0), (51.0, 8.5)]
    lines = [f"00:00:00.00>CRE AC{k} B738 {lat} {lon} 90 FL300 280" for k, (lat, lon) in enumerate(pts)]
    res = _import(_write(tmp_path, "\n".join(lines) + "\n"), center=(52.3, 4.76), radius_nm=400.0)
    acs = res.scenario.aircraft
    assert (acs[0].x_nm, acs[0].y_nm) == pytest.approx((0.0, 0.0), abs=1e-9)
    extent = max(max(math.hypot(a.x_nm, a.y_nm), math.hypot(a.dest_x_nm, a.dest_y_nm)) for a in acs)
    lo, hi = mapping_error_bounds(extent)
    assert res.metadata["bluesky_to_planar_distance_ratio"] == pytest.approx([lo, hi], rel=1e-3)
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            planar = math.hypot(acs[i].x_nm - acs[j].x_nm, acs[i].y_nm - acs[j].y_nm)
            ratio = _great_circle_nm(*pts[i], *pts[j]) / planar
            assert lo - 1e-9 <= ratio <= hi + 1e-9, (i, j, ratio)


def test_headings_follow_the_great_circle_they_name():
    """A compass heading at a point off the centre becomes the planar direction of a short step
    along it (true north there is turned in the centred plane: 2.2 deg 100 nm east of 52.3 N)."""
    plane = ScnPlane(52.3, 4.76)
    for lat, lon in [(52.3, 7.5), (54.0, 2.0), (50.5, 4.76)]:
        for compass in (0.0, 45.0, 90.0, 200.0, 315.0):
            p, l0, b, d = math.radians(lat), math.radians(lon), math.radians(compass), 1.0 * NM_M / R_EARTH_M
            p2 = math.asin(math.sin(p) * math.cos(d) + math.cos(p) * math.sin(d) * math.cos(b))
            l2 = l0 + math.atan2(math.sin(b) * math.sin(d) * math.cos(p), math.cos(d) - math.sin(p) * math.sin(p2))
            x1, y1 = plane.xy_nm(lat, lon)
            x2, y2 = plane.xy_nm(math.degrees(p2), math.degrees(l2))
            step = math.degrees(math.atan2(y2 - y1, x2 - x1))
            assert abs((plane.heading_deg(lat, lon, compass) - step + 180.0) % 360.0 - 180.0) < 0.2


# --------------------------------------------------------------------- commands and times
def test_commands_times_and_speeds(tmp_path):
    text = "\n".join([
        "# a comment line",
        "00:00:00.00>PAN 0 0;ZOOM 2",
        "0:00:00.00>CRE A1,B744,N00'30'00,E000'00'00,090,FL200,M0.78",
        "00:00:00.00>A1 SPD 300",                              # the stack's ACID CMD swap
        "00:00:00.00>ADDWPT A1 0.5 0.8 FL200",
        "00:00:00.00>ADDWPT A1 0.4 1.2 20000",
        "00:00:00.00>CRE B2 A320 -0.5 0.0 0 30000 \\",
        "   .80  # Mach",                                      # a continued line (BlueSky skips < 10 chars)
        "00:00:00.00>HDG B2 10",
        "00:02:30.00>CRE C3 A320 0.0 1.5 270 FL200 250",       # enters at 2.5 min
        "00:02:30.00>DEST C3 0.0 -0.5",
        "bad>CRE D4 A320 0 0 0 FL200 250",                     # no valid time stamp: skipped
    ]) + "\n"
    res = _import(_write(tmp_path, text), center=(0.0, 0.0), horizon_min=10.0)  # the warning is returned
    a1, b2, c3 = res.scenario.aircraft
    assert (a1.x_nm, a1.y_nm, a1.heading_deg) == pytest.approx((0.0, 30.0, 0.0))
    assert a1.speed_kt == pytest.approx(cas_to_tas_kt(300.0, 20000.0))  # SPD at creation wins
    assert (a1.dest_x_nm, a1.dest_y_nm) == pytest.approx((72.0, 24.0))  # the route's last waypoint
    assert b2.speed_kt == pytest.approx(mach_to_tas_kt(0.8, 30000.0))
    h = math.radians(80.0)  # compass 10 -> 80 deg; no route: straight ahead 10 min
    reach = b2.speed_kt / 6.0
    assert (b2.dest_x_nm, b2.dest_y_nm) == pytest.approx((reach * math.cos(h), -30.0 + reach * math.sin(h)))
    assert c3.enter_min == pytest.approx(2.5) and (c3.dest_x_nm, c3.dest_y_nm) == pytest.approx((-30.0, 0.0))
    assert (a1.enter_min, b2.enter_min) == (0.0, 0.0)
    assert res.metadata["bad_lines"] == [12]
    assert "intermediate waypoints" in res.warning and "A1: 1" in res.warning
    assert "2 flight levels" in res.warning  # FL200 and FL300 flattened
    assert res.metadata["ignored"] == {"PAN": 1, "ZOOM": 1}


def test_parsing_as_bluesky():
    assert split_args("CRE KL1,B744, 52.1 ,4.2  90 'a b'") == ["CRE", "KL1", "B744", "52.1", "4.2", "90", "a b"]
    assert parse_speed("M0.8") == ("mach", 0.8) and parse_speed(".78") == ("mach", 0.78)
    assert parse_speed("250") == ("cas", 250.0) and parse_speed("0.5")[0] == "mach"
    assert parse_speed("3")[0] == "mach"  # 3 kt is 1.54 m/s: below BlueSky's CAS/Mach threshold of 2 m/s


def test_what_it_cannot_map_is_one_warning_per_file(tmp_path, capsys):
    text = "\n".join([
        "00:00:00.00>CRE A1 B744 0.0 0.0 90 FL330 280",
        "00:00:00.00>CRE A2 B744 0.3 0.3 180 FL330 280",
        "00:00:00.00>ADDWPT A2 SPY",                   # a navaid: A2 left out
        "00:00:00.00>CRE A3 B744 EHAM 90 FL330 280",   # created at an airport: left out
        "00:00:00.00>ALT A1 FL350",                    # vertical manoeuvre
        "00:05:00.00>HDG A1 120",                      # a later manoeuvre
        "00:00:00.00>WIND 0 0 FL330 270 40",           # anything else
        "00:00:00.00>ASAS ON",                         # a setting: metadata only
    ]) + "\n"
    path = _write(tmp_path, text)
    assert cli.main(["import-scn", str(path), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nftorch: warning: t.scn:"), err
    for word in ("2 aircraft left out", "A2", "SPY", "A3", "EHAM", "vertical manoeuvre", "HDG A1 120",
                 "WIND"):
        assert word in err[0], word
    assert "ASAS" not in err[0]
    sc = load_scenario(tmp_path / "o" / "t.json")
    assert sc.ids == ("A1",) and sc.aircraft[0].heading_deg == pytest.approx(0.0)
    meta = json.loads((tmp_path / "o" / "t.scn.json").read_text())
    assert meta["ignored"] == {"ASAS": 1} and len(meta["left_out"]) == 2


@pytest.mark.parametrize("text, words", [
    ("00:00:00.00>SYN SUPER 8\n00:00:00.00>ASAS ON\n", ["no aircraft nftorch can fly", "SYN SUPER 8"]),
    ("00:00:00.00>CRE A1 B744 0 0 90 FL100 250\n", ["outside the layer FL340-FL380"]),
    ("# nothing but comments\n", ["no CRE"]),
])
def test_a_file_with_nothing_to_fly_is_one_line_and_status_2(tmp_path, capsys, text, words):
    args = ["import-scn", str(_write(tmp_path, text)), "--out", str(tmp_path / "o")]
    if "layer" in words[0]:
        args += ["--layer", "340", "380"]
    assert cli.main(args) == 2
    one_error_line(capsys.readouterr().err, *words)
    assert not (tmp_path / "o").exists()


def test_overlapping_starts_and_workspace(tmp_path):
    text = "\n".join(["00:00:00.00>CRE A1 B744 0.0 0.0 90 FL330 280",
                      "00:00:00.00>CRE A2 B744 0.0 0.05 90 FL330 280",      # 3 nm away: zones overlap
                      "00:00:00.00>CRE A3 B744 0.0 6.0 90 FL330 280"]) + "\n"  # 360 nm out
    res = scn_scenario(_write(tmp_path, text), center=(0.0, 0.0))
    assert res.scenario.ids == ("A1",)
    assert "A2 (its protected zone overlaps A1's" in res.warning and "A3 (starts 360.0 nm" in res.warning
    with pytest.raises(NoTrafficError):
        scn_scenario(_write(tmp_path, "00:00:00.00>CRE A1 B744 0 0 90 FL330 0\n"))
    bad = "\n".join(["00:00:00.00>CRE B1 B744 inf 0 90 FL330 280", "00:00:00.00>CRE B2 B744 0 0 90 FL330 9000",
                     "00:00:00.00>CRE B3 B744 0.5 0 90 FL330 nan", "00:00:00.00>CRE B4 B744 1 0 90 FL330 280"]) + "\n"
    res = scn_scenario(_write(tmp_path, bad), center=(0.0, 0.0))  # one bad aircraft does not sink the file
    assert res.scenario.ids == ("B4",) and "B2 (a true airspeed of 9642 kt)" in res.warning
    assert "arguments BlueSky would refuse (2): CRE B1" in res.warning


def test_import_needs_no_bluesky():
    code = ("import sys; import nftorch.cli as c; import nftorch.bsky.scn_import; "
            "c.build_parser(); print('bluesky' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------------------------ by level
_LEVELS = "\n".join([
    "00:00:00.00>CRE A1 B744 0.0 -0.5 90 FL330 280",
    "00:00:00.00>CRE A2 B744 -0.5 0.0 0 33150 280",     # FL330: within 200 ft
    "00:00:00.00>CRE B1 B744 0.0 0.5 270 FL350 280",
    "00:00:00.00>CRE C1 B744 0.2 0.2 270 33500 280",    # between FL330 and FL340: on no level
    "00:00:00.00>CRE D1 B744 0.3 0.0 180 FL370 280",
    "00:00:00.00>CRE D2 B744 0.3 0.01 180 FL370 280",   # overlaps D1 at the start: left out
    "00:00:00.00>CRE D3 B744 0.3 0.01 180 FL350 280",   # the same place, another level: kept
    "00:00:00.00>CRE E1 B744 EHAM 90 FL330 280",        # an airport: left out
    "00:00:00.00>WIND 0 0 FL330 270 40",
]) + "\n"


def test_by_level_writes_one_scenario_per_level_present_with_one_warning(tmp_path, capsys):
    """``import-scn --by-level``: DIR/flL/ for each level present (the aircraft within 200 ft of it),
    in one plane (the flattened import's positions), one warning for the file without the other
    levels' aircraft in it, one line per scenario and a summary as import-adsb --by-level's."""
    path = _write(tmp_path, _LEVELS, "lv.scn")
    out = tmp_path / "o"
    assert cli.main(["import-scn", str(path), "--out", str(out), "--by-level"]) == 0
    std = capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == ["fl330", "fl350", "fl370"]
    ids = {lv: load_scenario(out / lv / "lv.json").ids for lv in ("fl330", "fl350", "fl370")}
    assert ids == {"fl330": ("A1", "A2"), "fl350": ("B1", "D3"), "fl370": ("D1",)}
    err = std.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nftorch: warning: lv.scn: 3 aircraft left out:"), err
    for word in ("C1 (at 33500 ft, more than 200 ft off every flight level (multiples of FL10))", "E1", "EHAM",
                 "D2 (its protected zone overlaps D1's", "WIND"):
        assert word in err[0], word
    assert "outside the layer" not in err[0] and "flattened" not in err[0]
    lines = std.out.strip().splitlines()
    assert lines[-1].startswith("3 scenario(s) on 3 flight level(s) (FL330, FL350, FL370); run one with: nftorch "
                                f"run --scenario {out / 'fl330' / 'lv.json'} --out runs/fl330-lv")
    assert lines[0] == f"{out / 'fl330' / 'lv.json'}: 2 aircraft, 1 left out"  # E1, on FL330
    flat = {a.id: a for a in scn_scenario(path).scenario.aircraft}  # every level flattened, one plane
    assert "D3" not in flat  # flattened, D3 overlaps D1, 2000 ft below it
    for lv, acs in ids.items():
        meta = json.loads((out / lv / "lv.scn.json").read_text())
        assert meta["level_fl"] == int(lv[2:]) and meta["layer_fl"] == [int(lv[2:])] * 2
        assert (meta["center_lat_deg"], meta["center_lon_deg"]) == pytest.approx((-0.1, 0.0))
        for a in load_scenario(out / lv / "lv.json").aircraft:
            if a.id == "D3":
                continue
            assert (a.x_nm, a.y_nm, a.heading_deg) == pytest.approx((flat[a.id].x_nm, flat[a.id].y_nm,
                                                                     flat[a.id].heading_deg))


def test_by_level_in_a_layer_skips_empty_levels_and_refuses_a_file_with_none(tmp_path, capsys):
    """--layer with --by-level: the layer's levels (FL_LO + k 10), aircraft outside it left out; a level
    whose aircraft nftorch cannot fly is not written and named in the warning; a file with no level to
    fly is one error line and status 2."""
    text = _LEVELS + "00:00:00.00>CRE F1 B744 0.1 0.1 90 FL340 0\n"  # FL340: no speed, nothing else there
    out = tmp_path / "o"
    assert cli.main(["import-scn", str(_write(tmp_path, text, "lv.scn")), "--out", str(out), "--by-level",
                     "--layer", "330", "360"]) == 0
    err = capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["fl330", "fl350"]
    for word in ("D1 (at 37000 ft, outside the layer FL330-FL360)", "F1 (no speed",
                 "1 flight level(s) with no aircraft nftorch can fly, not written: FL340",
                 "C1 (at 33500 ft, more than 200 ft off every flight level (FL330, FL340, ... up to FL360))"):
        assert word in err, word
    none = "\n".join(["00:00:00.00>CRE A1 B744 0 0 90 33500 280", "00:00:00.00>CRE A2 B744 EHAM 90 FL330 280"]) + "\n"
    args = ["import-scn", str(_write(tmp_path, none, "none.scn")), "--out", str(tmp_path / "n"), "--by-level"]
    assert cli.main(args) == 2
    one_error_line(capsys.readouterr().err, "no aircraft nftorch can fly on any flight level", "A1 (at 33500 ft",
                   "A2 (created at 'EHAM'")
    assert not (tmp_path / "n").exists()
