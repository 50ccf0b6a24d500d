"""Campaign engines on this machine: encounters per hour and overhead per encounter (issue 17).

    python experiments/campaign_bench.py                     # ~10 min on 2 cores
    python experiments/campaign_bench.py --no-ray            # local engines only

Two encounter sets, each run in one invocation on every engine (in-process, local 1 worker, local
2 workers, Ray with 2 CPUs), so the ratios come from one run:

* throughput: ``throughput_spec`` with ``samples`` proposals per step and ``max_minutes``;
  encounters per hour = encounters / campaign wall time (start-up included).
* overhead: ``overhead_spec`` on a trivial budget (1 proposal, horizon 1, one MPC step), where
  an encounter's own work is a fraction of a second. Start-up = time from the campaign's start to
  its ``workers``-th row (every worker started and done one encounter). Overhead per encounter =
  worker-seconds per row over the second half of the rows (steady state) minus the mean time those
  rows' encounters took inside their workers (same rows, same moment, same machine load): what
  the engine adds to each encounter (pickling, queueing, the parent writing rows and trajectories).

Writes ``bench.json`` and ``bench.md`` into ``--out`` (default a temporary directory).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import fmt, markdown_table, parse_args  # noqa: E402

import torch  # noqa: E402

from nftorch import MPCConfig  # noqa: E402
from nftorch.campaign import parse_spec, run_campaign  # noqa: E402
from nftorch.campaign.config import planner_to_dict  # noqa: E402
from nftorch.campaign.store import read_rows, read_sessions  # noqa: E402
from nftorch.campaign.worker import Task, run_encounter  # noqa: E402
from nftorch.io import atomic_write_text, write_result_json  # noqa: E402


@dataclass
class Args:
    """Encounters per hour and per-encounter overhead of the campaign engines."""

    throughput_spec: str = "random-2..4:0-11"
    """encounters of the throughput measurement"""
    samples: int = 50
    """proposals per MPC step in the throughput measurement"""
    max_minutes: float = 60.0
    """simulated time limit per encounter in the throughput measurement"""
    overhead_spec: str = "random-2..3:0-47"
    """encounters of the overhead measurement (trivial budget)"""
    ray: bool = True
    """also measure the Ray engine (needs pip install -e '.[ray]')"""
    out: str = ""
    """output directory (default: a temporary one)"""


TRIVIAL = MPCConfig().with_options(samples=1, horizon=1, max_minutes=3.0)


def _in_process(spec: str, planner: MPCConfig) -> float:
    """Seconds per encounter of ``spec`` run one after another in this process (no engine)."""
    task = Task(planner=planner_to_dict(planner))
    encounters = parse_spec(spec)
    run_encounter(encounters[0], task)  # warm-up: imports and first-call costs
    started = time.perf_counter()
    for e in encounters:
        run_encounter(e, task)
    return (time.perf_counter() - started) / len(encounters)


def _campaign(spec: str, planner: MPCConfig, out: Path, engine: str, workers: int) -> dict:
    started = time.perf_counter()
    summary = run_campaign(spec, out, planner=planner, engine=engine, workers=workers, progress=False, report=False)
    wall = time.perf_counter() - started
    rows = list(read_rows(out).values())
    session_start = read_sessions(out)[0]["started_utc"]
    rows.sort(key=lambda r: r["finished_utc"])
    done = [r["finished_utc"] - session_start for r in rows]  # (n,) seconds since the start
    half = len(done) // 2
    steady = late = None
    if len(done) - 1 > half:
        steady = (done[-1] - done[half]) * workers / (len(done) - 1 - half)
        late = sum(r["wall_time_s"] or 0.0 for r in rows[half + 1:]) / (len(done) - 1 - half)
    return {"engine": engine, "workers": workers, "encounters": summary.ran, "failed": summary.failed,
            "wall_s": wall, "startup_s": done[min(workers, len(done)) - 1], "per_hour": summary.ran / wall * 3600.0,
            "steady_worker_s": steady, "steady_in_worker_s": late,
            "encounter_s": sum(r["wall_time_s"] or 0.0 for r in rows) / len(rows), "load_avg_1min": os.getloadavg()[0]}


def main(args: Args) -> dict:
    torch.set_num_threads(1)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="campaign_bench_"))
    out.mkdir(parents=True, exist_ok=True)
    engines = [("local", 1), ("local", 2)] + ([("ray", 2)] if args.ray else [])
    real = MPCConfig().with_options(samples=args.samples, max_minutes=args.max_minutes)
    results: dict = {"args": asdict(args), "cpus": os.cpu_count()}

    inproc = _in_process(args.overhead_spec, TRIVIAL)
    overhead = []
    for engine, workers in engines:
        r = _campaign(args.overhead_spec, TRIVIAL, out / f"overhead_{engine}{workers}", engine, workers)
        r["overhead_s"] = None if r["steady_worker_s"] is None else r["steady_worker_s"] - r["steady_in_worker_s"]
        overhead.append(r)
        print(f"overhead {engine} x{workers}: start-up {r['startup_s']:.1f} s, {fmt(r['overhead_s'], '.3f')} s/encounter",
              flush=True)
    throughput = []
    for engine, workers in engines:
        r = _campaign(args.throughput_spec, real, out / f"throughput_{engine}{workers}", engine, workers)
        throughput.append(r)
        print(f"throughput {engine} x{workers}: {r['per_hour']:.0f} encounters/hour ({r['wall_s']:.0f} s)", flush=True)
    base = throughput[0]["per_hour"]
    results.update(in_process_trivial_s=inproc, overhead=overhead, throughput=throughput)

    rows = [[f"{r['engine']} x{r['workers']}", fmt(r["per_hour"], ".0f"), fmt(r["per_hour"] / base, ".2f"),
             fmt(r["encounter_s"], ".1f"), fmt(o["startup_s"], ".1f"), fmt(o["overhead_s"], ".3f")]
            for r, o in zip(throughput, overhead)]
    table = markdown_table(["engine", "encounters/hour", "vs local x1", "s/encounter in worker",
                            "start-up s", "overhead s/encounter"], rows)
    loads = ", ".join(f"{r['load_avg_1min']:.1f}" for r in overhead + throughput)
    md = (f"Throughput: `{args.throughput_spec}`, {args.samples} samples, max {args.max_minutes:g} min. "
          f"Overhead: `{args.overhead_spec}` on a trivial budget (in-process {inproc:.3f} s/encounter). "
          f"1-min load average after each campaign: {loads} ({os.cpu_count()} CPUs).\n\n" + table + "\n")
    write_result_json(out / "bench.json", results)
    atomic_write_text(out / "bench.md", md)
    print(md)
    print(f"output: {out}")
    return results


if __name__ == "__main__":
    main(parse_args(Args))
