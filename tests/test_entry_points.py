"""Every entry point a user types answers ``--help``, and every experiment's ``--quick`` budget is run.

The scripts are those of ``experiments/`` with a ``__main__`` block and the subcommands those of
:func:`nftorch.cli.build_parser`, both discovered, so a new one is covered without touching this
file. The ``--quick`` runs themselves are the cases of ``tests/test_experiments_smoke.py``; here a
script offering ``--quick`` without a case there fails.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest

from experiment_scripts import load_experiment
from nftorch import MPCConfig, cli
from test_experiments_smoke import CASES

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in (REPO / "experiments").glob("*.py")
                 if re.search(r"^if __name__ == ['\"]__main__['\"]", p.read_text(encoding="utf-8"), re.M))


def subcommands() -> list[str]:
    actions = [a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(actions) == 1
    return sorted(actions[0].choices)


def test_discovery_finds_the_entry_points():
    assert {"train_proposal.py", "ablation.py", "bench.py"} <= {p.name for p in SCRIPTS}
    assert {"run", "simulate", "bench", "export-scn"} <= set(subcommands())


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_experiment_help(script: Path) -> None:
    proc = subprocess.run([sys.executable, str(script.relative_to(REPO)), "--help"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{script.name} --help exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    assert proc.stdout.strip().startswith("usage:"), proc.stdout[:500]
    if re.search(r"^\s+--quick\b", proc.stdout, re.M):
        smoke = {c.script for c in CASES}
        assert f"experiments/{script.name}" in smoke, \
            f"{script.name} has --quick but no case in tests/test_experiments_smoke.py"


def test_nftorch_help_as_installed():
    proc = subprocess.run([sys.executable, "-m", "nftorch", "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for name in subcommands():
        assert name in proc.stdout


@pytest.mark.parametrize("command", subcommands())
def test_subcommand_help(command: str, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main([command, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: nftorch {command}"), out[:500]
    assert "--" in out.split("\n", 1)[1], f"nftorch {command} --help lists no options:\n{out}"


def test_a_percent_in_an_option_docstring_is_shown_as_written():
    from dataclasses import dataclass

    common = load_experiment("common")

    @dataclass
    class Args:
        lr: float = 0.1
        """decays to 5% (of %(default)s, %d)"""

    assert "decays to 5% (of %(default)s, %d)" in " ".join(common.build_parser(Args).format_help().split())


def test_an_on_off_flag_says_which_way_it_goes():
    from dataclasses import dataclass

    @dataclass
    class Args:
        bluesky: bool = True
        """also fly BlueSky MVP"""
        quick: bool = False
        """tiny budget"""

    parser = load_experiment("common").build_parser(Args)
    text = " ".join(parser.format_help().split())
    assert "--no-bluesky turn off (on by default): also fly BlueSky MVP" in text
    assert "--quick tiny budget (off by default)" in text
    assert "default: True" not in text and "default: False" not in text
    assert parser.parse_args(["--no-bluesky"]).bluesky is False and parser.parse_args([]).bluesky is True


def quickstart_commands() -> list[str]:
    """The commands between README.md's quickstart markers (what .ci/run runs)."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    block = re.search(r"^<!-- quickstart.*?-->\n(.*?)^<!-- /quickstart -->", text, re.S | re.M)
    assert block, "README.md lacks the <!-- quickstart --> ... <!-- /quickstart --> block"
    return [line for line in block.group(1).splitlines() if line.strip() and not line.startswith("```")]


def test_readme_quickstart_is_install_and_run_then_the_tests():
    install_and_run, tests = quickstart_commands()
    steps = [s.strip() for s in install_and_run.split("&&")]
    assert steps[:2] == ["pip install torch==2.13.0", 'pip install -e ".[test]"']
    assert steps[2].startswith("nftorch run ") and len(steps) == 3
    args = cli.build_parser().parse_args(steps[2].split()[1:])
    assert args.command == "run"
    # the suite on both cores: pytest-xdist's -n must come from the extra the first line installs
    assert tests == "python -m pytest -n 2"
    pyproject = (REPO / "pyproject.toml").read_text(encoding="utf-8")
    assert re.search(r'^test = \[[^\]]*"pytest-xdist', pyproject, re.M), "the test extra lacks pytest-xdist"


def test_real_traffic_map_time_takes_a_time_of_day_and_names_the_choices_when_it_matches_none():
    from datetime import datetime, timezone
    from types import SimpleNamespace

    from nftorch.errors import ConfigError

    snaps = [SimpleNamespace(time=datetime(2018, 8, 1, h, tzinfo=timezone.utc),
                             scenario=SimpleNamespace(name=f"switzerland-20180801T{h:02d}00Z")) for h in (11, 12)]
    pick = load_experiment("real_traffic").map_snapshot
    assert pick(snaps, "12:00") is snaps[1]  # a time of day (it crashed with StopIteration)
    assert pick(snaps, "2018-08-01T11") is snaps[0]
    assert pick(snaps, "switzerland-20180801T1200Z") is snaps[1]
    with pytest.raises(ConfigError, match="11:00, 12:00"):
        pick(snaps, "13:00")


def test_the_fault_study_flies_the_default_planners_own_search_unless_told():
    faults = load_experiment("faults")
    horizon = MPCConfig().horizon
    assert faults.base_config(faults.Args(), horizon).search == MPCConfig().search
    assert faults.base_config(faults.Args(samples=300), horizon).search.samples == 300


def test_the_ablations_equal_time_sampler_is_calibrated_on_the_configuration_it_flies(monkeypatch):
    """Row (c) of the default preset searches in rounds of the default's size; its calibration must time that
    configuration, not the same samples in the default's two rounds (which cost a fraction of it)."""
    ablation = load_experiment("ablation")
    args = ablation.resolved(ablation.Args(preset="default"))
    base = ablation.base_config(args, 0)
    timed = []

    def fake_time(config, scenario):  # plan time grows with the rollouts a step makes
        timed.append(config)
        return 0.3 * config.search.rounds

    monkeypatch.setattr(ablation, "_time_per_step", fake_time)
    n, _ = ablation.calibrate_same_time(args, base, None, args.samples, 0.6, 2.4)
    flown = ablation.methods(args, base, n)["(c) sampler, same time"]
    assert any(c.search == flown.search for c in timed)
    assert flown.search.rounds == ablation._rounds(n) > base.search.rounds
