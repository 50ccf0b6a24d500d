"""``RESO NFTORCH``: nftorch's ground MPC as a BlueSky 1.1.1 plugin (nftorch/bsky/plugin.py, reso.py).

BlueSky flies the scenario headless in a child process (nftorch.bsky.run_bluesky), the plugin loaded
through BlueSky's own mechanism (the plugin file in the work directory's plugins/, PLUGIN LOAD NFTORCH,
RESO NFTORCH); the test compares what BlueSky flew with what nftorch alone flies on the same scenario,
with the same vehicle (BlueSky's 25 deg bank), under stated tolerances (docs/bluesky.md)."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bluesky")

from nftorch import MPCConfig, MPCPlanner, Scenario  # noqa: E402
from nftorch import bsky as nbs  # noqa: E402
from nftorch.audit import AuditLimits, audit_tracks  # noqa: E402
from nftorch.bsky import plugin  # noqa: E402
from nftorch.bsky.mapping import BlueSkyMapping, ScnPlane, compass_to_math_deg, math_to_compass_deg  # noqa: E402
from nftorch.io import read_trajectory_csv, write_trajectory_csv  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

#: tolerances of BlueSky + RESO NFTORCH against nftorch alone on CROSSING. The two differ where the MPC,
#: planning from BlueSky's state (1 s later, on a sphere, after BlueSky's flight of the last segment),
#: draws other candidates than it draws alone; measured 0.07 nm and 0.09 min at eb26a55 (docs/bluesky.md)
SEPARATION_TOL_NM = 0.25
ARRIVAL_TOL_MIN = 0.25

D = 40.0 / math.sqrt(2.0)
#: two cooperative aircraft crossing at right angles and a non-cooperative one (in BlueSky its route and
#: RESOOFF, which the plugin reads as not cooperative) through the same point at the same time: 10.7 min to fly
CROSSING = Scenario.from_dict({"name": "cross-2-nc", "workspace_radius_nm": 300.0, "aircraft": [
    {"id": "AC1", "x_nm": -40.0, "y_nm": 0.0, "heading_deg": 0.0, "speed_kt": 450.0, "dest_x_nm": 40.0, "dest_y_nm": 0.0},
    {"id": "AC2", "x_nm": 0.0, "y_nm": -40.0, "heading_deg": 90.0, "speed_kt": 450.0, "dest_x_nm": 0.0, "dest_y_nm": 40.0},
    {"id": "NC3", "x_nm": D, "y_nm": -D, "heading_deg": 135.0, "speed_kt": 450.0, "dest_x_nm": -D, "dest_y_nm": D,
     "cooperative": False}]})


def _vehicle_of_bluesky() -> MPCConfig:
    """nftorch's default planner with the vehicle BlueSky flies (the plugin lowers the bank limit to
    BlueSky's 25 deg; the 1 kt/s acceleration limit is below BlueSky's 2 m/s^2)."""
    cfg = MPCConfig()
    return replace(cfg, model=replace(cfg.model, bank_limit_deg=25.0))


def _audit(traj, scenario, tmp_path: Path, name: str):
    every = max(1, round(0.1 / traj.dt))  # both at nftorch's 0.1 min: the audit's rates are per sample
    csv = write_trajectory_csv(tmp_path / f"{name}.csv", traj, scenario.ids, every=every)
    return audit_tracks(read_trajectory_csv(csv), {a.id: a.radius_nm for a in scenario.aircraft},
                        scenario.speed_limits_kt, AuditLimits(bank_deg=25.0), scenario.name)


def test_the_plugin_file_is_what_the_cli_installs(tmp_path, capsys):
    from nftorch.cli import main

    assert main(["bluesky-plugin", "install", "--workdir", str(tmp_path)]) == 0
    path = tmp_path / "plugins" / plugin.PLUGIN_FILE
    assert path.read_text() == plugin.PLUGIN_SOURCE and "RESO NFTORCH" in capsys.readouterr().out
    # BlueSky's own discovery (bluesky.core.plugin.Plugin.find_plugins, which parses init_plugin's
    # source) finds it in the work directory's plugins/ as bs.init puts that on the search path
    code = f"""
