"""Recorded traffic by flight level: how much of the recorded snapshots' difficulty is the flattening.

    python experiments/recorded_levels.py                  # 17 hours x FL340-FL380 (~10 min on 2 cores)
    python experiments/recorded_levels.py --quick --out /tmp/rl

The traffic benchmark's recorded snapshots (issue 16's importer defaults) put every aircraft in
level flight between FL340 and FL380 into one plane. Aircraft on different flight levels are
vertically separated in the air (1000 ft), so a planar conflict between two of them is not one in
reality. Two measurements, on the hours of ``--recorded-dir`` (the benchmark's snapshots):

1. **Census** of the flattened snapshots: every pair that comes within 5 nm flying straight (the
   unresolved baseline, :func:`nftorch.baseline.fly_straight`) or flying the on-board field alone
   (:func:`nftorch.simulate`, the default vehicle: what a ground link lost before the first plan
   leaves), with the two aircraft's altitudes at the snapshot (from ``NAME.adsb.json``). A pair at
   least ``--vertical-ft`` apart is counted as vertically separated (900 ft by default: recorded
   altitudes are quantised to 25 ft, and two aircraft on adjacent flight levels read 975-1025 ft).
2. **By level:** the same hours imported one flight level at a time (``--layer L L`` for every
   level of ``--levels``, the importer's +-200 ft; :func:`nftorch.adsb.import_adsb`, cached in
   ``OUT/scenarios/``), each flown straight, by the default planner (``MPCPlanner()``), and by the
   field alone. Per hour, the union of its levels is set beside the flattened snapshot's nftorch row
   of the traffic benchmark (``--benchmark``).

Per aircraft: arrived, time over direct time (``(direct - Delta)`` at the initial speed; aircraft
with a direct time under a minute left out, as in the benchmark), extra path. Writes
``census.jsonl``, ``levels.jsonl`` (one row per level snapshot and way), ``table.md`` and
``levels.png`` into ``--out``. Needs the ``[traffic]`` extra only to import the levels the first time.
"""

from __future__ import annotations

import json
import re
import statistics
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import fmt, is_scenario_file, level_of, markdown_table, parse_args, run_jobs  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WAYS = ("straight", "nftorch", "field alone")


@dataclass
class Args:
    """Recorded snapshots flattened against flown one flight level at a time."""

    recorded_dir: str = "experiments/results/traffic/recorded"
    """the flattened snapshots (the traffic benchmark's) and their .adsb.json metadata"""
    benchmark: str = "experiments/results/traffic/results.jsonl"
    """the traffic benchmark's rows (the flattened snapshots' nftorch runs)"""
    source: str = "switzerland"
    """the recording the snapshots were imported from"""
    levels: str = "340,350,360,370,380"
    """flight levels to import one at a time (comma-separated)"""
    vertical_ft: float = 900.0
    """altitude difference from which a flattened pair counts as vertically separated"""
    minutes: float = 120.0
    """time cap of every run"""
    workers: int = 2
    """worker processes (one torch thread each)"""
    out: str = "experiments/results/traffic/levels"
    """output directory"""
    quick: bool = False
    """tiny budget for the smoke test: two hours, two levels, 12 samples, horizon 3"""


# ------------------------------------------------------------------------------------------ runs
def _scenario(path: str):
    from nftorch import resolve_scenario

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # recorded snapshots warn about what their import left out
        return resolve_scenario(path)


def _aircraft_rows(scenario, metrics) -> list[dict]:
    """Per aircraft: arrived, time over direct time (None under a minute of direct time), extra path."""
    from nftorch.metrics import direct_time_min, time_ratio

    rows = []
    for a in scenario.aircraft:
        t = metrics.arrival_time_min[a.id]
        direct = direct_time_min(metrics.direct_distance_nm[a.id], 2.0, a.speed_kt)
        rows.append({"id": a.id, "arrived": t is not None, "time_ratio": time_ratio(t, direct),
                     "extra_path": metrics.extra_path_fraction[a.id]})
    return rows


