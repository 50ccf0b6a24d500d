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
    ``RESO NFTORCH``; the aircraft with a route is then flown by nftorch from the first ASAS interval."""
    code = f"""
import contextlib, io
import bluesky as bs
with contextlib.redirect_stdout(io.StringIO()):
    bs.init(mode="sim", detached=True, workdir={str(nbs.default_workdir())!r})
import nftorch.bsky.reso
from bluesky.traffic.asas import ConflictResolution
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
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "NFTORCH 1 [True, False]"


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