import bluesky.plugins
from bluesky.core.plugin import Plugin
bluesky.plugins.__spec__.submodule_search_locations.insert(0, {str(path.parent)!r})
Plugin.find_plugins("sim")
p = Plugin.plugins.get("NFTORCH")
print(p.fullname if p else None, p.plugin_type if p else None)
"""
    found = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert found.returncode == 0, found.stderr[-2000:]
    assert found.stdout.split()[-2:] == ["bluesky.plugins.nftorch_reso", "sim"]


def test_reso_nftorch_in_bluesky_flies_what_nftorch_alone_predicts(tmp_path):
    """BlueSky headless, RESO NFTORCH, on a crossing with a non-cooperative aircraft: separation held as
    nftorch alone holds it, the same arrivals, within the stated tolerances; the non-cooperative aircraft
    is never commanded; the flown tracks pass nftorch's audit of the vehicle (25 deg bank, 1 kt/s, envelope)."""
    # the crossing is a conflict: the three straight flights meet at the origin at the same time
    assert all(math.hypot(a.x_nm, a.y_nm) == pytest.approx(40.0) for a in CROSSING.aircraft)
    run = nbs.run_bluesky(CROSSING, "NFTORCH", max_minutes=20.0)
    rep = run.report
    assert rep["cr_method"] == "NFTORCH" and rep["perf_model"] == "Envelope"
    assert "PLUGIN LOAD NFTORCH" in rep["commands"]
    nc3 = [c for c in rep["commands"] if c.split()[1:2] == ["NC3"]]  # as under MVP: its route and RESOOFF
    assert [c.split()[0] for c in nc3] == ["CRE", "ADDWPT", "RESOOFF"]
    log = rep["nftorch"]["log"]
    assert rep["nftorch"]["refused"] == []
    # a plan every T = 3 min over the 10.7 min flight, NC3 in every one as non-cooperative
    assert [round(p["t_s"] / 180.0) for p in log] == [0, 1, 2, 3]
    assert all(p["aircraft"] == ["AC1", "AC2", "NC3"] and p["cooperative"] == [True, True, False] for p in log)

    alone = MPCPlanner(_vehicle_of_bluesky()).run(CROSSING)
    mb, ma = run.metrics, alone.metrics
    assert mb.all_arrived and ma.all_arrived
    assert mb.los_count == 0 and ma.los_count == 0
    assert mb.min_separation_nm == pytest.approx(ma.min_separation_nm, abs=SEPARATION_TOL_NM)
    for ac in CROSSING.ids:
        assert mb.arrival_time_min[ac] == pytest.approx(ma.arrival_time_min[ac], abs=ARRIVAL_TOL_MIN), ac
    # the cooperative aircraft manoeuvred: they did not simply fly straight
    assert max(mb.extra_path_fraction[a] for a in ("AC1", "AC2")) > 0.002
    # NC3 was never commanded: BlueSky's autopilot flew its route, as with no resolution at all
    i = CROSSING.ids.index("NC3")
    unresolved = nbs.run_bluesky(CROSSING, "OFF", max_minutes=20.0).trajectory
    flown, alone_flown = (t.active[0, i].numpy() for t in (run.trajectory, unresolved))
    k = min(len(flown), len(alone_flown))  # each run ends when its last aircraft has arrived
    assert np.array_equal(flown[:k], alone_flown[:k]) and not flown[k:].any() and not alone_flown[k:].any()
    np.testing.assert_array_equal(run.trajectory.states[0, i, :k].numpy(), unresolved.states[0, i, :k].numpy())
    audit = _audit(run.trajectory, CROSSING, tmp_path, "bluesky")
    assert audit.passed, [c for c in audit.checks if not c.passed]
    assert _audit(alone.trajectory, CROSSING, tmp_path, "alone").passed


