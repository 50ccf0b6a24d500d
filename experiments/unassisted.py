"""The navigation function alone under the default vehicle's limits: what separates aircraft that
never receive a ground plan (issue 13: "if the navigation function's safety argument no longer holds
under the limit, say so and show the audited separations instead").

    python experiments/unassisted.py                   # every set, bank limits 30,45,60,none (~5 min on 2 cores)
    python experiments/unassisted.py --sets recorded --banks 30,none
    python experiments/unassisted.py --quick --out /tmp/u

Every encounter is flown by :func:`nftorch.simulate`: each aircraft steered by its own field to its
final destination, with no MPC. That is what an aircraft flies from a ground-link loss that starts
before its first plan (``link-loss:0-...``, ``no-plan`` faults) and what ``nftorch simulate`` runs.
The model is the default :class:`~nftorch.simulation.ModelConfig` with its bank limit replaced by
each of ``--banks`` (``none``: the paper's vehicle, whose heading follows the field without a turn
limit, the case the navigation function's avoidance argument covers) and its sensing range by each
of ``--sensing-nm``. Sets (``--sets``):

    random    random-N-s1000..1039 (N = 2 + k mod 9): the sweep the default 3.5 nm sensing range was chosen on
    traffic   traffic-N-sSEED for N of --traffic-sizes, --traffic-seeds seeds from 1000 (the benchmark's seeds)
    rings     ring-N for N of --rings (symmetric: every pair meets at the centre at once)
    recorded  the traffic benchmark's recorded snapshots (experiments/results/traffic/recorded/*.json)

Per encounter and setting (``results.jsonl``): closest approach, pairs losing separation and when the
first does, arrivals within ``--minutes``, the lowest speed and the fraction of samples outside the
speed envelope (no ground plan: no speed hold, the law brakes near other aircraft), the largest executed
turn rate (high only at low speed: the limit is ``g tan(bank) / V``) and the bank a coordinated turn at
that rate and speed needs, mean extra path. ``table.md`` aggregates them per set and setting,
``closest.png`` shows every encounter's closest approach against the bank limit.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import fmt, is_scenario_file, markdown_table, parse_args, run_jobs  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SETS = ("random", "traffic", "rings", "recorded")


@dataclass
class Args:
    """The navigation function alone (no ground plan) under bank limits and sensing ranges."""

    sets: str = "random,traffic,rings,recorded"
    """encounter sets (comma-separated): random, traffic, rings, recorded"""
    banks: str = "30,45,60,none"
    """bank limits in degrees (comma-separated; none = no turn-rate limit, the paper's vehicle; 30 is the default)"""
    sensing_nm: str = "3.5"
    """sensing ranges d_s of the field in nm (comma-separated; 3.5 is the default)"""
    traffic_sizes: str = "10,20,30,40"
    """aircraft counts of the traffic set"""
    traffic_seeds: int = 4
    """seeds per size of the traffic set (from 1000)"""
    rings: str = "8,12,16,24,32"
    """ring sizes of the rings set"""
    recorded_dir: str = "experiments/results/traffic/recorded"
    """directory of recorded snapshot scenarios (the traffic benchmark's)"""
    minutes: float = 120.0
    """simulated time per encounter"""
    workers: int = 2
    """worker processes (one torch thread each)"""
    out: str = "experiments/results/unassisted"
    """output directory"""
    quick: bool = False
    """tiny budget for the smoke test"""


def encounters(args: Args) -> list[tuple[str, str]]:
    """``(set, scenario source)`` for every encounter of ``args.sets``."""
    chosen = [s for s in args.sets.split(",") if s]
    unknown = sorted(set(chosen) - set(SETS))
    if unknown:
        raise SystemExit(f"unassisted.py: unknown set(s) {', '.join(unknown)}; known: {', '.join(SETS)}")
    out = []
    if "random" in chosen:
        out += [("random", f"random-{2 + k % 9}-s{1000 + k}") for k in range(40)]
    if "traffic" in chosen:
        sizes = [int(n) for n in args.traffic_sizes.split(",") if n]
        out += [("traffic", f"traffic-{n}-s{1000 + s}") for n in sizes for s in range(args.traffic_seeds)]
    if "rings" in chosen:
        out += [("rings", f"ring-{int(n)}") for n in args.rings.split(",") if n]
    if "recorded" in chosen:
        files = [f for f in sorted((REPO / args.recorded_dir).glob("*.json")) if is_scenario_file(f)]
        if not files:
            raise SystemExit(f"unassisted.py: no recorded scenarios in {args.recorded_dir} "
                             "(python experiments/traffic_benchmark.py imports them)")
        out += [("recorded", str(f)) for f in files]
    if args.quick:  # one small encounter per set
        firsts: dict[str, tuple[str, str]] = {}
        for s, src in out:
            firsts.setdefault(s, (s, src))
        out = [(s, "ring-8" if s == "rings" else src) for s, src in firsts.values()]
    return out


def parse_banks(text: str) -> list[float | None]:
    return [None if b.strip().lower() == "none" else float(b) for b in text.split(",") if b.strip()]


def bank_label(bank: float | None) -> str:
    return "none" if bank is None else f"{bank:g}"


def run_one(set_name: str, source: str, bank: float | None, sensing_nm: float, minutes: float) -> dict:
    """Fly one encounter with the navigation function alone; its row."""
    import warnings
    from dataclasses import replace

    import torch

    torch.set_num_threads(1)
    from nftorch import resolve_scenario, simulate
    from nftorch.metrics import encounter_summary
    from nftorch.simulation import ModelConfig

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # recorded snapshots warn about what their import left out
        scenario = resolve_scenario(source)
    base = ModelConfig()
    model = replace(base, bank_limit_deg=bank,
                    field=replace(base.field, sensing_range=sensing_nm / scenario.workspace_radius_nm))
    started = time.perf_counter()
    result = simulate(scenario, minutes=minutes, model=model)
    m = result.metrics
    summary = encounter_summary(result.trajectory, m, tuple(a.speed_kt for a in scenario.aircraft),
                                model.arrival_radius_nm)
    first = min((e["t_min"] for e in m.los_events), default=None)
    return {"set": set_name, "encounter": scenario.name, "bank_deg": bank, "sensing_nm": sensing_nm,
            "n_aircraft": len(scenario.aircraft), "closest_approach_nm": m.min_separation_nm,
            "los_pairs": summary.los_pairs, "first_los_min": first, "all_arrived": m.all_arrived,
            "n_arrived": summary.n_arrived, "max_turn_rate_deg_min": summary.max_turn_rate_deg_min,
            "max_bank_deg": summary.max_bank_deg, "min_speed_kt": m.min_speed_kt,
            "envelope_violation": summary.envelope_violation, "mean_extra_path": summary.mean_extra_path,
            "wall_time_s": time.perf_counter() - started}


def aggregate(rows: list[dict]) -> dict:
    closest = [r["closest_approach_nm"] for r in rows]
    worst = min(rows, key=lambda r: r["closest_approach_nm"])
    extra = [r["mean_extra_path"] for r in rows if r["mean_extra_path"] is not None]
    return {"encounters": len(rows), "with_los": sum(r["los_pairs"] > 0 for r in rows),
            "los_pairs": sum(r["los_pairs"] for r in rows), "closest_nm": worst["closest_approach_nm"],
            "closest_encounter": worst["encounter"], "median_closest_nm": statistics.median(closest),
            "not_home": sum(not r["all_arrived"] for r in rows),
            "max_turn_rate_deg_min": max(r["max_turn_rate_deg_min"] for r in rows),
            "max_bank_deg": max(r["max_bank_deg"] for r in rows),
            "min_speed_kt": min(r["min_speed_kt"] for r in rows),
            "envelope_violation": statistics.fmean(r["envelope_violation"] for r in rows),
            "median_extra_path": statistics.median(extra) if extra else None}


def groups(rows: list[dict]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault((r["set"], r["sensing_nm"], bank_label(r["bank_deg"])), []).append(r)
    return out


def table(rows: list[dict], minutes: float) -> str:
    body = []
    for (set_name, ds, bank), rs in groups(rows).items():
        a = aggregate(rs)
        body.append([set_name, f"{ds:g}", bank, a["encounters"], a["with_los"], a["los_pairs"],
                     f"{a['closest_nm']:.2f} ({a['closest_encounter']})", fmt(a["median_closest_nm"], ".2f"),
                     a["not_home"], fmt(a["min_speed_kt"], ".0f"), fmt(100 * a["envelope_violation"], ".1f"),
                     fmt(a["max_turn_rate_deg_min"], ".0f"), fmt(a["max_bank_deg"], ".0f"),
                     fmt(None if a["median_extra_path"] is None else 100 * a["median_extra_path"], ".2f")])
    headers = ["set", "d_s (nm)", "bank limit (deg)", "encounters", "with LoS", "LoS pairs", "closest (nm)",
               "median closest (nm)", f"not home in {minutes:g} min", "lowest speed (kt)",
               "samples outside the envelope (%)", "largest turn rate (deg/min)",
               "bank it needs (deg)", "median mean extra path (%)"]
    return markdown_table(headers, body)


def plot(rows: list[dict], path: Path) -> None:
    """Every encounter's closest approach, one column per (bank limit, sensing range), one panel per set."""
    sets = list(dict.fromkeys(r["set"] for r in rows))
    ranges = list(dict.fromkeys(r["sensing_nm"] for r in rows))
    combos = list(dict.fromkeys((bank_label(r["bank_deg"]), r["sensing_nm"]) for r in rows))
    fig = Figure(figsize=(max(3.0, 0.65 * len(combos) + 1.2) * len(sets) + 0.6, 3.8), layout="constrained")
    axes = fig.subplots(1, len(sets), sharey=True, squeeze=False)[0]
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")
    top = 12.0
    for ax, set_name in zip(axes, sets):
        for i, (bank, ds) in enumerate(combos):
            ys = [r["closest_approach_nm"] for r in rows
                  if r["set"] == set_name and r["sensing_nm"] == ds and bank_label(r["bank_deg"]) == bank]
            xs = [i + 0.3 * ((j * 0.618) % 1.0 - 0.5) for j in range(len(ys))]
            ax.scatter(xs, [min(y, top) for y in ys], s=10, alpha=0.7, color=colours[ranges.index(ds) % len(colours)])
        ax.axhline(5.0, color="k", lw=0.8, ls="--")
        ax.set_xticks(range(len(combos)), [f"{b}\n{d:g} nm" if len(ranges) > 1 else b for b, d in combos])
        ax.set_xlabel("bank limit (deg)" + (", sensing range" if len(ranges) > 1 else ""))
        ax.set_title(set_name)
    axes[0].set_ylabel(f"closest approach (nm; above {top:g} drawn at {top:g})")
    axes[0].set_ylim(bottom=max(0.0, min(r["closest_approach_nm"] for r in rows) - 0.3), top=top + 0.3)
    fig.suptitle("navigation function alone (no ground plan): closest approach per encounter; 5 nm = separation",
                 fontsize=10)
    fig.savefig(path, dpi=130)


def main(argv=None) -> int:
    args = parse_args(Args, argv)
    if args.quick:
        args.minutes = min(args.minutes, 20.0)
        args.banks = "30,none"
    banks = parse_banks(args.banks)
    ranges = [float(d) for d in args.sensing_nm.split(",") if d.strip()]
    if any(b is not None and not 0 < b < 80 for b in banks) or any(not d > 0 for d in ranges):
        raise SystemExit("unassisted.py: bank limits must be in (0, 80) degrees or none, sensing ranges positive")
    jobs = [(s, src, b, d, args.minutes) for s, src in encounters(args) for d in ranges for b in banks]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    rows = run_jobs(run_one, jobs, args.workers, "navigation function alone", "run")
    wall = time.perf_counter() - started
    with open(out / "results.jsonl", "w", encoding="utf-8") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    summary = {f"{s}|{d:g}|{b}": aggregate(rs) for (s, d, b), rs in groups(rows).items()}
    (out / "summary.json").write_text(json.dumps({"args": vars(args), "wall_time_s": wall, "groups": summary},
                                                 indent=2), encoding="utf-8")
    command = "python experiments/unassisted.py" + ("" if argv is None else " " + " ".join(argv))
    text = (f"# The navigation function alone under bank limits\n\nCommand: `{command}` "
            f"({len(rows)} runs, {wall / 60:.1f} min on {args.workers} worker(s)). Pure navigation function "
            f"(`nftorch.simulate`, no ground plan) for {args.minutes:g} min; default model but for the bank "
            f"limit and the sensing range d_s. Closest approach is between centres: 5 nm is separation.\n\n"
            + table(rows, args.minutes) + "\n")
    (out / "table.md").write_text(text, encoding="utf-8")
    plot(rows, out / "closest.png")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
