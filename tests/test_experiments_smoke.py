"""Smoke tests of the experiment scripts: each runs its ``--quick`` budget end to end in a subprocess,
from the repository as committed (its checkpoints and data).

To add a script, append one ``Case`` to ``CASES``: the script path (from the repository root),
its arguments (``{out}`` is replaced by a fresh temporary directory), the files it must write
there (glob patterns, each must match at least once) and, optionally, text some of them must contain,
whether it is a long one (``slow``: run with ``-m slow``, as ``.ci/run`` does) and a module it
needs (skipped without it). tests/test_entry_points.py fails for a script offering ``--quick``
without a case here.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class Case:
    script: str
    args: tuple[str, ...]
    expect: tuple[str, ...]
    contains: tuple[tuple[str, str], ...] = ()  # (file, text it must contain)
    timeout_s: float = 300.0
    slow: bool = False
    needs: str | None = None  # a module the script needs (the case is skipped without it)


REPRODUCE_FIGS = tuple(f"fig{n:02d}_*.png" for n in range(1, 13))
REPRODUCE_RUNS = ("nf_paper3", "mpc_paper3_feasibility", "mpc_paper3_distance", "mpc_paper3_straightness",
                  "nf_paper6", "mpc_paper6_straightness")

CASES = [
    Case("experiments/reproduce_paper.py", ("--quick", "--out", "{out}"),
         ("table.md", "results.json", "runs/*/result.json") + REPRODUCE_FIGS
         + tuple(f"sep_{r}.png" for r in REPRODUCE_RUNS),
         contains=(("table.md", "## Reading"), ("table.md", "| paper preset (seeds holding) |"),
                   ("table.md", "| reproduced |")) + tuple(("table.md", f"| {r} |") for r in REPRODUCE_RUNS),
         slow=True),
    Case("experiments/ablation.py", ("--quick", "--out", "{out}"),
         ("table.md", "results.json", "same_state_costs.png", "extra_path_vs_plan_time.png", "trajectories_*.png"),
         contains=tuple(("table.md", f"| {m}") for m in ("(a) sampler", "(b) sampler+refine", "(c) sampler, same time",
                                                        "(d) fewer + refine")), slow=True),
    Case("experiments/ablation.py", ("--quick", "--preset", "paper", "--proposal", "checkpoints/proposal_paper.pt",
                                     "--out", "{out}"),
         ("table.md", "results.json", "same_state_costs.png", "trajectories_*.png"),
         contains=tuple(("table.md", f"| {m}") for m in ("(a) sampler", "(b) sampler+refine", "(c) sampler, same time",
                                                        "(d) refine only", "(e) learned-30")), slow=True),
    Case("experiments/refine_sweep.py", ("--quick", "--out", "{out}"), ("table.md", "results.json", "pareto.png"),
         contains=tuple(("table.md", f"| {c} |") for c in ("sampler 16", "sampler 64", "refine 1x top-1",
                                                          "refine 2x top-2")), slow=True),
    Case("experiments/refine_sweep.py", ("--quick", "--preset", "paper", "--out", "{out}"),
         ("table.md", "results.json", "pareto.png"),
         contains=tuple(("table.md", f"| {c} |") for c in ("sampler 16", "refine 1x top-1")), slow=True),
    Case("experiments/faults.py", ("--quick", "--out", "{out}"), ("table.md", "results.json", "faults.png"),
         contains=tuple(("table.md", f"| {c} |") for c in ("nominal", "link-loss", "stale", "no-plan", "noise",
                                                          "wind-30-nominal", "wind-30-expected")), slow=True),
    Case("experiments/train_proposal.py", ("--quick", "--out", "{out}"), ("proposal.pt", "proposal.json")),
    Case("experiments/eval_proposal.py", ("--quick", "--checkpoint", "checkpoints/proposal.pt", "--out", "{out}"),
         ("table.md", "results.json", "samples_to_quality.png"), contains=(("table.md", "| learned |"),), slow=True),
    Case("experiments/bench_backup.py", ("--quick", "--out", "{out}"), ("bench_backup.md", "bench_backup.json"), slow=True),
    Case("experiments/bench.py", ("--quick", "--out", "{out}"), ("bench.md", "bench.json", "performance_scaling.png"),
         contains=(("bench.md", "## "),), slow=True),
    Case("experiments/compare_bluesky.py", ("--scenario", "paper3", "--quick", "--out", "{out}"),
         ("table.md",), slow=True, needs="bluesky"),
    Case("experiments/bluesky_gym.py", ("--quick", "--out", "{out}"), ("table.md", "results.json", "bluesky_gym.png"),
         contains=tuple(("table.md", f"| {e} | {p}") for e in ("SectorCREnv-v0", "HorizontalCREnv-v0")
                        for p in ("nftorch", "BlueSky MVP", "straight")), slow=True, needs="bluesky_gym"),
    Case("experiments/traffic_benchmark.py", ("--quick", "--out", "{out}"),
         ("table.md", "summary.json", "results.jsonl", "extra_path_delay.png", "frontier.png", "tracks_nftorch.png"),
         contains=tuple(("table.md", f"| {p} |") for p in ("straight", "nftorch", "paper")), slow=True),
    Case("experiments/traffic_benchmark.py", ("--quick", "--family", "flows", "--planners", "straight,nftorch",
                                              "--out", "{out}"),
         ("table.md", "summary.json", "results.jsonl", "flows.png", "flows_plan_time.png", "flows_worst_nftorch.png"),
         contains=tuple(("table.md", f"| D = 1 | {p} |") for p in ("straight", "nftorch")), slow=True),
    Case("experiments/unassisted.py", ("--quick", "--out", "{out}"),
         ("table.md", "results.jsonl", "summary.json", "closest.png"),
         contains=tuple(("table.md", f"| {s} | 3.5 | {b} |") for s in ("random", "traffic", "rings", "recorded")
                        for b in ("30", "none"))),
    Case("experiments/real_traffic.py", ("--quick", "--out", "{out}"),
         ("table.md", "results.json", "map.png", "snapshots.png"),
         contains=tuple(("table.md", f"| {w} |") for w in ("recorded", "straight", "nftorch")), slow=True,
         needs="traffic"),
    Case("experiments/recorded_levels.py", ("--quick", "--out", "{out}"),
         ("table.md", "census.jsonl", "levels.jsonl", "levels.png", "scenarios/fl340/*.json"),
         contains=(("table.md", "## Census of the flattened snapshots"),)
         + tuple(("table.md", f"| {w} | 3 |") for w in ("straight", "nftorch", "field alone")), slow=True,
         needs="traffic"),
    Case("experiments/recorded_day.py", ("--quick", "--out", "{out}"),
         ("table.md", "results.json", "day_tracks.png", "day_in_air.png", "scenarios/fl380/*.json"),
         contains=tuple(("table.md", f"| {s} | {w} |") for s in ("flat", "fl380") for w in ("recorded", "onboard", "nftorch")),
         slow=True, needs="traffic"),
]


def _param(case: Case):
    marks = [pytest.mark.slow] if case.slow else []
    if case.needs and importlib.util.find_spec(case.needs) is None:
        marks.append(pytest.mark.skip(reason=f"{case.needs} is not installed"))
    variant = next((case.args[case.args.index(opt) + 1] for opt in ("--preset", "--family") if opt in case.args), None)
    return pytest.param(case, marks=marks, id=Path(case.script).stem + (f"-{variant}" if variant else ""))


@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_experiment_script_runs(case: Case, tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = [a.replace("{out}", str(out)) for a in case.args]
    proc = subprocess.run([sys.executable, case.script, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=case.timeout_s)
    assert proc.returncode == 0, f"{case.script} exited {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\n" \
                                 f"stderr:\n{proc.stderr[-3000:]}"
    for pattern in case.expect:
        matches = sorted(out.glob(pattern))
        assert matches, f"{case.script}: nothing matches {pattern} in {out}"
        for m in matches:
            assert m.stat().st_size > 0, f"{m} is empty"
            if m.suffix == ".png":
                assert m.read_bytes()[:8] == PNG_MAGIC, f"{m} is not a PNG"
    for name, text in case.contains:
        assert text in (out / name).read_text(encoding="utf-8"), f"{case.script}: {name} lacks {text!r}"