def test_detached_python_selects_nftorch_by_importing_it(tmp_path):
    """The other discovery path: ``bs.init(mode="sim", detached=True)``, ``import nftorch.bsky.reso``,
    ``RESO NFTORCH``; the aircraft with a route is then flown by nftorch from the first ASAS interval, in
    the plane centred where BlueSky's settings ``nftorch_center_lat``/``_lon`` say (both, or neither)."""
    code = f"""
import contextlib, io
import bluesky as bs
with contextlib.redirect_stdout(io.StringIO()):
    bs.init(mode="sim", detached=True, workdir={str(nbs.default_workdir())!r})
import nftorch.bsky.reso
from bluesky.traffic.asas import ConflictResolution
bs.settings.nftorch_center_lat = 0.25
try:
    nftorch.bsky.reso.settings_center()
except Exception as e:
    print(type(e).__name__, "both" in str(e))
bs.settings.nftorch_center_lon = 0.0
bs.stack.stack("PERF OPENAP")
bs.stack.stack("RESO NFTORCH")
bs.stack.stack("CRE A1 A321 0 -0.5 90 FL330 280")
bs.stack.stack("ADDWPT A1 0 0.5 FL330")
bs.stack.stack("CRE B2 A321 0.5 0.5 180 FL330 280")
bs.stack.process()
for _ in range(40):
    bs.sim.step()
cr = bs.traf.cr
print(ConflictResolution.selected().__name__, cr.controller.plans, list(map(bool, cr.active)))
print(cr.controller.log[0]["center"])
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-3:] == ["ConfigError True", "NFTORCH 1 [True, False]", "[0.25, 0.0]"]


@pytest.mark.slow
def test_compare_bluesky_flies_mvp_and_nftorch_on_the_same_scn(tmp_path):
    """experiments/compare_bluesky.py's in-BlueSky rows: the exported scenario.scn flown in the same
    simulator with RESO MVP and with RESO NFTORCH (small budget, ~60 s; --quick skips these rows)."""
    import json

    out = subprocess.run([sys.executable, str(REPO / "experiments" / "compare_bluesky.py"), "--scenario", "paper3",
                          "--samples", "16", "--horizon", "2", "--max-minutes", "15", "--no-replay",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=900, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = {r["run"]: r for r in json.loads((tmp_path / "results.json").read_text())["rows"]}
    mvp, nft = rows["bluesky_scn_mvp"]["bluesky"], rows["bluesky_scn_nftorch"]["bluesky"]
    assert (mvp["cr_method"], nft["cr_method"]) == ("MVP", "NFTORCH")
    # the same .scn: the same commands but for the RESO line
    strip = lambda cmds: [c for c in cmds if not c.upper().startswith(("RESO ", "PLUGIN "))]  # noqa: E731
    assert strip(mvp["commands"]) == strip(nft["commands"]) and "RESO MVP" in mvp["commands"]
    assert rows["bluesky_scn_nftorch"]["mpc_steps"] == 5  # every 3 min over the 15 min
    assert "## In BlueSky: RESO MVP and RESO NFTORCH on the same .scn" in (tmp_path / "table.md").read_text()


def _picture(ids, xy, hdg, dest, coop=None):
    n = len(ids)
    f = lambda v: np.full(n, v, dtype=float)  # noqa: E731
    xy, dest = np.asarray(xy, dtype=float), np.asarray(dest, dtype=float)
    return plugin.TrafficPicture(list(ids), xy[:, 0], xy[:, 1], np.asarray(hdg, dtype=float), f(450.0), f(450.0),
                                 dest[:, 0], dest[:, 1], f(2.5), np.ones(n, bool) if coop is None else np.asarray(coop),
                                 f(366.0), f(540.0), f(25.0), f(3.9))


def test_the_controller_replans_for_newcomers_keeps_its_plan_when_refused_and_releases_arrivals():
    """NftorchController without BlueSky: a plan at the first update and every T; an aircraft appearing
    (cooperative or not) is planned for at once; an aircraft within Delta of its destination is released;
    a plan step nftorch's scenario refuses (discs overlapping) is recorded and the plan in force goes on."""
    c = plugin.NftorchController()
    two = dict(ids=["A", "B"], hdg=[0.0, 90.0], dest=[[60.0, 0.0], [0.0, 60.0]])
    cmd = c.update(0.0, _picture(xy=[[-60.0, 0.0], [0.0, -60.0]], **two), 1.0)
    assert c.plans == 1 and cmd.controlled.all()
    c.update(60.0, _picture(xy=[[-52.5, 0.0], [0.0, -52.5]], **two), 1.0)
    assert c.plans == 1  # within T: the law flies the plan in force
    three = _picture(["A", "B", "C"], [[-52.0, 0.0], [0.0, -52.0], [50.0, 50.0]], [0.0, 90.0, 225.0],
                     [[60.0, 0.0], [0.0, 60.0], [-50.0, -50.0]])
    c.update(61.0, three, 1.0)
    assert c.plans == 2 and c.log[-1]["aircraft"] == ["A", "B", "C"]  # the newcomer, at once
    four = _picture(["A", "B", "C", "D"], [[-51.9, 0.0], [0.0, -51.9], [49.9, 49.9], [-100.0, 100.0]],
                    [0.0, 90.0, 225.0, 0.0], [[60.0, 0.0], [0.0, 60.0], [-50.0, -50.0], [np.nan, np.nan]],
                    coop=[True, True, True, False])
    cmd = c.update(61.5, four, 1.0)  # a non-cooperative newcomer too: the plan's on-board loop must sense it
    assert c.plans == 3 and c.log[-1]["cooperative"] == [True, True, True, False] and not cmd.controlled[3]
    arrived = _picture(["A", "B", "C", "D"], [[59.0, 0.0], [0.0, -30.0], [30.0, 30.0], [-100.0, 80.0]],
                       [0.0, 90.0, 225.0, 0.0], [[60.0, 0.0], [0.0, 60.0], [-50.0, -50.0], [np.nan, np.nan]],
                       coop=[True, True, True, False])
    cmd = c.update(100.0, arrived, 1.0)
    assert c.plans == 3 and list(cmd.controlled) == [False, True, True, False]  # A within 2 nm of its destination
    # T later, A (arrived, still in BlueSky) and B 4.5 nm apart, a loss of separation: nftorch refuses to
    # plan; the plan in force goes on
    lost = _picture(["A", "B", "C", "D"], [[-2.0, 0.0], [0.0, -4.0], [10.0, 10.0], [-100.0, 120.0]],
                    [0.0, 90.0, 225.0, 0.0], [[60.0, 0.0], [0.0, 60.0], [-50.0, -50.0], [np.nan, np.nan]],
                    coop=[True, True, True, False])
    cmd = c.update(61.5 + 180.0, lost, 1.0)
    assert c.plans == 3 and len(c.refused) == 1 and "overlap" in c.refused[0]
    assert list(cmd.controlled) == [False, True, True, False]


