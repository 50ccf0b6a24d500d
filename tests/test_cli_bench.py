"""``nftorch bench``: a real subcommand whose own parser reads the words after it.

Global options come first (``nftorch --threads 2 bench --quick``); the bench's options, ``--help``
included, are the bench's. The benchmark is the checkout's ``experiments/bench.py``, run as a script;
nothing in the package imports it, and an install without a checkout says where it lives.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from nftorch import cli

REPO = Path(__file__).resolve().parents[1]


def test_bench_help_after_global_options_is_the_bench_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--threads", "1", "bench", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: nftorch bench") and "--quick" in out and "--only" in out


def test_bench_runs_the_checkouts_script_with_its_arguments_after_the_global_options(monkeypatch):
    import runpy

    seen = []

    def run_path(path, init_globals=None, run_name=None):
        seen.append((path, sys.argv[1:], init_globals, run_name))
        raise SystemExit(7)  # what the script's sys.exit(main(...)) raises

    monkeypatch.setattr(runpy, "run_path", run_path)
    argv = list(sys.argv)
    for words in (["--threads", "2", "bench", "--quick", "--only", "e2e"], ["bench"]):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(words)
        assert exit_info.value.code == 7
        assert sys.argv == argv  # restored
    script = str(REPO / "experiments" / "bench.py")
    assert seen == [(script, ["--threads", "2", "--quick", "--only", "e2e"], {"PROG": "nftorch bench"}, "__main__"),
                    (script, ["--threads", "1"], {"PROG": "nftorch bench"}, "__main__")]


def test_without_a_checkout_bench_says_where_the_benchmark_lives(tmp_path):
    shutil.copytree(REPO / "nftorch", tmp_path / "nftorch", ignore=shutil.ignore_patterns("__pycache__"))
    code = ("import sys, nftorch; from nftorch import cli; "
            f"assert nftorch.__file__.startswith({str(tmp_path)!r}), nftorch.__file__; sys.exit(cli.main(['bench']))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("nftorch: error: ")
    assert "source repository's experiments/bench.py" in proc.stderr


def test_bench_options_are_checked_by_the_bench(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--threads", "1", "bench", "--only", "no-such-section"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'no-such-section'" in capsys.readouterr().err


def test_unknown_options_are_still_refused(capsys):
    for argv in (["--bogus", "bench"], ["field", "--out", "x.png", "--bogus"]):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
        assert exit_info.value.code == 2
        assert "unrecognized arguments: --bogus" in capsys.readouterr().err
