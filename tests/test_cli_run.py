"""Tests of ``nftorch run`` (the MPC closed loop from the command line) and ``nftorch animate``.

Budgets are tiny (16 samples, horizon 2, 9 simulated minutes = 3 MPC steps of T = 3 min) so the
whole module runs in seconds.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nftorch import MPCConfig

from nftorch import io as nio
from nftorch.cli import main
from cli_helpers import one_error_line as _one_error_line

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
HEADER = "t_min,id,x_nm,y_nm,heading_deg,speed_kt"
SMALL = ["--samples", "16", "--horizon", "2", "--max-minutes", "9"]


def _run(out: Path, *extra: str, scenario: str = "paper3") -> int:
    return main(["run", "--scenario", scenario, "--out", str(out), *SMALL, *extra])


def _strict_json(path: Path) -> dict:
    def refuse(token):
        raise AssertionError(f"non-strict JSON constant {token} in {path}")
    return json.loads(path.read_text(), parse_constant=refuse)


def _strip_timing(obj):
    """``obj`` without wall-clock measurements: keys containing "time" that are in seconds
    (``wall_time_s``, ``plan_time_s``, ``rollout_time_s``, ``chain_time_s``), recursively."""
    if isinstance(obj, dict):
        return {k: _strip_timing(v) for k, v in obj.items() if not ("time" in k and k.endswith("_s"))}
    if isinstance(obj, list):
        return [_strip_timing(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """One small complete run with plots (shared by the tests that only read it)."""
    out = tmp_path_factory.mktemp("run") / "paper3"
    assert _run(out, "--seed", "3") == 0
    return out


# ------------------------------------------------------------------------------------ run
def test_run_writes_every_file_with_the_required_keys(run_dir, capsys):
    for name in ("trajectories.png", "speeds.png", "separation.png"):
        path = run_dir / name
        assert path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 5000, name
    result = _strict_json(run_dir / "result.json")
    for key in ("scenario", "mode", "complete", "planner", "mpc_steps", "plan_time_s", "fallback_steps",
                "metrics", "steps", "minutes"):
        assert key in result, key
    assert result["mode"] == "mpc" and result["complete"] is True
    assert result["scenario"]["name"] == "paper3"
    planner = MPCConfig.from_dict(result["planner"])
    assert (planner.search.samples, planner.horizon, planner.max_minutes, planner.seed) == (16, 2, 9.0, 3)
    assert (planner.cost, planner.sampling_time_min, planner.search.warm_start) == ("detour", 3.0, True)
    assert result["mpc_steps"] == 3 == len(result["steps"])  # 9 min / T = 3 min, nobody arrives
    assert isinstance(result["plan_time_s"], float) and result["plan_time_s"] > 0
    assert isinstance(result["fallback_steps"], list)
    for step in result["steps"]:
        for key in ("best_cost", "feasible_count", "fallback", "acceptance_rate", "plan_time_s"):
            assert key in step, key
    for key in ("min_separation_nm", "los_count", "arrival_time_min", "all_arrived", "wall_time_s"):
        assert key in result["metrics"], key
    assert result["minutes"] == pytest.approx(9.0)
    lines = (run_dir / "trajectory.csv").read_text().splitlines()
    assert lines[0] == HEADER
    csv = nio.read_trajectory_csv(run_dir / "trajectory.csv")
    assert list(csv) == ["AC1", "AC2", "AC3"]
    assert csv["AC1"][-1, 0] == pytest.approx(9.0)


def test_run_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "o"
    assert _run(out, "--no-plots") == 0
    stdout = capsys.readouterr().out
    for words in ("min separation", "MPC steps: 3", "plan time", "fallback steps", "cost detour", str(out)):
        assert words in stdout, words
    assert sorted(p.name for p in out.iterdir()) == ["result.json", "trajectory.csv"]  # --no-plots


def test_run_options_reach_the_planner(tmp_path):
    out = tmp_path / "o"
    assert _run(out, "--cost", "straightness-reg", "--seed", "5", "--sampling-time", "1.5", "--dtype", "float64",
                "--acceptance", "printed", "--no-warm-start", "--turn-rate-bank-deg", "30", "--no-plots",
                "--speed-envelope", "off", scenario="ring-2") == 0
    result = _strict_json(out / "result.json")
    p = MPCConfig.from_dict(result["planner"])
    assert (p.cost, p.seed, p.sampling_time_min, p.dtype, p.search.acceptance, p.search.warm_start,
            p.turn_rate_limit_bank_deg) == ("straightness-reg", 5, 1.5, "float64", "printed", False, 30.0)
    assert result["mpc_steps"] == 6 and result["scenario"]["name"] == "ring-2"
    assert p.model.speed_envelope == "off"


def test_same_seed_is_reproducible_and_another_seed_differs(tmp_path):
    dirs = {}
    for name, seed in (("a", "0"), ("b", "0"), ("c", "1")):
        dirs[name] = tmp_path / name
        # the paper's planner without the warm start, so that every candidate is a seeded draw (the
        # default resolver flies paper3's first minutes on its direct plans whatever the seed)
        assert _run(dirs[name], "--seed", seed, "--no-plots", "--no-warm-start", "--preset", "paper") == 0
    results = {k: _strip_timing(_strict_json(d / "result.json")) for k, d in dirs.items()}
    csvs = {k: (d / "trajectory.csv").read_bytes() for k, d in dirs.items()}
    assert results["a"] == results["b"]
    assert csvs["a"] == csvs["b"]
    assert csvs["a"] != csvs["c"]
    assert results["a"]["steps"] != results["c"]["steps"]


@pytest.mark.parametrize("option", [
    ["--samples", "0"], ["--samples", "2.5"], ["--cost", "nope"], ["--horizon", "-1"], ["--horizon", "0"],
    ["--sampling-time", "0"], ["--max-minutes", "nan"], ["--seed", "-1"], ["--dtype", "float16"],
    ["--acceptance", "sometimes"], ["--turn-rate-bank-deg", "-5"], ["--repair-rounds", "-1"], ["--repair", "greedy"],
    ["--repair-max-violation", "-1"], ["--horizon", "51"], ["--turn-rate-bank-deg", "85"],
    ["--sampling-time", "0.25"], ["--select", "best"], ["--wind-quantile", "1.5"], ["--refine-steps", "-2"],
    ["--repair-max-violation", "inf"], ["--repair-max-violation", "never"], ["--fallback-tolerance", "-0.5"],
    ["--fallback-tolerance", "nan"], ["--fallback-heading-goal-range", "0"], ["--fallback-heading-goal-range", "-1"],
    ["--fallback-heading-goal-range", "far"], ["--terminal-range", "0"], ["--terminal-range", "near"],
])
def test_bad_options_are_argparse_usage_errors(tmp_path, capsys, option):
    with pytest.raises(SystemExit) as e:
        main(["run", "--scenario", "paper3", "--out", str(tmp_path / "o"), *option])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    flag = last.removeprefix("nftorch run: error: argument ").split(":")[0]  # the flag and its alias
    assert option[0] in flag.split("/"), err
    assert err.startswith("usage: nftorch run")
    assert not (tmp_path / "o").exists()


def test_repair_options_reach_the_planner(tmp_path):
    out = tmp_path / "o"
    assert _run(out, "--repair-rounds", "2", "--repair", "min-conflict-merge",
                "--repair-max-violation", "3000", "--no-plots") == 0
    planner = _strict_json(out / "result.json")["planner"]
    assert planner["repair"] == {"rounds": 2, "mode": "min-conflict-merge", "max_violation": 3000.0}


@pytest.mark.parametrize("given, expected", [([], 3000.0), (["--repair-max-violation", "none"], None),
                                             (["--repair-max-violation", "250"], 250.0)])
def test_the_repair_limit_defaults_to_3000_and_none_lifts_it(tmp_path, given, expected):
    out = tmp_path / "o"
    assert _run(out, "--samples", "8", "--horizon", "2", "--max-minutes", "6", "--no-plots", *given) == 0
    assert _strict_json(out / "result.json")["planner"]["repair"]["max_violation"] == expected


@pytest.mark.parametrize("given, expected", [([], 0.25), (["--fallback-tolerance", "0"], 0.0),
                                             (["--fallback-tolerance", "1.5"], 1.5), (["--preset", "paper"], 0.0)])
def test_the_fallback_tolerance_reaches_the_planner(tmp_path, given, expected):
    out = tmp_path / "o"
    assert _run(out, "--samples", "8", "--horizon", "2", "--max-minutes", "6", "--no-plots", *given) == 0
    assert _strict_json(out / "result.json")["planner"]["fallback"]["tolerance"] == expected


@pytest.mark.parametrize("given, expected", [([], 0.1), (["--fallback-heading-goal-range", "0.2"], 0.2),
                                             (["--fallback-heading-goal-range", "none"], None), (["--preset", "paper"], None)])
def test_the_fallback_field_reaches_the_model(tmp_path, given, expected):
    out = tmp_path / "o"
    assert _run(out, "--samples", "8", "--horizon", "2", "--max-minutes", "6", "--no-plots", *given) == 0
    assert _strict_json(out / "result.json")["planner"]["model"]["fallback_heading_goal_range"] == expected


@pytest.mark.parametrize("given, expected", [([], 20.0), (["--terminal-range", "12.5"], 12.5),
                                             (["--terminal-range", "none"], None), (["--preset", "paper"], None)])
def test_the_terminal_range_reaches_the_model(tmp_path, given, expected):
    out = tmp_path / "o"
    assert _run(out, "--samples", "8", "--horizon", "2", "--max-minutes", "6", "--no-plots", *given) == 0
    assert _strict_json(out / "result.json")["planner"]["model"]["terminal_range_nm"] == expected


@pytest.mark.parametrize("option, words", [
    (["--dt-min", "0.2", "--sampling-time", "0.3"], ("sampling_time_min", "multiple")),  # each alone is fine
    (["--select", "chain"], ("local", "select='candidate'")),  # the local proposal has no density
])
def test_bad_planner_settings_are_one_line_errors(tmp_path, capsys, option, words):
    assert main(["run", "--scenario", "paper3", "--out", str(tmp_path / "o"), *option]) == 2
    _one_error_line(capsys.readouterr().err, *words)
    assert not (tmp_path / "o").exists()  # validated before the output directory is made


def test_bad_scenario_is_a_one_line_error(tmp_path, capsys):
    assert _run(tmp_path / "o", scenario="no-such-scenario") == 2
    _one_error_line(capsys.readouterr().err, "unknown scenario")


def test_interrupt_after_one_step_writes_a_partial_run_and_exits_130(tmp_path, capsys, monkeypatch):
    from nftorch.planner import MPCPlanner

    real_plan, calls = MPCPlanner.plan, []

    def plan(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_plan(self, *args, **kwargs)

    monkeypatch.setattr(MPCPlanner, "plan", plan)
    out = tmp_path / "o"
    assert _run(out, "--no-plots") == 130
    result = _strict_json(out / "result.json")
    assert result["complete"] is False and result["mpc_steps"] == 1 and len(result["steps"]) == 1
    assert result["minutes"] == pytest.approx(3.0)
    csv = nio.read_trajectory_csv(out / "trajectory.csv")
    assert csv["AC1"][-1, 0] == pytest.approx(3.0)
    captured = capsys.readouterr()
    assert "interrupted" in captured.err and "Traceback" not in captured.err
    assert "MPC steps: 1" in captured.out


def test_interrupt_before_any_step_exits_130_without_output(tmp_path, capsys, monkeypatch):
    from nftorch.planner import MPCPlanner

    def plan(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(MPCPlanner, "plan", plan)
    out = tmp_path / "o"
    assert _run(out) == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == "nftorch: interrupted" and "Traceback" not in err
    assert not (out / "result.json").exists()


# -------------------------------------------------------------------------------- animate
def _gif_frames(path: Path) -> tuple[int, tuple[int, int], int]:
    from PIL import Image

    assert path.read_bytes()[:4] == b"GIF8", path
    with Image.open(path) as im:
        return im.n_frames, im.size, im.info.get("duration")


def test_animate_writes_a_gif(run_dir, capsys):
    assert main(["animate", str(run_dir)]) == 0
    n, size, duration = _gif_frames(run_dir / "animation.gif")
    assert n == 10  # t = 0, 1, ..., 9 min
    assert size[0] >= 400 and size[1] >= 300 and duration == 100  # 10 fps
    assert "animation.gif" in capsys.readouterr().out


def test_animate_options(run_dir, tmp_path):
    out = tmp_path / "sub" / "a.gif"
    assert main(["animate", str(run_dir), "--out", str(out), "--fps", "4", "--every-min", "2"]) == 0
    n, _, duration = _gif_frames(out)
    assert n == 6 and duration == 250  # 0, 2, 4, 6, 8 and the last instant, 9 min


def test_animate_a_simulate_run(tmp_path):
    out = tmp_path / "sim"
    assert main(["simulate", "--scenario", "paper3", "--out", str(out), "--minutes", "3", "--no-plots"]) == 0
    assert main(["animate", str(out), "--every-min", "0.5"]) == 0
    assert _gif_frames(out / "animation.gif")[0] == 7


def test_animate_bad_directories_are_one_line_errors(tmp_path, capsys, run_dir):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["animate", str(empty)]) == 2
    _one_error_line(capsys.readouterr().err, str(empty / "result.json"), "missing")
    assert main(["animate", str(tmp_path / "nope")]) == 2
    _one_error_line(capsys.readouterr().err, "nope")

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "trajectory.csv").write_bytes((run_dir / "trajectory.csv").read_bytes())
    (bad / "result.json").write_text("{not json")
    assert main(["animate", str(bad)]) == 2
    _one_error_line(capsys.readouterr().err, str(bad / "result.json"), "JSON")

    (bad / "result.json").write_bytes((run_dir / "result.json").read_bytes())
    (bad / "trajectory.csv").write_text("a,b,c\n1,2,3\n")
    assert main(["animate", str(bad)]) == 2
    _one_error_line(capsys.readouterr().err, str(bad / "trajectory.csv"))

    (bad / "trajectory.csv").write_text(HEADER + "\n")
    assert main(["animate", str(bad)]) == 2
    _one_error_line(capsys.readouterr().err, "trajectory.csv")
    assert not (bad / "animation.gif").exists()

    assert main(["animate", str(run_dir), "--out", str(tmp_path / "a.mp4")]) == 2
    _one_error_line(capsys.readouterr().err, ".gif")
    with pytest.raises(SystemExit) as e:
        main(["animate", str(run_dir), "--fps", "0"])
    assert e.value.code == 2


def test_refinement_faults_and_proposal_options(tmp_path, capsys):
    out = tmp_path / "rf"
    assert _run(out, "--refine-steps", "2", "--refine-top-k", "2", "--fault", "link-loss:3-6",
                "--fault", "noise:1,1,5", "--fault-seed", "3") == 0
    result = _strict_json(out / "result.json")
    assert result["planner"]["refine"]["steps"] == 2 and result["planner"]["refine"]["top_k"] == 2
    assert [f["kind"] for f in result["faults"]["faults"]] == ["link-loss", "noise"]
    assert any(set(e["uplink"].values()) == {"blocked"} for e in result["faults"]["uplink"])
    capsys.readouterr()
    assert _run(tmp_path / "bad", "--fault", "no-plan:AC9") == 2
    _one_error_line(capsys.readouterr().err, "AC9")
    assert _run(tmp_path / "bad2", "--proposal", str(tmp_path / "missing.pt")) == 2
    _one_error_line(capsys.readouterr().err, "missing.pt")


def test_run_summary_names_fallback_steps():
    from nftorch.cli import format_run_summary

    base = {"planner": MPCConfig().to_dict(), "mpc_steps": 4, "plan_time_s": 2.0, "fallback_steps": []}
    assert "fallback steps: none" in format_run_summary(base) and "60 samples in 2 rounds" in format_run_summary(base)
    text = format_run_summary({**base, "fallback_steps": [3]})
    assert "fallback steps: 1 (3)" in text
    assert "plain field" not in text
    steps = [{"plain_field": False}, {"plain_field": True}, {"plain_field": False}, {"plain_field": True}]
    text = format_run_summary({**base, "fallback_steps": [1, 2, 3], "steps": steps})
    assert "fallback steps: 3 (1, 2, 3), 2 in the plain field" in text