# ------------------------------------------------------------------------------ the centre
#: a detached BlueSky flying ``commands`` with RESO NFTORCH (imported), the run's settings and an
#: ENVELOPE performance model as run_bluesky's; logs BlueSky's great-circle separation and the arrivals
#: (within 2 nm of the route's end, then deleted), and the replies to the ``probe`` commands
_FLY = """
import contextlib, io, json, math, sys
from pathlib import Path
import numpy as np
from nftorch.bsky.runner import FAIR_SETTINGS, default_workdir
from nftorch.bsky.worker import _write_settings, envelope_perf
job = json.loads(Path(sys.argv[1]).read_text())
cfg = Path(sys.argv[1]).resolve().with_name("settings.cfg")
_write_settings(cfg, FAIR_SETTINGS, default_workdir())
with contextlib.redirect_stdout(io.StringIO()):
    import bluesky as bs
    bs.init(mode="sim", detached=True, workdir=str(default_workdir()), configfile=str(cfg))
import nftorch.bsky.reso as reso
from bluesky.tools import aero
envelope_perf(*(v * aero.kts for v in job["envelope_kt"]))
echoes = []
bs.net.send = lambda topic, data="", to_group=b"": echoes.append(data.get("text", "")) \\
    if topic == "ECHO" and isinstance(data, dict) else None
def run(cmds):
    n0 = len(echoes)
    for c in cmds:
        bs.stack.stack(c)
    bs.stack.process()
    return echoes[n0:]
replies = [run([c]) for c in job["probe"]]
run(job["commands"])
from bluesky.traffic.performance.perfbase import PerfBase
perf = PerfBase.selected().__name__
traf = bs.traf
dest = dict(zip(traf.id, job["dest"]))
def gc(lat1, lon1, lat2, lon2):
    p1, p2 = np.radians(lat1), np.radians(lat2)
    c = np.sin(p1) * np.sin(p2) + np.cos(p1) * np.cos(p2) * np.cos(np.radians(lon2 - lon1))
    return 6371000.0 / 1852.0 * np.arccos(np.clip(c, -1.0, 1.0))
arrival, sep = {}, math.inf
bs.sim.op()
for k in range(int(job["max_s"] / bs.sim.simdt)):
    bs.sim.step()
    lat, lon = np.asarray(traf.lat), np.asarray(traf.lon)
    n = len(traf.id)
    for i in range(n):
        for j in range(i + 1, n):
            sep = min(sep, float(gc(lat[i], lon[i], lat[j], lon[j])))
    for i in reversed(range(n)):
        if gc(lat[i], lon[i], *dest[traf.id[i]]) < 2.0:
            arrival[traf.id[i]] = bs.sim.simt / 60.0
            traf.delete(i)
    if not len(traf.id):
        break
c = reso.NFTORCH.implinstance().controller
print(json.dumps({"perf": perf, "arrival_min": arrival, "min_sep_nm": sep, "replies": replies, "plans": c.plans,
                  "refused": c.refused, "centers": [p["center"] for p in c.log],
                  "cooperative": [p["cooperative"] for p in c.log]}))
"""


