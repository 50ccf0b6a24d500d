"""Paired comparison of planner variants flown on the same encounters (traffic benchmark rows).

    python experiments/compare_variants.py --base BASE.jsonl --variants A.jsonl,B.jsonl \
        [--names today,a,b] [--planner nftorch] [--reference mvp-openap] [--out TABLE.md]

Each file is a ``results.jsonl`` of ``experiments/traffic_benchmark.py``. The rows of ``--planner`` in
the base file are the base; every variant file's rows of that planner are paired with them by encounter
(an encounter missing from any file is left out), and the ``--reference`` rows of the base file (by
default the flyable MVP, ``mvp-openap``) are shown beside them. Per group (``traffic-N`` by N, each ring
alone): encounters with a loss of separation, the closest approach, the mean extra path (mean over the
encounters), in how many encounters the variant's extra path is lower / higher than the base's, fallback
steps, the median plan time per step, and whether every sample held the vehicle's limits (0.5 kt
envelope excess, 1 kt/s, bank ratio 1). Plan times of different files are only comparable if the runs
were made side by side: the table says which file each figure is from, not how loaded the machine was.
"""

from __future__ import annotations

import statistics
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import markdown_table, parse_args  # noqa: E402
from traffic_benchmark import load_rows  # noqa: E402

#: the vehicle limits a row must hold (the audit's: envelope excess in kt, acceleration in kt/s, bank ratio)
LIMITS = {"max_envelope_excess_kt": 0.5, "max_accel_kt_s": 1.0 + 1e-9, "max_bank_ratio": 1.0 + 1e-9}


def by_encounter(rows: list[dict], planner: str) -> dict[str, dict]:
    """The rows of ``planner`` by encounter (the last row of an encounter wins, as in the benchmark)."""
    return {r["encounter"]: r for r in rows if r.get("planner") == planner and "skipped" not in r}


def group(encounter: str) -> str:
    """``traffic-N`` for ``traffic-N-sSEED``, else the encounter itself (a ring)."""
    return encounter.rsplit("-s", 1)[0] if encounter.startswith("traffic-") else encounter


def _order(g: str) -> tuple:
    head, _, n = g.rpartition("-")
    return (head != "traffic", head, int(n) if n.isdigit() else 0)


def within_limits(row: dict) -> bool:
    return all(row.get(k) is None or row[k] <= v for k, v in LIMITS.items())


def summary(rows: dict[str, dict], names: list[str]) -> dict:
    """One variant's figures over the encounters ``names``."""
    r = [rows[e] for e in names]
    return {
        "los": sum(1 for x in r if x["los_pairs"] > 0),
        "closest": min(x["closest_approach_nm"] for x in r),
        "extra": 100 * statistics.fmean(x["mean_extra_path"] for x in r),
        "fallback": sum(x.get("fallback_steps", 0) for x in r),
        "plan": statistics.median(x["plan_time_per_step_s"] for x in r) if all("plan_time_per_step_s" in x for x in r)
        else None,
        "home": all(x["all_arrived"] for x in r),
        "limits": all(within_limits(x) for x in r),
    }


def table(base: dict[str, dict], variants: list[dict[str, dict]], names: list[str], reference: dict[str, dict]) -> str:
    """The markdown table: one row per group, each cell the variants' figures in ``names``' order."""
    by_group = defaultdict(list)
    for e in base:
        if all(e in v for v in variants):
            by_group[group(e)].append(e)
    headers = ["group", "n", "encounters with LoS", "closest (nm)", "mean extra path (%)",
               f"lower / higher than {names[0]}", "fallback steps", "plan s/step (median)", "all home, limits held"]
    rows = []
    for g in sorted(by_group, key=_order):
        es = sorted(by_group[g])
        s = [summary(base, es)] + [summary(v, es) for v in variants]
        ref = [e for e in es if e in reference]
        rs = summary(reference, ref) if ref else None
        rows.append([
            g, len(es),
            " / ".join(str(x["los"]) for x in s) + (f" (ref {rs['los']})" if rs else ""),
            " / ".join(f"{x['closest']:.2f}" for x in s),
            " / ".join(f"{x['extra']:.2f}" for x in s) + (f" (ref {rs['extra']:.2f})" if rs else ""),
            " ; ".join(f"{sum(v[e]['mean_extra_path'] < base[e]['mean_extra_path'] for e in es)} / "
                       f"{sum(v[e]['mean_extra_path'] > base[e]['mean_extra_path'] for e in es)}" for v in variants),
            " / ".join(str(x["fallback"]) for x in s),
            " / ".join("-" if x["plan"] is None else f"{x['plan']:.2f}" for x in s),
            " / ".join("yes" if x["home"] and x["limits"] else "**no**" for x in s),
        ])
    return markdown_table(headers, rows)


@dataclass
class Args:
    """Paired comparison of planner variants flown on the same encounters (traffic benchmark rows)."""

    base: str = ""
    """the base variant's results.jsonl (for example experiments/results/traffic/results.jsonl)"""
    variants: str = ""
    """the variants' results.jsonl files (comma-separated)"""
    names: str = ""
    """names of the base and the variants (comma-separated; default: their folders)"""
    planner: str = "nftorch"
    """the planner whose rows are compared"""
    reference: str = "mvp-openap"
    """the planner of the base file whose rows are shown beside (ref)"""
    out: str = ""
    """also write the table to this file"""


def main(argv: list[str] | None = None) -> int:
    args = parse_args(Args, argv)
    files = [Path(args.base)] + [Path(v) for v in args.variants.split(",") if v]
    if not args.base or len(files) < 2:
        raise SystemExit("compare_variants: give --base and at least one file in --variants")
    names = args.names.split(",") if args.names else [f.parent.name for f in files]
    if len(names) != len(files):
        raise SystemExit(f"compare_variants: --names has {len(names)} names for {len(files)} files")
    for f in files:
        if not f.is_file():
            raise SystemExit(f"compare_variants: no such file: {f}")
    rows = [load_rows(f) for f in files]
    base, *variants = (by_encounter(r, args.planner) for r in rows)
    if not base:
        raise SystemExit(f"compare_variants: {files[0]} has no {args.planner!r} rows")
    text = (f"Variants: {' / '.join(names)} (cells in that order; 'ref' is {args.reference} on the same encounters)\n\n"
            + table(base, variants, names, by_encounter(rows[0], args.reference)))
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