def _fly(scenario, way: str, minutes: float, quick: bool):
    """``(trajectory, metrics)`` of ``scenario`` flown ``way``."""
    from nftorch import MPCConfig, MPCPlanner, simulate
    from nftorch.baseline import fly_straight
    from nftorch.metrics import scenario_metrics

    if way == "field alone":
        result = simulate(scenario, minutes=minutes)
        return result.trajectory, result.metrics
    if way == "nftorch":
        cfg = MPCConfig(max_minutes=minutes)
        if quick:
            cfg = MPCConfig().with_options(max_minutes=minutes, samples=12, horizon=3)
        result = MPCPlanner(cfg).run(scenario)
        return result.trajectory, result.metrics
    traj = fly_straight(scenario, max_minutes=minutes)
    return traj, scenario_metrics(traj, scenario)


def census_one(path: str, minutes: float) -> list[dict]:
    """The pairs of a flattened snapshot that come within 5 nm flying straight or the field alone,
    with their altitudes at the snapshot."""
    scenario = _scenario(path)
    meta = json.loads(Path(path).with_suffix(".adsb.json").read_text(encoding="utf-8"))
    altitude = {a["id"]: a["altitude_ft"] for a in meta["aircraft"]}
    rows = []
    for way in ("straight", "field alone"):
        _, m = _fly(scenario, way, minutes, quick=False)
        for e in m.los_events:
            a, b = e["pair"]
            rows.append({"snapshot": scenario.name, "way": way, "pair": [a, b], "distance_nm": e["distance_nm"],
                         "t_min": e["t_min"], "altitudes_ft": [altitude[a], altitude[b]],
                         "vertical_ft": abs(altitude[a] - altitude[b])})
    return rows


def level_one(path: str, level: int, way: str, minutes: float, quick: bool) -> dict:
    """One level snapshot flown ``way``: its row with per-aircraft results."""
    scenario = _scenario(path)
    started = time.perf_counter()
    _, m = _fly(scenario, way, minutes, quick)
    return {"snapshot": scenario.name, "level": level, "way": way, "n_aircraft": scenario.n_aircraft,
            "los_pairs": m.los_count, "closest_nm": m.min_separation_nm, "all_arrived": m.all_arrived,
            "aircraft": _aircraft_rows(scenario, m), "wall_s": time.perf_counter() - started}


def level_scenarios(args: Args, hours: list[str], out: Path) -> list[tuple[int, str]]:
    """``(level, scenario path)`` of every level of ``--levels`` at the snapshot times ``hours``
    (``2018-08-01T12:00`` ...), imported into ``OUT/scenarios/flL/`` once and reused from there."""
    found = []
    for level in [int(v) for v in args.levels.split(",") if v.strip()]:
        folder = out / "scenarios" / f"fl{level}"
        request = folder / "import-request.txt"  # what the folder was imported for (JSON; not a scenario)
        key = {"source": args.source, "at": hours, "layer": [level, level]}
        if not (request.exists() and json.loads(request.read_text(encoding="utf-8")) == key):
            from nftorch.adsb import import_adsb

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the importer's notes are in the folder's manifest.json
                import_adsb(args.source, hours, folder, layer=(level, level), write_recorded=False)
            request.write_text(json.dumps(key), encoding="utf-8")
        found += [(level, str(f)) for f in sorted(folder.glob("*.json")) if is_scenario_file(f)]
    return found


# --------------------------------------------------------------------------------------- reading
_STAMP = re.compile(r"(\d{4})(\d{2})(\d{2})T(\d{2})(\d{2})Z$")


def snapshot_time(name: str) -> str:
    """``switzerland-20180801T1200Z`` -> ``2018-08-01T12:00`` (the importer's snapshot names)."""
    m = _STAMP.search(name)
    if m is None:
        raise SystemExit(f"recorded_levels.py: {name!r} is not a snapshot name of the importer (...YYYYMMDDTHHMMZ)")
    y, mo, d, h, mi = m.groups()
    return f"{y}-{mo}-{d}T{h}:{mi}"


def hour_of(name: str) -> str:
    """``switzerland-20180801T1200Z`` -> ``12:00``."""
    return snapshot_time(name)[-5:]