def _placed(scenario, plane: ScnPlane) -> tuple[list[str], list[list[float]]]:
    """``scenario``'s BlueSky commands (as run_bluesky's) with every position moved by ``plane`` (the
    export's (0, 0) frame taken to ``plane``'s centre, north up there) and headings turned with it; the
    routes' ends (lat, lon)."""
    from nftorch.bsky.scn import aircraft_command_groups, conflict_commands

    m = BlueSkyMapping()
    out, ends = [], []
    for group in aircraft_command_groups(scenario, m):
        for c in group:
            w = c.split()
            if w[0] == "CRE":
                lat, lon = plane.latlon(*m.to_planar(float(w[3]), float(w[4])))
                hdg = plane.compass_deg(lat, lon, float(compass_to_math_deg(float(w[5]))))
                w[3:6] = [f"{lat:.8f}", f"{lon:.8f}", f"{hdg:.6f}"]
            elif w[0] == "ADDWPT":
                lat, lon = plane.latlon(*m.to_planar(float(w[2]), float(w[3])))
                w[2:4] = [f"{lat:.8f}", f"{lon:.8f}"]
                ends.append([lat, lon])
            out.append(" ".join(w))
    setup = conflict_commands(scenario, "OFF", 300.0, 1.05, "STATEBASED")
    setup[setup.index("RESO OFF")] = "RESO NFTORCH"
    return ["PERF ENVELOPE", *setup, *out], ends


