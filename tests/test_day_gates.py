"""Exit gates of a recorded window (``import-adsb --from --to``, ``--exit-gate``; issue 36).

Every destination of a window is where the flight flew on out of the workspace, the layer, the recording
or the window, so each aircraft gets the flows' 5 nm exit gate by default. Synthetic recordings from
test_adsb's helpers, as in test_adsb_window.
"""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("pyproj")

from cli_helpers import one_error_line  # noqa: E402
from test_adsb import CENTER, flight, recording  # noqa: E402

from nftorch import cli, load_scenario, simulate  # noqa: E402
from nftorch.adsb.day import EXIT_GATE_NM  # noqa: E402
from nftorch.adsb.importer import import_adsb_window, import_adsb_window_by_level  # noqa: E402
from nftorch.errors import ConfigError  # noqa: E402
from nftorch.flow import EXIT_GATE_NM as FLOW_GATE  # noqa: E402
from nftorch.metrics import scenario_metrics  # noqa: E402
from nftorch.scenario import Scenario  # noqa: E402

FROM, TO = "2024-05-01T12:00", "2024-05-01T12:30"
NAME = "rec-20240501T1200Z-1230Z"


def window(tmp_path, path, **kw):
    kw.setdefault("center", CENTER)
    kw.setdefault("radius_nm", 100.0)
    return import_adsb_window(path, FROM, TO, tmp_path / "out", **kw)


def two_flights(tmp_path):
    # AAA001 leaves the 100 nm workspace east at 17.1 min; BBB002 is still flying at T2
    return recording(tmp_path, flight("aaa001", -40.0, 0.0, minutes=(-5.0, 60.0)),
                     flight("bbb002", 0.0, 130.0, 180.0, speed_kt=420.0, minutes=(10.0, 60.0)))


def test_every_aircraft_of_a_window_gets_the_day_exit_gate_by_default(tmp_path) -> None:
    win = window(tmp_path, two_flights(tmp_path))
    assert EXIT_GATE_NM == 5.0 and FLOW_GATE == 10.0
    assert [a.exit_gate_nm for a in win.scenario.aircraft] == [5.0, 5.0]
    assert [f.reason for f in win.flights] == ["left workspace", "window ends"]
    assert [a.exit_gate_nm for a in load_scenario(win.paths["scenario"]).aircraft] == [5.0, 5.0]
    assert json.loads(win.paths["metadata"].read_text())["exit_gate_nm"] == 5.0
    free = window(tmp_path, two_flights(tmp_path), non_cooperative=0.5, seed=1)  # the replayed ones too
    assert [a.exit_gate_nm for a in free.scenario.aircraft] == [5.0, 5.0]
    assert sum(not a.cooperative for a in free.scenario.aircraft) == 1


def test_the_gate_can_be_set_or_turned_off(tmp_path) -> None:
    path = two_flights(tmp_path)
    assert [a.exit_gate_nm for a in window(tmp_path, path, exit_gate_nm=3.0).scenario.aircraft] == [3.0, 3.0]
    for off in (0, 0.0, None):
        win = window(tmp_path, path, exit_gate_nm=off)
        assert [a.exit_gate_nm for a in win.scenario.aircraft] == [None, None]
        assert json.loads(win.paths["metadata"].read_text())["exit_gate_nm"] is None
    levels = import_adsb_window_by_level(path, FROM, TO, tmp_path / "lv", center=CENTER, radius_nm=100.0,
                                         layer=(360, 360), exit_gate_nm=2.5)
    assert [a.exit_gate_nm for a in levels[360].scenario.aircraft] == [2.5, 2.5]
    for bad in (-1.0, float("nan"), float("inf"), 150.0, True, "5"):
        with pytest.raises(ConfigError, match="exit gate"):
            window(tmp_path, path, exit_gate_nm=bad)


def test_cli_exit_gate(tmp_path, capsys) -> None:
    path = two_flights(tmp_path)
    base = ["import-adsb", str(path), "--from", FROM, "--to", TO, "--center", "47", "8", "--radius", "100"]
    for option, want, said in (([], 5.0, "exit gates 5 nm"), (["--exit-gate", "4"], 4.0, "exit gates 4 nm"),
                               (["--exit-gate", "0"], None, "no exit gates")):
        out = tmp_path / f"scn{len(option)}{want}"
        assert cli.main(base + ["--out", str(out)] + option) == 0
        assert said in capsys.readouterr().out
        assert [a.exit_gate_nm for a in load_scenario(out / f"{NAME}.json").aircraft] == [want, want]
    assert cli.main(base + ["--out", str(tmp_path / "bad"), "--exit-gate", "-2"]) == 2
    one_error_line(capsys.readouterr().err, "exit gate", "-2")
    assert cli.main(["import-adsb", str(path), "--at", FROM, "--out", str(tmp_path / "snap"), "--exit-gate", "5"]) == 2
    one_error_line(capsys.readouterr().err, "--exit-gate", "--from")


def test_an_aircraft_displaced_near_its_exit_leaves_through_the_gate_instead_of_coming_round(tmp_path) -> None:
    # AAA001's destination is where it left the workspace, heading east; start it 3 nm short of it and
    # 3 nm to the side, heading east: the 2 nm disc is out of reach of a 30 deg turn (radius about 5.8 nm
    # at 480 kt), so without a gate it comes round (a teardrop of about 30 nm); with the 5 nm gate it
    # leaves abeam the point
    win = window(tmp_path, two_flights(tmp_path))
    a = win.scenario.aircraft[0]
    near = replace(a, x_nm=a.dest_x_nm - 3.0, y_nm=a.dest_y_nm + 3.0, heading_deg=a.dest_heading_deg, enter_min=0.0)
    times = []
    for ac in (near, replace(near, exit_gate_nm=None)):  # as imported, and without its gate
        sc = Scenario("near-exit", win.scenario.workspace_radius_nm, (ac,), speed_limits_kt=win.scenario.speed_limits_kt)
        times.append(scenario_metrics(simulate(sc, minutes=10.0).trajectory, sc).flight_time_min(a.id))
    gated, point = times
    assert gated is not None and gated < 1.0  # 3 nm at 480 kt: 0.4 min
    assert point is None or point > 2.0


def test_an_aircraft_entering_past_its_exit_line_gets_no_gate(tmp_path) -> None:
    # CCC003 enters at the centre flying east, turns at (40, 0) after 5 min onto track 210 (120 deg right)
    # and its recording ends 1 min later near (36, -7): along its destination heading the entry is 12 nm
    # past the destination, so a gate across the exit would have it leave at once; AAA001 flies straight
    path = recording(tmp_path, flight("aaa001", -40.0, 30.0, 90.0, minutes=(-5.0, 60.0)),
                     flight("ccc003", 0.0, 0.0, 90.0, minutes=(-5.0, 5.0)),
                     flight("ccc003", 60.0, 40.0 * 3.0 ** 0.5 / 2.0, 210.0, minutes=(5.0 + 1.0 / 6.0, 6.0)))
    win = window(tmp_path, path)
    gates = {a.id: a.exit_gate_nm for a in win.scenario.aircraft}
    assert gates == {"AAA001": 5.0, "CCC003": None}
    assert dict(zip(win.scenario.ids, (f.reason for f in win.flights)))["CCC003"] == "recording ends"
