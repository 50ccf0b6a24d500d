"""The planar -> BlueSky mapping, the .scn export (no BlueSky needed), and a smoke test of
experiments/compare_bluesky.py (skipped, with the reason, when bluesky-simulator is missing)."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nftorch import Aircraft, Scenario, resolve_scenario
from nftorch import bsky as nbs
from nftorch.errors import ConfigError
from nftorch.io import CSV_HEADER, read_trajectory_csv

REPO = Path(__file__).resolve().parents[1]
BLUESKY_OK, BLUESKY_WHY = nbs.bluesky_available()
needs_bluesky = pytest.mark.skipif(
    not BLUESKY_OK, reason=f"BlueSky comparison skipped: {BLUESKY_WHY}")

SCN_LINE = re.compile(r"^(\d\d):(\d\d):(\d\d\.\d\d)>(.+)$")


# ------------------------------------------------------------------------------ headings
@pytest.mark.parametrize("math_deg, compass", [(0, 90), (90, 0), (180, 270), (270, 180), (45, 45),
                                               (-90, 180), (360, 90), (450, 0), (30, 60), (300, 150)])
def test_math_to_compass(math_deg, compass):
    assert nbs.math_to_compass_deg(math_deg) == pytest.approx(compass, abs=1e-12)


def test_compass_round_trip():
    h = np.linspace(-720.0, 720.0, 1001)
    back = nbs.compass_to_math_deg(np.array([nbs.math_to_compass_deg(v) for v in h]))
    assert np.allclose(np.mod(back - h + 180.0, 360.0) - 180.0, 0.0, atol=1e-9)
    assert all(0.0 <= nbs.math_to_compass_deg(v) < 360.0 for v in h)


# ----------------------------------------------------------------------------- positions
def test_positions_one_arc_minute_per_nm():
    m = nbs.BlueSkyMapping()
    assert m.to_latlon(60.0, -120.0) == pytest.approx((-2.0, 1.0))
    xy = np.random.default_rng(0).uniform(-300, 300, size=(2, 100))
    lat, lon = m.to_latlon(xy[0], xy[1])
    x, y = m.to_planar(lat, lon)
    assert np.allclose(x, xy[0], atol=1e-12) and np.allclose(y, xy[1], atol=1e-12)


def test_mapping_accuracy_stated():
    lo, hi = nbs.mapping_error_bounds(300.0)
    assert hi == pytest.approx(6371000.0 * math.pi / 180 / 60 / 1852)  # one arc-minute on BlueSky's sphere
    assert hi == pytest.approx(1.000674, abs=1e-6) and lo == pytest.approx(0.99687, abs=1e-5)
    lo200, _ = nbs.mapping_error_bounds(200.0)
    assert lo < lo200 < 1.0 and lo200 == pytest.approx(0.99898, abs=1e-5)


def test_mapping_validation():
    for bad in (dict(deg_per_nm=0), dict(flight_level=5), dict(actype="A 321"), dict(arrival_radius_nm=-1)):
        with pytest.raises(ConfigError):
            nbs.BlueSkyMapping(**bad)
    assert nbs.BlueSkyMapping().altitude_ft == 33000.0


# ----------------------------------------------------------------------------------- ISA
def test_tas_cas_at_fl330():
    # values BlueSky 1.1.1 itself reports for 454 kt TAS at FL330 (CRE with this CAS reads back 454)
    assert nbs.tas_to_cas_kt(454.0, 33000.0) == pytest.approx(276.8654, abs=1e-3)
    assert nbs.tas_to_mach(454.0, 33000.0) == pytest.approx(0.780585, abs=1e-5)
    for tas in (366.0, 454.0, 540.0):
        for alt in (0.0, 10000.0, 33000.0, 41000.0):
            assert nbs.cas_to_tas_kt(nbs.tas_to_cas_kt(tas, alt), alt) == pytest.approx(tas, abs=1e-9)
    assert nbs.tas_to_cas_kt(300.0, 0.0) == pytest.approx(300.0, abs=1e-6)  # CAS = TAS at sea level


A321_CAS_LIMITS_KT = (70.0 / nbs.KTS_MS, 166.0 / nbs.KTS_MS)  # OpenAP 2.6.2's A321 vminer/vmaxer (m/s)


def test_openap_tas_limits_of_the_a321_at_fl330():
    """OpenAP's A321 CAS limits and MMO 0.79 as TAS at FL330 (231.9-459.5 kt), within the envelope."""
    assert nbs.mach_to_tas_kt(0.79, 33000.0) == pytest.approx(459.4759, abs=1e-3)
    assert nbs.tas_to_mach(nbs.mach_to_tas_kt(0.79, 33000.0), 33000.0) == pytest.approx(0.79, abs=1e-12)
    own = nbs.performance_tas_limits_kt(A321_CAS_LIMITS_KT, 0.79, 33000.0, (0.0, math.inf))
    assert own == pytest.approx((231.917, 459.476), abs=1e-3)  # not the CAS 136.1-322.7 kt
    assert nbs.performance_tas_limits_kt(A321_CAS_LIMITS_KT, 0.79, 33000.0, (366.0, 540.0)) \
        == pytest.approx((366.0, 459.476), abs=1e-3)
    # at FL100 the CAS limit binds (322.7 kt CAS = 370.9 kt TAS), not the MMO (M0.79 = 504.3 kt)
    lo, hi = nbs.performance_tas_limits_kt(A321_CAS_LIMITS_KT, 0.79, 10000.0, (366.0, 540.0))
    assert lo == 366.0 and hi == pytest.approx(nbs.cas_to_tas_kt(A321_CAS_LIMITS_KT[1], 10000.0), abs=1e-9)
    assert hi == pytest.approx(370.923, abs=1e-3)
    assert nbs.mach_to_tas_kt(0.79, 10000.0) == pytest.approx(504.28, abs=0.01)