def by_hour(rows: list[dict], way: str) -> dict[str, dict]:
    """Per hour, the union of the level snapshots flown ``way``: LoS pairs, closest, aircraft, not
    home, largest time ratio, mean extra path over the aircraft."""
    out: dict[str, dict] = {}
    for r in rows:
        if r["way"] != way:
            continue
        h = out.setdefault(hour_of(r["snapshot"]), {"los_pairs": 0, "closest_nm": float("inf"), "aircraft": []})
        h["los_pairs"] += r["los_pairs"]
        h["closest_nm"] = min(h["closest_nm"], r["closest_nm"])
        h["aircraft"] += r["aircraft"]
    for h in out.values():
        ac = h.pop("aircraft")
        ratios = [a["time_ratio"] for a in ac if a["time_ratio"] is not None]
        extras = [a["extra_path"] for a in ac if a["extra_path"] is not None]
        h.update(n_aircraft=len(ac), not_home=sum(not a["arrived"] for a in ac),
                 max_time_ratio=max(ratios, default=None),
                 mean_extra_path=statistics.fmean(extras) if extras else None)
    return dict(sorted(out.items()))


def census_summary(census: list[dict], way: str, vertical_ft: float) -> tuple[int, int, int]:
    """``(pairs, vertically separated, snapshots)`` of the census rows flown ``way``."""
    rows = [c for c in census if c["way"] == way]
    return len(rows), sum(c["vertical_ft"] >= vertical_ft for c in rows), len({c["snapshot"] for c in rows})


def benchmark_rows(path: Path) -> dict[str, dict]:
    """The traffic benchmark's nftorch rows of the flattened recorded snapshots, by hour."""
    if not path.exists():
        return {}
    rows = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    return {hour_of(r["encounter"]): r for r in rows
            if r["planner"] == "nftorch" and _STAMP.search(r["encounter"]) and level_of(r["encounter"]) is None}


def tables(census: list[dict], rows: list[dict], flat: dict[str, dict], vertical_ft: float) -> str:
    head = ["flown", "pairs within 5 nm", f"of them >= {vertical_ft:g} ft apart in the air", "snapshots"]
    body = [[way, *census_summary(census, way, vertical_ft)] for way in ("straight", "field alone")]
    lines = ["## Census of the flattened snapshots", "", markdown_table(head, body), ""]
    head = ["way", "level snapshots", "aircraft", "LoS pairs", "closest (nm)", "not home",
            "largest time / direct (hours > 1.3x)", "mean extra path, median / max over hours (%)"]
    body = []
    for way in WAYS:
        hours = by_hour(rows, way)
        if not hours:
            continue
        snaps = [r for r in rows if r["way"] == way]
        ratios = [h["max_time_ratio"] for h in hours.values() if h["max_time_ratio"] is not None]
        extras = [100 * h["mean_extra_path"] for h in hours.values() if h["mean_extra_path"] is not None]
        body.append([way, len(snaps), sum(h["n_aircraft"] for h in hours.values()),
                     sum(h["los_pairs"] for h in hours.values()), fmt(min(h["closest_nm"] for h in hours.values()), ".2f"),
                     sum(h["not_home"] for h in hours.values()),
                     f"{fmt(max(ratios, default=None), '.2f')} ({sum(r > 1.3 for r in ratios)})",
                     f"{fmt(statistics.median(extras) if extras else None, '.2f')} / {fmt(max(extras, default=None), '.2f')}"])
    lines += ["## One flight level at a time (all levels of an hour together)", "", markdown_table(head, body), ""]
    head = ["hour", "flattened: aircraft", "LoS", "time / direct", "extra path (%)",
            "by level: aircraft", "LoS", "time / direct", "extra path (%)", "field alone by level: LoS"]
    levels, alone = by_hour(rows, "nftorch"), by_hour(rows, "field alone")
    body = []
    for hour in sorted(set(flat) | set(levels)):
        f, lv, al = flat.get(hour, {}), levels.get(hour, {}), alone.get(hour, {})
        body.append([hour, f.get("n_aircraft", "-"), f.get("los_pairs", "-"), fmt(f.get("max_time_ratio"), ".2f"),
                     fmt(None if f.get("mean_extra_path") is None else 100 * f["mean_extra_path"], ".2f"),
                     lv.get("n_aircraft", "-"), lv.get("los_pairs", "-"), fmt(lv.get("max_time_ratio"), ".2f"),
                     fmt(None if lv.get("mean_extra_path") is None else 100 * lv["mean_extra_path"], ".2f"),
                     al.get("los_pairs", "-")])
    lines += ["## nftorch per hour: the flattened snapshot (traffic benchmark) against its levels", "",
              markdown_table(head, body), ""]
    return "\n".join(lines)


