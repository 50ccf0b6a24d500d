"""Experiments never overwrite committed results unless asked: a ``--quick`` (smoke) run given no
``--out`` writes under ``runs/<script>/`` (gitignored), a full run keeps its committed default, and an
explicit ``--out`` is obeyed. The rule is ``experiments/common.default_out``.

The fast tests read each script's options (its ``Args`` dataclass through ``common.parse_args``, or
the benchmark's ``options``) without running it; the slow ones run a few scripts end to end from the
checkout and check that ``git status`` of experiments/results is what it was.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from experiment_scripts import load_experiment

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.stem for p in (REPO / "experiments").glob("*.py")
                 if re.search(r"^if __name__ == ['\"]__main__['\"]", p.read_text(encoding="utf-8"), re.M))


def out_dir(script: str, argv: list[str]) -> str | None:
    """The output directory ``experiments/SCRIPT.py ARGV`` would write to; None: it takes no ``--quick``."""
    mod = load_experiment(script)
    if hasattr(mod, "options"):  # an argparse script (the benchmark)
        return mod.options(argv).out
    fields = set(getattr(mod.Args, "__dataclass_fields__", ()))
    if "quick" not in fields:
        return None
    assert "out" in fields, f"{script}.py has --quick but no --out"
    return load_experiment("common").parse_args(mod.Args, argv).out


def test_discovery_finds_the_scripts():
    assert {"ablation", "bench", "faults", "eval_proposal", "real_traffic", "recorded_levels"} <= set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_quick_run_writes_under_runs_unless_given_out(script: str) -> None:
    quick = out_dir(script, ["--quick"])
    if quick is None:
        assert "--quick" not in (REPO / "experiments" / f"{script}.py").read_text(encoding="utf-8")
        pytest.skip(f"{script}.py has no --quick")
    assert Path(quick) == Path("runs") / script, quick
    full = out_dir(script, [])
    assert full is not None and Path(full).parts[:1] != ("runs",), full  # a full run: its committed default
    assert out_dir(script, ["--quick", "--out", "elsewhere/x"]) == "elsewhere/x"
    assert out_dir(script, ["--out=elsewhere/y", "--quick"]) == "elsewhere/y"


def test_runs_is_ignored_by_git():
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    proc = subprocess.run(["git", "check-ignore", "-q", "runs/ablation/table.md"], cwd=REPO)
    assert proc.returncode == 0, "runs/ is not ignored by .gitignore"


def test_default_out():
    common = load_experiment("common")
    assert common.default_out("ablation", "experiments/results/ablation", quick=True) == "runs/ablation"
    assert common.default_out("ablation", "experiments/results/ablation", quick=False) == "experiments/results/ablation"


def _results_status() -> str:
    return subprocess.run(["git", "status", "--porcelain", "--", "experiments/results"], cwd=REPO,
                          capture_output=True, text=True, check=True).stdout


QUICK_RUNS = {  # a cheap script, the one of issue 35 (ablation.py --quick overwrote its results), the bench and
    # the traffic benchmark's density family (issue 33), whose committed results sit beside the benchmark's
    "unassisted": ([sys.executable, "experiments/unassisted.py", "--quick"], "runs/unassisted", "table.md"),
    "traffic-dense": ([sys.executable, "experiments/traffic_benchmark.py", "--quick", "--family", "dense"],
                      "runs/traffic_benchmark", "dense.png"),
    "ablation": ([sys.executable, "experiments/ablation.py", "--quick"], "runs/ablation", "table.md"),
    "nftorch-bench": ([sys.executable, "-m", "nftorch", "bench", "--quick", "--only", "io"], "runs/bench", "bench.md"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(QUICK_RUNS))
def test_a_quick_run_leaves_the_committed_results_untouched(name: str) -> None:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    command, out, written = QUICK_RUNS[name]
    before = _results_status()
    target = REPO / out / written
    target.unlink(missing_ok=True)
    proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _results_status() == before, f"{' '.join(command[1:])} changed experiments/results"
    assert target.is_file(), f"{' '.join(command[1:])} wrote no {out}/{written}"