def test_an_openap_run_whose_limits_are_cas_is_refused():
    """The run's check of the speed limits in force (no BlueSky: a report as the worker writes it)."""
    from nftorch.bsky.runner import _check_openap_limits

    tas = [366.0, 366.0], [459.4759, 459.4759]
    report = {"openap": {"cas_limits_kt": [[A321_CAS_LIMITS_KT[0]] * 2, [A321_CAS_LIMITS_KT[1]] * 2],
                         "mmo": [0.79, 0.79]},
              "alt_readback_ft": [33000.0, 33000.0], "vmin_vmax_kt": [list(v) for v in tas], "vmin_vmax_as": "TAS"}
    _check_openap_limits(report, (366.0, 540.0))
    stock = dict(report, vmin_vmax_kt=[list(v) for v in report["openap"]["cas_limits_kt"]])  # BlueSky as shipped
    with pytest.raises(ConfigError, match="not the TAS limits"):
        _check_openap_limits(stock, (366.0, 540.0))
    with pytest.raises(ConfigError, match="not the TAS limits"):
        _check_openap_limits(dict(report, vmin_vmax_as="CAS"), (366.0, 540.0))


@needs_bluesky
def test_isa_matches_bluesky_aero():
    code = ("from bluesky.tools import aero; import json;"
            "print(json.dumps([float(aero.vtas2cas(v * aero.kts, h * aero.ft) / aero.kts) "
            "for v in (366, 454, 540) for h in (0, 33000, 41000)]"
            "+ [float(aero.vmach2tas(m, h * aero.ft) / aero.kts) for m in (0.79, 0.87) for h in (0, 33000, 41000)]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    theirs = json.loads(out.stdout.strip().splitlines()[-1])
    ours = ([nbs.tas_to_cas_kt(v, h) for v in (366, 454, 540) for h in (0, 33000, 41000)]
            + [nbs.mach_to_tas_kt(m, h) for m in (0.79, 0.87) for h in (0, 33000, 41000)])
    assert np.allclose(ours, theirs, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------- stack commands
def parse_cre(line: str, m: nbs.BlueSkyMapping) -> dict:
    _, cs, actype, lat, lon, hdg, fl, cas = line.split()
    x, y = m.to_planar(float(lat), float(lon))
    alt = 100.0 * int(fl[2:])
    return dict(id=cs, actype=actype, x=x, y=y, heading=nbs.compass_to_math_deg(float(hdg)),
                alt=alt, tas=nbs.cas_to_tas_kt(float(cas), alt))


def test_paper3_commands_exact():
    cmds = nbs.aircraft_commands(resolve_scenario("paper3"))
    assert cmds[0] == "CRE AC1 A321 3.33333333 0 180 FL330 276.8654"
    assert cmds[1] == "ADDWPT AC1 -3.33333333 0 FL330"
    assert len(cmds) == 6 and all(c.split()[0] in ("CRE", "ADDWPT") for c in cmds)


@pytest.mark.parametrize("name", ["paper3", "paper6", "ring-8", "random-6-s3"])
def test_commands_map_back_to_the_scenario(name):
    sc = resolve_scenario(name)
    m = nbs.BlueSkyMapping()
    cmds = nbs.aircraft_commands(sc, m)
    cre = [parse_cre(c, m) for c in cmds if c.startswith("CRE")]
    wpt = [c.split() for c in cmds if c.startswith("ADDWPT")]
    assert len(cre) == len(wpt) == sc.n_aircraft
    for a, c, w in zip(sc.aircraft, cre, wpt):
        assert c["id"] == a.id.upper() and c["actype"] == "A321" and c["alt"] == 33000.0
        assert c["x"] == pytest.approx(a.x_nm, abs=1e-5) and c["y"] == pytest.approx(a.y_nm, abs=1e-5)
        dh = (c["heading"] - a.heading_deg + 180.0) % 360.0 - 180.0
        assert abs(dh) < 1e-5
        assert c["tas"] == pytest.approx(a.speed_kt, abs=0.01)  # CAS written with 4 decimals
        dx, dy = m.to_planar(float(w[2]), float(w[3]))
        assert w[1] == c["id"] and w[4] == "FL330"
        assert dx == pytest.approx(a.dest_x_nm, abs=1e-5) and dy == pytest.approx(a.dest_y_nm, abs=1e-5)


def test_conflict_commands_zone_is_sum_of_radii():
    sc = resolve_scenario("paper3")
    cmds = nbs.conflict_commands(sc, "MVP")
    assert "ZONER 5" in cmds and "ASAS STATEBASED" in cmds and "RESO MVP" in cmds and "DTLOOK 300" in cmds
    # methods first: selecting a CD/CR method after ZONER/DTLOOK would bring back the defaults
    assert max(cmds.index("ASAS STATEBASED"), cmds.index("RESO MVP")) < min(cmds.index("ZONER 5"), cmds.index("DTLOOK 300"))
    assert "RESO OFF" in nbs.conflict_commands(sc, "off")
    with pytest.raises(ConfigError):
        nbs.conflict_commands(sc, "SSD")


def test_unequal_radii_get_per_aircraft_zones():
    sc = Scenario("mixed", 300.0, (Aircraft("A", 0, 100, 270, 454, 0, -100, 270, 2.5),
                                   Aircraft("B", 100, 0, 180, 454, -100, 0, 180, 4.0)))
    assert "ZONER 8" in nbs.conflict_commands(sc)  # default zone: the largest 2 r
    cmds = nbs.aircraft_commands(sc)
    assert "ZONER 5 A" in cmds and "ZONER 8 B" in cmds
    assert cmds.index("ZONER 5 A") == cmds.index(next(c for c in cmds if c.startswith("CRE A "))) + 1


def test_callsigns():
    assert nbs.bluesky_callsign("ac1") == "AC1"
    for bad in ("AC 1", "AC,1", "AC-1", "", "X" * 17):
        with pytest.raises(ConfigError):
            nbs.bluesky_callsign(bad)
    sc = Scenario("dup", 300.0, (Aircraft("ac1", 0, 100, 270, 454, 0, -100, 270),
                                 Aircraft("AC1", 100, 0, 180, 454, -100, 0, 180)))
    with pytest.raises(ConfigError, match="distinct"):
        nbs.aircraft_commands(sc)


# -------------------------------------------------------------------------------- export
def scn_commands(path: Path) -> list[tuple[float, str]]:
    """The commands BlueSky's reader (stack.simstack.readscn) takes from a .scn file."""
    out = []
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if len(line) < 10 or line.startswith("#"):
            continue
        m = SCN_LINE.match(line)
        assert m, f"not a timestamped command: {line!r}"
        out.append((int(m[1]) * 3600 + int(m[2]) * 60 + float(m[3]), m[4]))
    return out


def test_export_scn_scenario(tmp_path):
    path = nbs.export_scn("paper6", tmp_path / "p6.scn")
    text = path.read_text()
    assert "prefer_compiled = True" in text  # the shipped setting that has the bearing bug
    assert "kwikqdrdist_matrix" in text and "PERF OFF" in text  # the traps are explained
    cmds = scn_commands(path)
    assert all(t == 0.0 for t, _ in cmds)
    names = [c for _, c in cmds]
    assert names[-1] == "OP" and "ASAS CSTATEBASED" in names and "RESO MVP" in names
    assert sum(c.startswith("CRE ") for c in names) == 6 and sum(c.startswith("ADDWPT ") for c in names) == 6
    # every command line is at least 10 characters (BlueSky silently skips shorter lines)
    assert all(len(f"00:00:00.00>{c}") >= 10 for c in names)


def _straight_csv(path: Path, sc: Scenario, dt: float = 0.1) -> None:
    """Each aircraft flies straight at its speed until within 2 nm of its destination."""
    lines = [",".join(CSV_HEADER)]
    rows = []
    for a in sc.aircraft:
        d = math.hypot(a.dest_x_nm - a.x_nm, a.dest_y_nm - a.y_nm)
        ux, uy = (a.dest_x_nm - a.x_nm) / d, (a.dest_y_nm - a.y_nm) / d
        k = 0
        while True:
            s = a.speed_kt / 60.0 * k * dt
            rows.append((k * dt, a.id, a.x_nm + s * ux, a.y_nm + s * uy, a.heading_deg % 360, a.speed_kt))
            if d - s < 2.0:
                break
            k += 1
    rows.sort(key=lambda r: (r[0], r[1]))
    lines += [f"{t:.4f},{i},{x:.4f},{y:.4f},{h:.4f},{v:.4f}" for t, i, x, y, h, v in rows]
    path.write_text("\n".join(lines) + "\n")


def test_export_scn_trajectory_waypoints(tmp_path):
    sc = resolve_scenario("paper3")
    csv = tmp_path / "trajectory.csv"
    _straight_csv(csv, sc)
    wps = nbs.trajectory_waypoints(read_trajectory_csv(csv), sc, 3.0)
    for a in sc.aircraft:
        pts = wps[a.id]
        assert [round(p[0], 6) for p in pts[:3]] == [3.0, 6.0, 9.0]
        assert all(p[3] == pytest.approx(a.speed_kt, rel=1e-4) for p in pts)  # distance / time
    path = nbs.export_scn(sc, tmp_path / "traj.scn", csv, resolution="OFF", waypoint_every_min=3.0)
    names = [c for _, c in scn_commands(path)]
    assert "RESO OFF" in names and "ASAS CSTATEBASED" in names
    m = nbs.BlueSkyMapping()
    for a in sc.aircraft:
        mine = [c.split() for c in names if c.split()[1:2] == [a.id.upper()]]
        adds = [c for c in mine if c[0] == "ADDWPT"]
        assert len(adds) == len(wps[a.id]) + 1  # trajectory waypoints, then the destination
        assert m.to_planar(float(adds[-1][2]), float(adds[-1][3])) == pytest.approx((a.dest_x_nm, a.dest_y_nm), abs=1e-5)
        for c, p in zip(adds, wps[a.id]):
            assert m.to_planar(float(c[2]), float(c[3])) == pytest.approx((p[1], p[2]), abs=1e-5)
            assert nbs.cas_to_tas_kt(float(c[5]), 33000.0) == pytest.approx(a.speed_kt, abs=0.05)
        assert ["VNAV", a.id.upper(), "ON"] in mine
        assert [c[0] for c in mine].index("CRE") < [c[0] for c in mine].index("ADDWPT")


def test_export_scn_main(tmp_path, capsys):
    out = tmp_path / "r8.scn"
    assert nbs.export_scn_main(["ring-8", "-o", str(out), "--flight-level", "350"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    names = [c for _, c in scn_commands(out)]
    assert sum(c.startswith("CRE ") for c in names) == 8 and all("FL350" in c for c in names if c.startswith("CRE"))
    assert nbs.export_scn_main(["no-such-scenario", "-o", str(tmp_path / "x.scn")]) == 2
    assert "no such file" in capsys.readouterr().err
    csv = tmp_path / "t.csv"
    _straight_csv(csv, resolve_scenario("paper3"))
    assert nbs.export_scn_main(["paper3", "-o", str(tmp_path / "t.scn"), "--trajectory", str(csv)]) == 0
    assert "00:00:00.00>RESO OFF" in (tmp_path / "t.scn").read_text()  # a replay: OFF by default
    assert nbs.export_scn_main(["paper3", "-o", str(tmp_path / "u.scn"), "--waypoint-every", "0"]) == 2
    assert nbs.export_scn_main(["paper3", "-o", str(tmp_path / "v.scn"), "--trajectory", str(tmp_path / "no.csv")]) == 2
    (tmp_path / "file").write_text("")
    assert nbs.export_scn_main(["paper3", "-o", str(tmp_path / "file" / "w.scn")]) == 1  # parent is a file
    assert "error" in capsys.readouterr().err


def test_import_needs_no_bluesky():
    code = "import sys, nftorch.bsky; print('bluesky' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False"


def test_worker_file_is_not_a_cli():
    out = subprocess.run([sys.executable, str(REPO / "nftorch" / "bsky" / "worker.py")], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "export-scn" in out.stderr


def test_compare_reports_missing_bluesky(tmp_path):
    out = subprocess.run([sys.executable, str(REPO / "experiments" / "compare_bluesky.py"), "--bluesky-python",
                          str(tmp_path / "no-python"), "--out", str(tmp_path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "cannot run" in out.stderr


# ------------------------------------------------------------------------ with BlueSky
@needs_bluesky
def test_compare_bluesky_smoke(tmp_path):
    """Quick comparison on paper3 (BlueSky off, MVP, nftorch MPC, nftorch replayed): < 60 s."""
    out = subprocess.run([sys.executable, str(REPO / "experiments" / "compare_bluesky.py"), "--scenario",
                          "paper3", "--quick", "--out", str(tmp_path)], capture_output=True, text=True,
                         timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    for f in ("table.md", "results.json", "trajectories.png", "scenario.scn", "nftorch_trajectory.scn",
              "runs/bluesky_mvp/trajectory.csv", "runs/nftorch_mpc/trajectory.csv"):
        assert (tmp_path / f).exists(), f
    res = json.loads((tmp_path / "results.json").read_text())
    rows = {r["run"]: r for r in res["rows"]}
    assert set(rows) == {"bluesky_off", "bluesky_mvp", "nftorch_mpc", "nftorch_replay"}
    rep = rows["bluesky_mvp"]["bluesky"]
    assert rep["geo_functions"] == "bluesky.tools.geo._geo" and rep["bearing_check_ok"]
    assert rep["cd_method"] == "StateBased" and rep["cr_method"] == "MVP" and rep["perf_model"] == "Envelope"
    assert rows["bluesky_off"]["bluesky"]["cr_method"] == "ConflictResolution"  # RESO OFF
    assert np.allclose(rep["tas_readback_kt"], 454.0, atol=1e-3)
    assert set(rep["alt_readback_ft"]) == {33000.0} and set(rep["rpz_nm"]) == {5.0}
    # 15 quick minutes: nobody arrives, BlueSky flies straight at 454 kt = 7.567 nm/min (minus the
    # 0.07 % of the mapping)
    off = read_trajectory_csv(tmp_path / "runs/bluesky_off/trajectory.csv")["AC1"]
    assert off[-1, 0] == pytest.approx(15.0)
    assert off[-1, 2] == pytest.approx(200.0 - 454.0 / 4 / 1.000674, abs=0.1) and abs(off[-1, 1]) < 1e-3
    assert "## Settings" in (tmp_path / "table.md").read_text()


@needs_bluesky
def test_a_bluesky_run_is_measured_as_nftorch_s_runs_are():
    """The same metrics as nftorch's own runs (arrival read at the destination): a straight flight with
    nothing to resolve has 0 extra path, not minus the arrival radius over the route."""
    from nftorch.metrics import scenario_metrics

    lone = Scenario("lone", 300.0, (Aircraft("A", 0, 100, 0, 454, 40, 100, 0, 2.5),
                                    Aircraft("B", 0, -100, 0, 454, 40, -100, 0, 2.5)))
    run = nbs.run_bluesky(lone, "OFF", max_minutes=10.0)
    assert run.metrics.all_arrived
    assert run.metrics.extra_path_fraction == scenario_metrics(run.trajectory, lone).extra_path_fraction
    assert all(abs(v) < 2e-3 for v in run.metrics.extra_path_fraction.values())  # 2 nm of 40 would be -5 %


@needs_bluesky
@pytest.mark.slow
def test_bearing_trap_and_fair_settings_on_ring8(tmp_path):
    fair = nbs.run_bluesky("ring-8", "MVP")
    trap = nbs.run_bluesky("ring-8", "MVP", settings={"prefer_compiled": True}, allow_traps=True)
    assert fair.metrics.los_count == 0 and fair.metrics.all_arrived
    assert trap.report["geo_functions"] == "bluesky.tools.geo._cgeo" and not trap.report["bearing_check_ok"]
    assert trap.metrics.los_count > 0
    # the exported .scn (ASAS CSTATEBASED) is right even under the shipped compiled geo functions
    scn = nbs.export_scn("ring-8", tmp_path / "ring8.scn")
    stock = nbs.run_bluesky("ring-8", "MVP", scn=scn, settings={"prefer_compiled": True}, allow_traps=True)
    assert stock.report["cd_method"] == "CStateBased" and stock.metrics.los_count == 0
    # per-aircraft zones and a non-default look-ahead are in force (the run checks them)
    mixed = Scenario("mixed", 300.0, (Aircraft("A", 0, 100, 270, 454, 0, -100, 270, 2.5),
                                      Aircraft("B", 100, 0, 180, 454, -100, 0, 180, 4.0)))
    run = nbs.run_bluesky(mixed, "MVP", dtlook_s=600.0, max_minutes=1.0)
    assert run.report["rpz_nm"] == [5.0, 8.0] and run.report["dtlookahead_s"] == [600.0, 600.0]
    with pytest.raises(ConfigError, match="bearing bug"):
        nbs.run_bluesky("paper3", "MVP", settings={"prefer_compiled": True}, max_minutes=1.0)


#: two A321s crossing at FL330, in conflict from the start of the look-ahead; B is filed above M0.79
CROSSING = Scenario("crossing", 300.0, (Aircraft("A", 0, -60, 90, 454, 0, 60, 90, 2.5),
                                        Aircraft("B", -60, 0, 0, 480, 60, 0, 0, 2.5)))


def _flying_tas_kt(run) -> list[np.ndarray]:
    from nftorch.units import nm_per_min_to_kt

    v = run.trajectory.states[0, ..., 3].numpy() * nm_per_min_to_kt(run.scenario.workspace_radius_nm)
    act = run.trajectory.active[0].numpy()
    return [v[i][act[i]] for i in range(v.shape[0])]


@needs_bluesky
def test_openap_mvp_flies_true_airspeeds_within_the_envelope_and_the_a321s():
    """perf="OPENAP": MVP's speed commands stay in the scenario's TAS envelope and the A321's OpenAP
    envelope at FL330 ([366, 459.5] kt TAS; BlueSky as shipped caps them at 322.7 kt, its CAS limit).
    B, filed at 480 kt, slows to M0.79 (459.5 kt) at OpenAP's acceleration and stays there."""
    run = nbs.run_bluesky(CROSSING, "MVP", perf="OPENAP", max_minutes=8.0)
    rep = run.report
    assert rep["perf_model"] == "OpenAPTAS" and rep["vmin_vmax_as"] == "TAS"
    assert rep["openap"]["actype"] == ["A321", "A321"] and rep["openap"]["mmo"] == [0.79, 0.79]
    assert np.allclose(rep["vmin_vmax_kt"], [[366.0] * 2, [459.4759] * 2], atol=1e-3)
    assert rep["filed_outside_limits"] == ["B"]
    assert rep["bluesky_conflict_pairs"], "no conflict: the test would not exercise MVP's speed cap"
    a, b = _flying_tas_kt(run)
    tol = 1e-6
    for v, filed in ((a, 454.0), (b, 480.0)):
        assert v.min() >= 366.0 - tol and v.max() <= max(filed, 459.4759) + tol
        assert v[120:].max() <= 459.4759 + 1e-3  # after the first minute (2 samples a second)
    assert a.min() < 454.0 - 5.0  # MVP did command a speed (A slows)
    assert b[0] == pytest.approx(480.0, abs=1e-3) and b[120:].min() == pytest.approx(459.4759, abs=1e-3)


@needs_bluesky
@pytest.mark.slow
def test_openap_as_shipped_caps_mvp_at_its_cas_limit():
    """With allow_traps BlueSky's OpenAP flies as shipped: MVP caps its TAS with the CAS limit 322.7 kt."""
    run = nbs.run_bluesky(CROSSING, "MVP", perf="OPENAP", max_minutes=8.0, allow_traps=True)
    assert run.report["perf_model"] == "OpenAP" and run.report["vmin_vmax_as"] == "CAS"
    a, b = _flying_tas_kt(run)
    assert min(a.min(), b.min()) == pytest.approx(322.68, abs=0.01)