def plot(rows: list[dict], flat: dict[str, dict], path: Path) -> None:
    """Per hour, nftorch's largest time ratio and mean extra path: flattened against by level."""
    levels = by_hour(rows, "nftorch")
    hours = sorted(set(flat) | set(levels))
    fig = Figure(figsize=(9.0, 5.2), layout="constrained")
    ax_r, ax_e = fig.subplots(2, 1, sharex=True)
    x = range(len(hours))
    for ax, key, scale, label in ((ax_r, "max_time_ratio", 1.0, "largest time / direct"),
                                  (ax_e, "mean_extra_path", 100.0, "mean extra path (%)")):
        series = [(flat, "flattened FL340-FL380 (benchmark)", "tab:red"), (levels, "one flight level at a time", "tab:blue")]
        series = [s for s in series if s[0]]  # hours without benchmark rows: the levels alone
        width = 0.8 / len(series)
        for k, (data, name, colour) in enumerate(series):
            ys = [data.get(h, {}).get(key) for h in hours]
            ax.bar([i + (k - (len(series) - 1) / 2) * width for i in x], [0 if y is None else scale * y for y in ys],
                   width=width, color=colour, label=name)
        ax.set_ylabel(label)
    ax_r.axhline(1.3, color="k", ls="--", lw=0.8)
    ax_r.set_ylim(0.9, None)
    ax_r.legend(loc="upper left", fontsize=8)
    ax_e.set_xticks(list(x), hours, rotation=60, fontsize=8)
    ax_e.set_xlabel("snapshot (UTC, 2018-08-01)")
    fig.suptitle("nftorch on recorded traffic: " + ("flattened into one plane against one flight level at a time"
                                                    if flat else "one flight level at a time"))
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    args = parse_args(Args, argv)
    out = REPO / args.out if not Path(args.out).is_absolute() else Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    flat_files = [f for f in sorted((REPO / args.recorded_dir).glob("*.json")) if is_scenario_file(f)]
    if not flat_files:
        raise SystemExit(f"recorded_levels.py: no recorded snapshots in {args.recorded_dir} "
                         "(python experiments/traffic_benchmark.py imports them)")
    if args.quick:
        flat_files = flat_files[:2]
        args.levels = ",".join(args.levels.split(",")[:2])
    hours = [snapshot_time(f.stem) for f in flat_files]
    started = time.perf_counter()
    census = [c for rows in run_jobs(census_one, [(str(f), args.minutes) for f in flat_files], args.workers,
                                     "census", "snapshot") for c in rows]
    jobs = [(path, level, way, args.minutes, args.quick) for level, path in level_scenarios(args, hours, out)
            for way in WAYS]
    rows = run_jobs(level_one, jobs, args.workers, "levels", "run")
    (out / "census.jsonl").write_text("".join(json.dumps(c) + "\n" for c in census), encoding="utf-8")
    (out / "levels.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows), encoding="utf-8")
    flat = {h: r for h, r in benchmark_rows(REPO / args.benchmark).items() if h in {hour_of(f.stem) for f in flat_files}}
    command = " ".join(["python experiments/recorded_levels.py", *(sys.argv[1:] if argv is None else argv)])
    text = (f"# Recorded traffic by flight level\n\n`{command}`: {len(flat_files)} hours of {args.source}, levels {args.levels}, "
            f"{args.minutes:g} min cap, {time.perf_counter() - started:.0f} s.\n\n"
            + tables(census, rows, flat, args.vertical_ft))
    (out / "table.md").write_text(text, encoding="utf-8")
    plot(rows, flat, out / "levels.png")
    print(text)
    print(f"wrote {out / 'table.md'}, census.jsonl, levels.jsonl, levels.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
