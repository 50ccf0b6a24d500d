"""Tests of nftorch.io (JSON, CSV, atomic writes, run directories), nftorch.plots and nftorch.cli."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from nftorch import io as nio
from nftorch import plots
from nftorch.cli import main
from nftorch.rollout import Trajectory
from nftorch.scenario import Aircraft, Scenario
from cli_helpers import one_error_line as _one_error_line

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
R_NM = 300.0
HEADER = "t_min,id,x_nm,y_nm,heading_deg,speed_kt"


def synthetic_trajectory(n_aircraft: int = 2, n_steps: int = 20, dt: float = 0.1,
                         arrive_at: dict[int, int] | None = None, seed: int = 0) -> Trajectory:
    """A hand-made (1, A, K+1, 4) trajectory; aircraft ``a`` inactive from sample ``arrive_at[a]``."""
    g = torch.Generator().manual_seed(seed)
    k1 = n_steps + 1
    t = torch.arange(k1, dtype=torch.float64)
    states = torch.zeros(1, n_aircraft, k1, 4, dtype=torch.float64)
    for a in range(n_aircraft):
        states[0, a, :, 0] = -0.5 + 0.01 * t + 0.1 * a
        states[0, a, :, 1] = 0.3 - 0.002 * t * a
        states[0, a, :, 2] = -math.pi / 2 + 0.05 * t + 0.01 * torch.rand(k1, generator=g, dtype=torch.float64)
        states[0, a, :, 3] = 450.0 / (60.0 * R_NM)
    active = torch.ones(1, n_aircraft, k1, dtype=torch.bool)
    for a, k in (arrive_at or {}).items():
        active[0, a, k:] = False
    return Trajectory(states=states, inputs=torch.zeros(1, n_aircraft, n_steps, 2, dtype=torch.float64),
                      active=active, goals=torch.zeros(1, n_aircraft, 1, 3, dtype=torch.float64),
                      dt=dt, steps_per_segment=n_steps, length_scale_nm=R_NM)


def _scenario_doc(**aircraft_changes) -> dict:
    doc = {"name": "solo", "workspace_radius_nm": 300.0,
           "aircraft": [{"id": "S1", "x_nm": 0.0, "y_nm": 20.0, "heading_deg": 270.0, "speed_kt": 450.0,
                         "dest_x_nm": 0.0, "dest_y_nm": -10.0}]}
    doc["aircraft"][0].update(aircraft_changes)
    return doc


def _write_json(path: Path, doc: dict) -> Path:
    path.write_text(json.dumps(doc))
    return path


def _strict_json(path: Path) -> dict:
    def refuse(token):
        raise AssertionError(f"non-strict JSON constant {token} in {path}")
    return json.loads(path.read_text(), parse_constant=refuse)


def _assert_png(path: Path) -> None:
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC, path
    assert path.stat().st_size > 5000, path


# --------------------------------------------------------------------------------- CSV
def test_csv_header_format_rows_end_at_arrival_and_round_trip(tmp_path):
    traj = synthetic_trajectory(n_aircraft=3, n_steps=20, arrive_at={1: 7, 2: 0})
    path = nio.write_trajectory_csv(tmp_path / "t.csv", traj, ("A", "B", "C"), start_time_min=12.0)
    lines = path.read_text().splitlines()
    assert lines[0] == HEADER
    number = r"-?\d+\.\d{4}"
    row_re = re.compile(rf"^{number},[ABC],{number},{number},{number},{number}$")
    assert all(row_re.match(line) for line in lines[1:]), lines[1:4]
    ids = [line.split(",")[1] for line in lines[1:]]
    assert ids.count("A") == 21 and ids.count("B") == 8 and ids.count("C") == 1
    # sorted by time, then aircraft order
    keys = [(float(line.split(",")[0]), "ABC".index(line.split(",")[1])) for line in lines[1:]]
    assert keys == sorted(keys)

    data = nio.read_trajectory_csv(path)
    assert list(data) == ["A", "B", "C"]
    a, b, c = data["A"], data["B"], data["C"]
    assert a.shape == (21, 5) and b.shape == (8, 5) and c.shape == (1, 5)
    assert np.all(np.diff(a[:, 0]) <= 0.1 + 1e-9) and np.all(np.diff(b[:, 0]) <= 0.1 + 1e-9)
    assert a[0, 0] == 12.0 and a[-1, 0] == pytest.approx(14.0)
    assert b[-1, 0] == pytest.approx(12.0 + 0.7)  # the arrival sample (first inactive) is the last row
    pos = traj.positions_nm[0].numpy()
    np.testing.assert_allclose(a[:, 1:3], pos[0], atol=6e-5)
    np.testing.assert_allclose(b[:, 1:3], pos[1, :8], atol=6e-5)
    np.testing.assert_allclose(a[:, 4], 450.0, atol=1e-9)
    heading = np.degrees(traj.states[0, 0, :, 2].numpy()) % 360.0
    np.testing.assert_allclose(a[:, 3], heading, atol=6e-5)
    assert np.all((a[:, 3] >= 0) & (a[:, 3] < 360))


def test_csv_heading_wraps_to_zero_and_ids_are_quoted(tmp_path):
    traj = synthetic_trajectory(n_aircraft=2, n_steps=3)
    traj.states[0, 0, :, 2] = torch.tensor([2 * math.pi - 1e-9, -1e-9, 4 * math.pi + 0.5, -3 * math.pi])
    path = nio.write_trajectory_csv(tmp_path / "t.csv", traj, ('AC "1", north', "B"))
    data = nio.read_trajectory_csv(path)
    assert list(data) == ['AC "1", north', "B"]
    np.testing.assert_allclose(data['AC "1", north'][:, 3], [0.0, 0.0, math.degrees(0.5), 180.0], atol=1e-4)
    assert "360.0000" not in path.read_text() and "-0.0000" not in path.read_text()


def test_csv_subsampling_keeps_spacing_and_arrival(tmp_path):
    traj = synthetic_trajectory(n_aircraft=2, n_steps=30, dt=0.025, arrive_at={0: 11})
    data = nio.read_trajectory_csv(nio.write_trajectory_csv(tmp_path / "t.csv", traj, ("A", "B"), every=4))
    assert np.all(np.diff(data["B"][:, 0]) <= 0.1 + 1e-9)
    np.testing.assert_allclose(data["B"][:, 0], 0.025 * np.array([0, 4, 8, 12, 16, 20, 24, 28, 30]), atol=1e-9)
    np.testing.assert_allclose(data["A"][:, 0], 0.025 * np.array([0, 4, 8, 11]), atol=1e-9)
    for every in (0, 5, 1.5):
        with pytest.raises(ValueError, match="every"):
            nio.write_trajectory_csv(tmp_path / "bad.csv", traj, ("A", "B"), every=every)
    with pytest.raises(ValueError, match="0.1 min"):
        nio.write_trajectory_csv(tmp_path / "bad.csv", synthetic_trajectory(dt=0.2), ("A", "B"))
    with pytest.raises(ValueError, match="ids"):
        nio.write_trajectory_csv(tmp_path / "bad.csv", traj, ("A",))
    assert not (tmp_path / "bad.csv").exists()


def test_csv_of_a_long_six_aircraft_run_has_a_row_per_flying_sample(tmp_path):
    # its speed is a benchmark figure (nftorch bench --only io), not a timed test
    traj = synthetic_trajectory(n_aircraft=6, n_steps=3000, arrive_at={2: 1500})
    path = nio.write_trajectory_csv(tmp_path / "t.csv", traj, tuple(f"AC{i}" for i in range(6)))
    assert len(path.read_text().splitlines()) == 1 + 5 * 3001 + 1501


def test_read_trajectory_csv_rejects_other_files(tmp_path):
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="header"):
        nio.read_trajectory_csv(bad)


# ----------------------------------------------------------------------- JSON and atomic
@dataclass
class _Demo:
    value: float
    items: tuple


def test_to_jsonable_is_strict():
    obj = {"nan": float("nan"), "inf": -math.inf, "t": torch.tensor([1.0, float("nan")]),
           "s": torch.tensor(2.5), "np": np.float32(1.5), "ni": np.int64(3), "nb": np.bool_(True),
           "arr": np.array([[1, 2]]), "dc": _Demo(float("inf"), (1, "a")), 4: Path("/x"),
           "dtype": torch.float32}
    out = nio.to_jsonable(obj)
    json.dumps(out, allow_nan=False)
    assert out == {"nan": None, "inf": None, "t": [1.0, None], "s": 2.5, "np": 1.5, "ni": 3, "nb": True,
                   "arr": [[1, 2]], "dc": {"value": None, "items": [1, "a"]}, "4": "/x",
                   "dtype": "torch.float32"}
    with pytest.raises(TypeError, match=r"result\.bad"):
        nio.to_jsonable({"bad": object()})


def test_atomic_write_replaces_and_leaves_no_temp_files(tmp_path, monkeypatch):
    target = tmp_path / "sub" / "dir" / "f.txt"
    nio.atomic_write_text(target, "one")
    nio.atomic_write_text(target, "two")
    nio.atomic_write_bytes(tmp_path / "sub" / "dir" / "b.bin", b"\x00\x01")
    assert target.read_text() == "two"
    assert sorted(p.name for p in target.parent.iterdir()) == ["b.bin", "f.txt"]
    umask = os.umask(0o022)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0o600
    target.chmod(0o640)
    nio.atomic_write_text(target, "two")
    assert target.stat().st_mode & 0o777 == 0o640  # an existing file keeps its permissions

    def fail(*_):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        nio.atomic_write_text(target, "three")
    assert target.read_text() == "two"
    assert sorted(p.name for p in target.parent.iterdir()) == ["b.bin", "f.txt"]


# ---------------------------------------------------------------------- run dir and plots
def test_write_run_with_goals_and_without_plots(tmp_path):
    # ids and name that matplotlib would otherwise parse as mathtext / hide from the legend
    scen = Scenario("two $x^$", 300.0, (Aircraft("$A_1", -150.0, 90.0, 0.0, 450.0, 100.0, 90.0, 0.0),
                                        Aircraft("_B", -120.0, 90.0, 0.0, 450.0, 100.0, 80.0, 0.0)))
    traj = synthetic_trajectory(n_aircraft=2, n_steps=40, arrive_at={1: 25})
    result = {"scenario": scen.to_dict(), "metrics": {"min_separation_nm": float("nan")}, "mode": "mpc"}
    goals = torch.stack((traj.positions_nm[0, :, ::10, 0] + 5.0, traj.positions_nm[0, :, ::10, 1]), -1)
    paths = nio.write_run(tmp_path / "run", result, traj, scen, goals_nm=goals)
    assert set(paths) == {"result", "trajectory", "trajectories", "speeds", "separation"}
    for key in ("trajectories", "speeds", "separation"):
        _assert_png(paths[key])
    assert _strict_json(paths["result"])["metrics"]["min_separation_nm"] is None

    paths = nio.write_run(tmp_path / "bare", result, traj, scen, plots=False)
    assert set(paths) == {"result", "trajectory"}
    assert sorted(p.name for p in (tmp_path / "bare").iterdir()) == ["result.json", "trajectory.csv"]
    with pytest.raises(ValueError, match="metrics"):
        nio.write_run(tmp_path / "x", {"scenario": {}}, traj, scen)
    with pytest.raises(ValueError, match="goals_nm"):
        plots.plot_trajectories(traj, scen, tmp_path / "g.png", goals_nm=np.zeros((3, 2, 2)))


def test_comparison_and_field_plots(tmp_path):
    scen = Scenario("two", 300.0, (Aircraft("A", -150.0, 90.0, 0.0, 450.0, 100.0, 90.0, 0.0),
                                   Aircraft("B", -120.0, 90.0, 0.0, 450.0, 100.0, 80.0, 0.0)))
    runs = [("first", synthetic_trajectory(n_steps=30)), ("second", synthetic_trajectory(n_steps=30, seed=1))]
    _assert_png(plots.plot_comparison_trajectories(runs, scen, tmp_path / "cmp.png"))
    x, y, phi, gx, gy = plots.field_grid(n=41)
    inside = np.isfinite(phi)
    assert inside.sum() > 0.7 * 41 * 41 * math.pi / 4
    assert np.nanmin(phi) >= 0 and np.nanmax(phi) <= 1 and np.isfinite(gx[inside]).all()
    assert phi[20, 20] == pytest.approx(0.0, abs=1e-9)  # the goal, at the origin


# ------------------------------------------------------------------------------------ CLI
def test_cli_simulate_builtin_writes_a_complete_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "paper3", "--out", str(out), "--minutes", "5"]) == 0
    for name in ("trajectories.png", "speeds.png", "separation.png"):
        _assert_png(out / name)
    result = _strict_json(out / "result.json")
    assert result["scenario"]["name"] == "paper3"
    m = result["metrics"]
    for key in ("min_separation_nm", "los_count", "max_speed_kt", "min_speed_kt", "speed_violation_fraction",
                "arrival_time_min", "all_arrived", "wall_time_s"):
        assert key in m, key
    assert isinstance(m["min_separation_nm"], float) and m["los_count"] == 0 and m["all_arrived"] is False
    assert m["arrival_time_min"] == {"AC1": None, "AC2": None, "AC3": None}
    csv = nio.read_trajectory_csv(out / "trajectory.csv")
    assert list(csv) == ["AC1", "AC2", "AC3"] and csv["AC1"][-1, 0] == pytest.approx(result["minutes"])
    assert (out / "trajectory.csv").read_text().splitlines()[0] == HEADER
    stdout = capsys.readouterr().out
    assert "min separation" in stdout and str(out) in stdout and "AC1 not arrived" in stdout


def test_cli_simulate_paper_nf_preset(tmp_path, capsys):
    out = tmp_path / "nf"
    assert main(["simulate", "--scenario", "paper3", "--out", str(out), "--minutes", "5", "--preset", "paper-nf",
                 "--no-plots"]) == 0
    model = json.loads((out / "result.json").read_text())["model"]
    assert (model["law"], model["field"]["coupling"], model["gains"]["k_u"]) == ("dnf", "product", 0.015)


@pytest.mark.parametrize("preset, vehicle", [
    ("default", ("dnf-mvp-resume", "always", 1.0, True)),
    ("legacy", ("dnf-saturated", "cleared-plans", None, False)),
])
def test_cli_simulate_flies_the_presets_vehicle(tmp_path, capsys, preset, vehicle):
    out = tmp_path / preset
    assert main(["simulate", "--scenario", "paper3", "--out", str(out), "--minutes", "2", "--preset", preset,
                 "--no-plots"]) == 0
    model = json.loads((out / "result.json").read_text())["model"]
    assert (model["law"], model["speed_envelope"], model["accel_limit_kt_s"], model["filed_speed"]) == vehicle


def test_cli_simulate_scenario_file_single_aircraft(tmp_path, capsys):
    path = _write_json(tmp_path / "solo.json", _scenario_doc())
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", str(path), "--out", str(out), "--minutes", "10",
                 "--dtype", "float32"]) == 0
    result = _strict_json(out / "result.json")
    assert result["scenario"]["name"] == "solo"
    assert result["metrics"]["min_separation_nm"] is None  # inf: nobody to be separated from
    arrival = result["metrics"]["arrival_time_min"]["S1"]
    assert arrival is not None and result["metrics"]["all_arrived"] is True
    rows = nio.read_trajectory_csv(out / "trajectory.csv")["S1"]
    assert rows[-1, 0] == pytest.approx(arrival)
    _assert_png(out / "separation.png")
    assert "single aircraft" in capsys.readouterr().out


@pytest.mark.parametrize("scenario, words", [
    ("unknown-key", ("altitude_ft", "S1")),
    ("nonexistent-scenario", ("unknown scenario", "nonexistent-scenario")),
])
def test_cli_bad_scenario_is_one_line_exit_2(tmp_path, capsys, scenario, words):
    if scenario == "unknown-key":
        scenario = str(_write_json(tmp_path / "bad.json", _scenario_doc(altitude_ft=35000)))
    assert main(["simulate", "--scenario", scenario, "--out", str(tmp_path / "o"), "--minutes", "5"]) == 2
    captured = capsys.readouterr()
    _one_error_line(captured.err, *words)
    assert not (tmp_path / "o" / "result.json").exists()


def test_cli_bad_options_exit_2(tmp_path, capsys):
    assert main(["simulate", "--scenario", "paper3", "--out", str(tmp_path), "--law", "nope"]) == 2
    _one_error_line(capsys.readouterr().err, "nope")
    (tmp_path / "file").write_text("")
    assert main(["simulate", "--scenario", "paper3", "--out", str(tmp_path / "file")]) == 2
    _one_error_line(capsys.readouterr().err, "not a directory")
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--scenario", "paper3"])  # argparse: --out missing
    assert e.value.code == 2


def test_python_m_nftorch_reports_aircraft_outside_workspace_without_traceback(tmp_path):
    path = _write_json(tmp_path / "far.json", _scenario_doc(x_nm=400.0))
    proc = subprocess.run([sys.executable, "-m", "nftorch", "simulate", "--scenario", str(path),
                           "--out", str(tmp_path / "o"), "--minutes", "5"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    _one_error_line(proc.stderr, "S1", "outside the workspace")


def test_cli_field_writes_png(tmp_path, capsys):
    out = tmp_path / "fig" / "field.png"
    assert main(["field", "--out", str(out), "--k", "3", "--heading-deg", "45"]) == 0
    _assert_png(out)
    assert str(out) in capsys.readouterr().out
    assert main(["field", "--out", str(tmp_path / "f.xyz")]) == 2
    _one_error_line(capsys.readouterr().err, "xyz")


def test_cli_interrupt_and_os_errors(tmp_path, capsys, monkeypatch):
    import nftorch.io
    import nftorch.simulation

    def interrupted(*_, **__):
        raise KeyboardInterrupt
    monkeypatch.setattr(nftorch.simulation, "simulate", interrupted)
    assert main(["simulate", "--scenario", "paper3", "--out", str(tmp_path / "a")]) == 130
    assert "interrupted" in capsys.readouterr().err
    monkeypatch.undo()

    def denied(*_, **__):
        raise PermissionError(13, "Permission denied", str(tmp_path / "b" / "trajectory.csv"))
    monkeypatch.setattr(nftorch.io, "write_run", denied)
    assert main(["simulate", "--scenario", "paper3", "--out", str(tmp_path / "b"), "--minutes", "1"]) == 1
    err = capsys.readouterr().err  # the progress bar, then the error
    _one_error_line(err.strip().splitlines()[-1], "trajectory.csv", "Permission denied")
    assert "Traceback" not in err