def _fly_placed(tmp_path: Path, name: str, plane: ScnPlane, probe=()) -> dict:
    import json
    import os

    commands, ends = _placed(CROSSING, plane)
    job = tmp_path / name / "job.json"
    job.parent.mkdir()
    job.write_text(json.dumps({"commands": commands, "dest": ends, "max_s": 900.0, "probe": list(probe),
                               "envelope_kt": list(CROSSING.speed_limits_kt)}))
    out = subprocess.run([sys.executable, "-c", _FLY, str(job)], capture_output=True, text=True, timeout=600,
                         cwd=job.parent, env={**os.environ, "OMP_NUM_THREADS": "1",
                                              "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)})
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_reso_nftorch_flies_a_scenario_around_47n_8e_as_around_0_0(tmp_path):
    """CROSSING placed around 47 N 8 E (BlueSky's sphere turned: the same distances, north up at the
    centre) and flown headless with RESO NFTORCH and no centre set: the automatic centre is the middle of
    the traffic, and the separation and arrivals are those of the same scenario around (0, 0), whose
    automatic centre is (0, 0) (the export's frame), within the tolerances above. NFTORCH CENTER answers
    and refuses as a BlueSky command does."""
    zero = _fly_placed(tmp_path, "zero", ScnPlane(0.0, 0.0))
    swiss = _fly_placed(tmp_path, "swiss", ScnPlane(47.0, 8.0), probe=[
        "NFTORCH", "NFTORCH CENTER 47 8", "NFTORCH CENTER", "NFTORCH CENTER AUTO", "NFTORCH CENTER 95 0"])
    assert all(c == [0.0, 0.0] for c in zero["centers"])  # exactly: the identity plane
    assert all(c == pytest.approx([47.0, 8.0], abs=0.01) for c in swiss["centers"])
    for run in (zero, swiss):
        assert run["perf"] == "Envelope"  # PERF ENVELOPE took (a collected class would leave PerfBase)
        assert run["refused"] == [] and run["plans"] == 4  # every T over the 10.7 min
        assert all(c == [True, True, False] for c in run["cooperative"])  # NC3's RESOOFF read at 47 N too
        assert sorted(run["arrival_min"]) == ["AC1", "AC2", "NC3"]
        assert run["min_sep_nm"] > 5.0  # BlueSky's own distances: no loss of separation (2 x 2.5 nm)
    assert swiss["min_sep_nm"] == pytest.approx(zero["min_sep_nm"], abs=SEPARATION_TOL_NM)
    for ac in CROSSING.ids:
        assert swiss["arrival_min"][ac] == pytest.approx(zero["arrival_min"][ac], abs=ARRIVAL_TOL_MIN), ac
    said = [r[-1] if r else "" for r in swiss["replies"]]
    assert "automatic" in said[0] and said[1] == said[2] and "47.0000, 8.0000 (set by NFTORCH CENTER)" in said[1]
    assert "automatic" in said[3] and "latitude must be in (-90, 90)" in said[4]


def test_the_plane_round_trips_positions_and_headings_and_is_exactly_the_export_frame_at_0_0():
    """Without BlueSky: ScnPlane.latlon inverts xy_nm and compass_deg inverts heading_deg at any centre;
    centred on (0, 0) both are the export's mapping bit for bit (x = lon * 60, no heading turned), so
    TrafficPicture.from_latlon with no plane is what it was before there was a centre."""
    m = BlueSkyMapping()
    lat = np.array([0.3, -0.7, 0.01, np.nan])
    lon = np.array([-0.2, 0.9, 4.0, np.nan])
    zero = ScnPlane()
    x, y = zero.planar(lat, lon)
    ex, ey = m.to_planar(lat, lon)
    assert np.array_equal(x, ex, equal_nan=True) and np.array_equal(y, ey, equal_nan=True)
    assert not zero.north_turns_deg(lat, lon).any()
    for h in (0.0, 12.5, 90.0, 271.0, 359.9):
        assert zero.compass_deg(0.3, -0.2, h) == math_to_compass_deg(h)
    for c in ((47.0, 8.0), (-33.9, 151.2), (64.1, -21.9), (0.0, 179.5)):
        plane = ScnPlane(*c)
        for px, py in ((0.0, 0.0), (120.0, -40.0), (-250.0, 180.0), (3.0, 299.0)):
            la, lo = plane.latlon(px, py)
            assert plane.xy_nm(la, lo) == pytest.approx((px, py), abs=1e-7)
            assert plane.latlon(*plane.xy_nm(la, lo)) == pytest.approx((la, lo), abs=1e-9)
            for h in (0.0, 33.0, 180.0, 301.5):
                back = plane.heading_deg(la, lo, plane.compass_deg(la, lo, h))
                assert abs((back - h + 180.0) % 360.0 - 180.0) < 1e-9
        assert plane.latlon(0.0, 0.0) == pytest.approx(c, abs=1e-12)
    # north up at the centre, turned off it: 40 nm east of 47 N 8 E true north is the meridians'
    # convergence, (40 / 60) tan 47 = 0.71 deg, left of the plane's north
    swiss = ScnPlane(47.0, 8.0)
    east = swiss.latlon(40.0, 0.0)
    assert swiss.north_turn_deg(47.0, 8.0) == pytest.approx(0.0, abs=1e-12)
    assert swiss.north_turn_deg(*east) == pytest.approx(-40.0 / 60.0 * math.tan(math.radians(47.0)), abs=0.005)
    # the picture: positions and destinations through the plane, headings turned, commands turned back
    args = (["A", "B"], [east[0], 47.5], [east[1], 8.3], [10.0, 250.0], [450.0, 440.0], [450.0, 440.0],
            [47.2, np.nan], [8.1, np.nan], [2.5, 2.5], [True, True], [366.0, 366.0], [540.0, 540.0],
            [25.0, 25.0], [3.9, 3.9])
    pic = plugin.TrafficPicture.from_latlon(*args, plane=swiss)
    assert (pic.x_nm[0], pic.y_nm[0]) == pytest.approx((40.0, 0.0), abs=1e-7)
    assert (pic.dest_x_nm[0], pic.dest_y_nm[0]) == pytest.approx(swiss.xy_nm(47.2, 8.1))
    assert list(pic.cooperative) == [True, False]  # no destination: non-cooperative, in any plane
    for i in range(2):
        assert pic.heading_deg[i] == pytest.approx(swiss.heading_deg(args[1][i], args[2][i], args[3][i]))
        assert pic.compass_deg(i, pic.heading_deg[i]) == pytest.approx(args[3][i], abs=1e-9)
    assert pic.heading_deg[0] == pytest.approx(compass_to_math_deg(10.0 + swiss.north_turn_deg(*east)))
    flat = plugin.TrafficPicture.from_latlon(*args)  # no plane: the export's frame, as before
    assert np.array_equal(flat.x_nm, np.asarray(args[2]) * 60.0) and np.array_equal(flat.y_nm, np.asarray(args[1]) * 60.0)
    assert np.array_equal(flat.heading_deg, compass_to_math_deg(np.asarray(args[3])))
    assert flat.compass_deg(0, 123.0) == math_to_compass_deg(123.0)


def test_the_controller_centres_on_the_traffic_and_commands_tracks_in_true_north():
    """Without BlueSky: the automatic centre is (0, 0) for traffic inside the workspace around it and the
    middle of the traffic elsewhere; a set centre wins and a new one drops the plan in force. The same
    two aircraft around 47 N 8 E and around (0, 0) get the same plan and the same commands, each track
    turned back to true north at its aircraft."""
    c = plugin.NftorchController()
    assert c.plane_for([0.5, -1.0], [2.0, 1.0], [np.nan, 3.0], [np.nan, -2.0]).identity
    c = plugin.NftorchController()
    far = c.plane_for([46.0, 47.5], [7.0, 9.5], [48.0, np.nan], [8.0, np.nan])
    assert (far.lat_deg, far.lon_deg) == (47.0, 8.25)
    assert c.plane_for([10.0], [10.0], [np.nan], [np.nan]) is far  # fixed once chosen
    assert plugin.NftorchController(center=(47.0, 8.0)).plane_for([0.0], [0.0], [1.0], [1.0]).lat_deg == 47.0

    def picture(plane):
        xy, hdg, dest = [(-60.0, 0.0), (0.0, -60.0)], [0.0, 90.0], [(60.0, 0.0), (0.0, 60.0)]
        lat, lon = zip(*(plane.latlon(*p) for p in xy))
        dlat, dlon = zip(*(plane.latlon(*p) for p in dest))
        compass = [plane.compass_deg(a, o, h) for a, o, h in zip(lat, lon, hdg)]
        n = 2
        return plugin.TrafficPicture.from_latlon(["A", "B"], lat, lon, compass, [450.0] * n, [450.0] * n, dlat,
                                                 dlon, [2.5] * n, [True] * n, [366.0] * n, [540.0] * n,
                                                 [25.0] * n, [3.9] * n, plane=plane)

    at_zero, at_swiss = plugin.NftorchController(center=(0.0, 0.0)), plugin.NftorchController(center=(47.0, 8.0))
    p0, p1 = (picture(c.plane_for([], [], [], [])) for c in (at_zero, at_swiss))
    assert p0.north_turn_deg is not None and not p0.north_turn_deg.any()
    c0, c1 = at_zero.update(0.0, p0, 1.0), at_swiss.update(0.0, p1, 1.0)
    assert c0.controlled.all() and c1.controlled.all()
    assert at_zero.log[0]["center"] == [0.0, 0.0] and at_swiss.log[0]["center"] == [47.0, 8.0]
    turns = p1.north_turn_deg
    assert abs(turns[0]) > 0.5  # 60 nm west of 47 N 8 E: a turn worth testing
    for i in range(2):
        assert c1.tas_kt[i] == pytest.approx(c0.tas_kt[i], abs=1e-6)
        assert (c1.trk_deg[i] + turns[i] - c0.trk_deg[i] + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-6)
    at_swiss.set_center((46.0, 7.0))
    assert at_swiss._step is None and at_swiss.plane.lat_deg == 46.0 and at_swiss.plans == 1
