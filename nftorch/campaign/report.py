"""The report of a campaign directory: ``report.json``, ``report.md`` and two figures.

Rates are per encounter over the encounters that completed (rows without ``error``): the LoS rate
(some pair lost separation) and the non-arrival rate (some aircraft did not arrive within
``max_minutes``), each with its one-sided 95 % Clopper-Pearson upper bound ("below U at 95 %")
and the two-sided 95 % interval. Delay and extra path are summarised by percentiles of the
per-encounter mean and maximum, overall and by aircraft count. Flyability: the encounters leaving
the speed envelope, exceeding it by more than the audit's tolerance, changing speed faster than its
acceleration limit or turning beyond its bank limit (:class:`nftorch.audit.AuditLimits`' defaults),
and the slowest and fastest speed, the largest acceleration, heading rate and bank ratio, each with
its encounter; rows written before a field existed count as not measured ("n/a"). The worst encounters are listed
by id with the command that reruns one. The wall time is the sum over sessions of the time from
the session's start to its last row; encounters per hour = rows / wall time.

With pyarrow installed (the ``[traffic]`` extra), the rows are also written as ``results.parquet``
(one row per encounter, the columns of ``results.jsonl``; nested values such as the per-aircraft
lists as JSON text), for pandas/polars/DuckDB. ``results.jsonl`` stays the journal the campaign
appends to and resumes from: a Parquet file cannot be appended to line by line, so it is rewritten
whole by every report.

Figures (object-oriented matplotlib, no pyplot): ``report_histograms.png`` (mean delay, mean
extra path, closest approach) and ``report_by_aircraft.png`` (max delay and max extra path
against aircraft count, with per-count medians).
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..audit import AuditLimits
from ..errors import ConfigError
from ..tables import fmt, markdown_table
from .stats import clopper_pearson, upper_bound
from .store import CONFIG, RESULTS, read_config, read_rows, read_sessions

REPORT_JSON, REPORT_MD, PARQUET = "report.json", "report.md", "results.parquet"
FIGURES = {"histograms": "report_histograms.png", "by_aircraft": "report_by_aircraft.png"}
PERCENTILES = (50, 90, 95, 99, 100)
WORST = 10
CONFIDENCE = 0.95
#: a figure counts as beyond a vehicle limit above the limit times 1 + this: a saturated turn or speed change reads
#: its limit to rounding (a bank ratio of 1, 1.0000000000000757 kt/s in float64)
SATURATION_TOLERANCE = 1e-6


def _rate(k: int, n: int) -> dict[str, Any]:
    if n == 0:
        return {"count": k, "n": 0, "rate": None, "upper95": None, "ci95": None}
    return {"count": k, "n": n, "rate": k / n, "upper95": upper_bound(k, n, CONFIDENCE),
            "ci95": list(clopper_pearson(k, n, CONFIDENCE))}


def _percentiles(values: Sequence[float | None]) -> dict[str, float] | None:
    vals = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if not vals.size:
        return None
    out = {f"p{p}" if p < 100 else "max": float(np.percentile(vals, p)) for p in PERCENTILES}
    out["mean"] = float(vals.mean())
    out["n"] = int(vals.size)
    return out


def _wall_time_s(rows: Sequence[Mapping], sessions: Sequence[Mapping]) -> float:
    last: dict[int, float] = {}
    for r in rows:
        s, t = r.get("session"), r.get("finished_utc")
        if isinstance(s, int) and isinstance(t, (int, float)):
            last[s] = max(last.get(s, t), t)
    starts = {s.get("session"): s.get("started_utc") for s in sessions}
    return sum(t - starts[s] for s, t in last.items() if isinstance(starts.get(s), (int, float)))


def _brief(r: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("id", "n_aircraft", "los_pairs", "closest_approach_nm", "all_arrived", "max_delay_min",
            "max_extra_path", "fallback_steps", "trajectory", "error")
    return {k: r.get(k) for k in keys}


def _count(rows: Sequence[Mapping[str, Any]], key: str, beyond: float) -> dict[str, Any]:
    """How many of the rows that have ``key`` exceed ``beyond`` there: ``{"count", "n", "rate"}``."""
    vals = [r[key] for r in rows if r.get(key) is not None]
    k = sum(v > beyond for v in vals)
    return {"count": k, "n": len(vals), "rate": k / len(vals) if vals else None}


def _extreme(rows: Sequence[Mapping[str, Any]], key: str, largest: bool = True) -> dict[str, Any] | None:
    """The largest (or smallest) ``key`` over the rows that have it, with its encounter's id."""
    have = [r for r in rows if r.get(key) is not None]
    if not have:
        return None
    pick = (max if largest else min)(have, key=lambda r: (r[key], r["id"]))
    return {"value": pick[key], "id": pick["id"]}


def _percent(e: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """An :func:`_extreme` of a fraction, in percent."""
    return None if e is None else {**e, "value": 100 * e["value"]}


def _mean(rows: Sequence[Mapping[str, Any]], key: str) -> dict[str, Any] | None:
    """The mean of ``key`` over the rows that have it, with how many do."""
    have = [r[key] for r in rows if r.get(key) is not None]
    return {"value": sum(have) / len(have), "encounters": len(have)} if have else None


def flyability(rows: Sequence[Mapping[str, Any]], limits: AuditLimits = AuditLimits()) -> dict[str, Any]:
    """The flyability block of the report from completed rows (see the module docstring)."""
    return {
        "leaving_envelope": _count(rows, "envelope_violation_fraction", 0.0),
        "beyond_envelope_tolerance": _count(rows, "max_envelope_excess_kt", limits.envelope_tolerance_kt),
        "over_accel_limit": _count(rows, "max_accel_kt_s", limits.accel_limit_kt_s * (1.0 + SATURATION_TOLERANCE)),
        "beyond_bank_limit": _count(rows, "max_bank_ratio", 1.0 + SATURATION_TOLERANCE),
        "slowest_kt": _extreme(rows, "min_speed_kt", largest=False),
        "fastest_kt": _extreme(rows, "max_speed_kt"),
        "max_accel_kt_s": _extreme(rows, "max_accel_kt_s"),
        "max_turn_rate_deg_min": _extreme(rows, "max_turn_rate_deg_min"),
        "max_bank_ratio": _extreme(rows, "max_bank_ratio"),
        "mean_extra_fuel_fraction": _mean(rows, "mean_extra_fuel_fraction"),
        "max_extra_fuel_fraction": _extreme(rows, "mean_extra_fuel_fraction"),
        "limits": {"envelope_tolerance_kt": limits.envelope_tolerance_kt,
                   "accel_limit_kt_s": limits.accel_limit_kt_s, "bank_deg": limits.bank_deg},
    }


def sector_summary(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The sector metrics of the rows that have them (scenarios with entries: flows, recorded days), pooled:
    counts and flight hours summed, so the rates are per flight hour of them all; None without such rows."""
    rows = [r for r in rows if r.get("sector")]
    if not rows:
        return None
    sec = [r["sector"] for r in rows]
    hours = sum(s["flight_hours"] for s in sec)
    conflicts, losses = sum(s["conflicts"] for s in sec), sum(s["losses"] for s in sec)
    unresolved = sum(s["unresolved_conflicts"] for s in sec)
    return {"scenarios": len(rows), "with_loss": sum(s["losses"] > 0 for s in sec), "conflicts": conflicts,
            "losses": losses, "flight_hours": hours,
            "conflicts_per_hour": conflicts / hours if hours else None,
            "losses_per_hour": losses / hours if hours else None,
            "ipr": (conflicts - losses) / conflicts if conflicts else None,
            "unresolved_conflicts": unresolved, "dep": conflicts / unresolved - 1.0 if unresolved else None,
            "rows": [{"id": r["id"], "n_aircraft": r["n_aircraft"], **r["sector"]} for r in rows]}


def _sector_lines(s: Mapping[str, Any] | None) -> list[str]:
    if not s:
        return []
    body = [(r["id"], r["n_aircraft"], fmt(r["flight_hours"], ".1f"), r["conflicts"], r["losses"],
             fmt(r["conflicts_per_hour"], ".3f"), fmt(r["losses_per_hour"], ".3f"), fmt(r["ipr"], ".3f"),
             fmt(r["severity_max"], ".3f"), r["unresolved_conflicts"], fmt(r["dep"], ".3f"),
             "whole run" if r["window_min"] is None else f"{r['window_min'][0]:g}-{r['window_min'][1]:g}")
            for r in s["rows"]]
    return ["## Sector metrics (scenarios with entries)", "",
            "The TU Delft studies' metrics (nftorch.sector_metrics; docs/sector.md) of each flow or recorded day: "
            "state-based conflicts (5 nm, 5 min look-ahead, each pair once per conflict) and losses of separation "
            "per flight hour over the measurement window (a built-in flow's warm-up end to end), IPR = (conflicts "
            "- LoS) / conflicts, intrusion severity (R - d_min) / R, DEP = conflicts / conflicts of the same "
            f"traffic flown straight - 1. Pooled over the {s['scenarios']}: {fmt(s['conflicts_per_hour'], '.3f')} "
            f"conflicts and {fmt(s['losses_per_hour'], '.3f')} LoS per flight hour, IPR {fmt(s['ipr'], '.3f')}, "
            f"DEP {fmt(s['dep'], '.3f')}; {s['with_loss']} with a loss of separation.", "",
            markdown_table(("id", "aircraft", "flight h", "conflicts", "LoS", "conflicts / h", "LoS / h", "IPR",
                            "severity max", "unresolved conflicts", "DEP", "window (min)"), body), ""]


def summarize(rows: Sequence[Mapping[str, Any]], sessions: Sequence[Mapping[str, Any]] = (),
              config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The report's numbers (the content of ``report.json``) from a campaign's rows."""
    ok = [r for r in rows if r.get("error") is None]
    failed = [r for r in rows if r.get("error") is not None]
    los = [r for r in ok if r.get("los_pairs")]
    not_arrived = [r for r in ok if r.get("all_arrived") is False]
    by_n: dict[int, list] = defaultdict(list)
    for r in ok:
        by_n[int(r["n_aircraft"])].append(r)
    by_aircraft = {}
    for n in sorted(by_n):
        group = by_n[n]
        by_aircraft[str(n)] = {
            "encounters": len(group),
            "los": sum(bool(r.get("los_pairs")) for r in group),
            "not_arrived": sum(r.get("all_arrived") is False for r in group),
            "mean_delay_min": _percentiles([r.get("mean_delay_min") for r in group]),
            "max_delay_min": _percentiles([r.get("max_delay_min") for r in group]),
            "mean_extra_path": _percentiles([r.get("mean_extra_path") for r in group]),
            "max_extra_path": _percentiles([r.get("max_extra_path") for r in group]),
        }
    wall = _wall_time_s(rows, sessions)

    def worst(items, key, reverse=True):
        items = [r for r in items if key(r) is not None]
        return [_brief(r) for r in sorted(items, key=lambda r: (key(r), r["id"]), reverse=reverse)[:WORST]]

    return {
        "campaign": dict(config) if config else None,
        "encounters": (config or {}).get("encounter_count", len(rows)),
        "rows": len(rows),
        "completed": len(ok),
        "failed": len(failed),
        "los": _rate(len(los), len(ok)),
        "not_arrived": _rate(len(not_arrived), len(ok)),
        "mean_delay_min": _percentiles([r.get("mean_delay_min") for r in ok]),
        "max_delay_min": _percentiles([r.get("max_delay_min") for r in ok]),
        "mean_extra_path": _percentiles([r.get("mean_extra_path") for r in ok]),
        "max_extra_path": _percentiles([r.get("max_extra_path") for r in ok]),
        "closest_approach_nm": _percentiles([r.get("closest_approach_nm") for r in ok]),
        "fallback_steps": sum(r.get("fallback_steps") or 0 for r in ok),
        "by_aircraft": by_aircraft,
        "flyability": flyability(ok),
        "sector": sector_summary(ok),
        "worst": {
            "los": worst(los, lambda r: (r["los_pairs"], -(r.get("closest_approach_nm") or 0.0))),
            "not_arrived": worst(not_arrived, lambda r: r["n_aircraft"] - (r.get("arrived") or 0)),
            "closest_approach": worst(ok, lambda r: r.get("closest_approach_nm"), reverse=False),
            "max_delay": worst(ok, lambda r: r.get("max_delay_min")),
            "max_extra_path": worst(ok, lambda r: r.get("max_extra_path")),
            "failed": [_brief(r) for r in failed[:WORST]],
        },
        "wall_time_s": wall,
        "encounter_time_s": sum(r.get("wall_time_s") or 0.0 for r in rows),
        "encounters_per_hour": len(rows) / wall * 3600.0 if wall > 0 else None,
        "sessions": len(sessions),
    }


def format_bound(x: float | None) -> str:
    """``9.98e-4`` as ``1.0e-3`` (below 0.01: two significant digits, no exponent padding; else 3 digits)."""
    if x is None:
        return "n/a"
    if x == 0:
        return "0"
    if x >= 0.01:
        return f"{x:.3g}"
    mantissa, exponent = f"{x:.1e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _rate_line(what: str, r: Mapping[str, Any]) -> str:
    if not r["n"]:
        return f"- {what}: no completed encounter"
    lo, hi = r["ci95"]
    return (f"- {what}: {r['count']} in {r['n']} ({fmt(100 * r['rate'], '.2f')} %); "
            f"below {format_bound(r['upper95'])} at 95 % (one-sided Clopper-Pearson; "
            f"two-sided 95 %: {format_bound(lo)} to {format_bound(hi)})")


PCT_COLUMNS = ("mean", "p50", "p90", "p95", "p99", "max")


def _pct_row(name: str, p: Mapping[str, Any] | None, scale: float = 1.0, spec: str = ".2f") -> list[str]:
    if p is None:
        return [name, "n/a"] + [""] * (len(PCT_COLUMNS) - 1)
    return [name] + [fmt(p[k] * scale, spec) for k in PCT_COLUMNS]


def _planner_line(planner: Mapping[str, Any] | None) -> str:
    """"cost C, K samples, horizon N x T min, max M min" of a campaign's planner JSON (grouped, or
    flat as campaigns wrote it before the settings were grouped)."""
    from ..planner import MPCConfig

    if not planner:
        return "unknown"
    c = MPCConfig.from_dict({k: v for k, v in planner.items() if k != "seed"})
    return (f"cost {c.cost}, {c.search.samples} samples, horizon {c.horizon} x {c.sampling_time_min} min, "
            f"max {c.max_minutes} min")


def _flyability_lines(f: Mapping[str, Any] | None, completed: int) -> list[str]:
    """The report's "Flyability" block (its lines, ending with a blank one)."""
    if f is None:  # a report.json written before the block existed
        return []

    def count(c: Mapping[str, Any]) -> str:
        if not c["n"]:
            return "n/a (not measured)"
        tail = "" if c["n"] == completed else f" measured (of {completed} completed)"
        return f"{c['count']} in {c['n']}{tail} ({fmt(100 * c['rate'], '.2f')} %)"

    def extreme(e: Mapping[str, Any] | None, spec: str, unit: str) -> str:
        return "n/a (not measured)" if e is None else f"{fmt(e['value'], spec)}{unit} ({e['id']})"

    def fuel(m: Mapping[str, Any] | None) -> str:
        if m is None:
            return "n/a (not measured)"
        tail = "" if m["encounters"] == completed else f" (measured in {m['encounters']} of {completed})"
        return f"{fmt(100 * m['value'], '.2f')} %{tail}"

    lim = f["limits"]
    return ["## Flyability", "",
            "Per encounter, over its flown samples (`nftorch.metrics`; `nftorch audit DIR` checks one run's "
            "trajectory.csv against the same limits). Rows written before a figure was recorded count as not measured.",
            "",
            f"- leaving the speed envelope (some sample outside it): {count(f['leaving_envelope'])}",
            f"- more than {lim['envelope_tolerance_kt']:g} kt outside the envelope: {count(f['beyond_envelope_tolerance'])}",
            f"- speed change faster than {lim['accel_limit_kt_s']:g} kt/s: {count(f['over_accel_limit'])}",
            f"- turn beyond the {lim['bank_deg']:g} deg bank limit at the flown speed (bank ratio above 1): "
            f"{count(f['beyond_bank_limit'])}",
            f"- slowest speed: {extreme(f['slowest_kt'], '.1f', ' kt')}; fastest: {extreme(f['fastest_kt'], '.1f', ' kt')}",
            f"- largest acceleration: {extreme(f['max_accel_kt_s'], '.2f', ' kt/s')}",
            f"- largest heading rate: {extreme(f['max_turn_rate_deg_min'], '.1f', ' deg/min')}; largest bank ratio "
            f"(tan of the bank needed over tan {lim['bank_deg']:g} deg): {extreme(f['max_bank_ratio'], '.3f', '')}",
            f"- extra fuel (OpenAP, A320 unless a scenario names a type, FL350; against the direct route at the filed "
            f"speed): {fuel(f.get('mean_extra_fuel_fraction'))} mean over encounters; largest encounter mean "
            f"{extreme(_percent(f.get('max_extra_fuel_fraction')), '.2f', ' %')}",
            ""]


def format_markdown(doc: Mapping[str, Any], directory: str | os.PathLike = "DIR") -> str:
    """``report.md`` from :func:`summarize`'s dict."""
    camp = doc.get("campaign") or {}
    planner = _planner_line(camp.get("planner"))
    lines = ["# Campaign report", "",
             f"Encounters `{camp.get('spec', '?')}` (campaign seed {camp.get('seed', '?')}); planner: {planner}"
             + (f"; faults {', '.join(camp['faults'])}" if camp.get("faults") else "") + ".", "",
             f"- encounters: {doc['rows']} of {doc['encounters']} run; {doc['completed']} completed, "
             f"{doc['failed']} failed (error recorded)",
             _rate_line("loss of separation (some pair closer than r_i + r_j)", doc["los"]),
             _rate_line("non-arrival (some aircraft not at its destination by max_minutes)", doc["not_arrived"]),
             f"- fallback steps (no feasible plan: the step flies its fallback choice, MPCConfig.fallback.tolerance): {doc['fallback_steps']}",
             f"- wall time: {fmt(doc['wall_time_s'] / 60.0, '.1f')} min over {doc['sessions']} session(s); "
             f"{fmt(doc['encounters_per_hour'], '.0f')} encounters/hour "
             f"(encounter time summed over workers: {fmt(doc['encounter_time_s'] / 60.0, '.1f')} min)", "",
             "## Delay and extra path", "",
             "Delay: arrival time minus direct distance over initial speed (arrival counts within the "
             "arrival radius, so straight flight reads slightly below 0). Extra path: flown over direct "
             "distance minus 1. Per encounter, the mean and the maximum over its arrived aircraft.", "",
             markdown_table(("quantity",) + PCT_COLUMNS, [
                 _pct_row("mean delay (min)", doc["mean_delay_min"]),
                 _pct_row("max delay (min)", doc["max_delay_min"]),
                 _pct_row("mean extra path (%)", doc["mean_extra_path"], 100.0),
                 _pct_row("max extra path (%)", doc["max_extra_path"], 100.0),
                 _pct_row("closest approach (nm)", doc["closest_approach_nm"])]), "",
             "## By aircraft count", ""]

    def pct(g, key, p, scale=1.0):
        return fmt(g[key][p] * scale, ".2f") if g[key] else "n/a"

    lines.append(markdown_table(
        ("aircraft", "encounters", "LoS", "not arrived", "mean delay p50 (min)", "max delay p95 (min)",
         "mean extra p50 (%)", "max extra p95 (%)"),
        [(n, g["encounters"], g["los"], g["not_arrived"], pct(g, "mean_delay_min", "p50"),
          pct(g, "max_delay_min", "p95"), pct(g, "mean_extra_path", "p50", 100.0),
          pct(g, "max_extra_path", "p95", 100.0)) for n, g in doc["by_aircraft"].items()]))
    lines += ["", *_flyability_lines(doc.get("flyability"), doc["completed"])]
    lines += _sector_lines(doc.get("sector"))
    lines += ["## Worst encounters", "",
              f"Rerun one alone (same seed, same row): `nftorch campaign --rerun ID --out {directory}`.", ""]
    titles = {"los": "Loss of separation", "not_arrived": "Not arrived", "closest_approach": "Closest approach",
              "max_delay": "Largest delay", "max_extra_path": "Largest extra path", "failed": "Failed"}
    for key, title in titles.items():
        items = doc["worst"][key]
        if not items:
            continue
        body = []
        for r in items:
            extra = None if r["max_extra_path"] is None else 100.0 * r["max_extra_path"]
            tail = r["error"] if r["error"] else (r["trajectory"] or "")
            body.append((r["id"], fmt(r["n_aircraft"], "d"), fmt(r["los_pairs"], "d"),
                         fmt(r["closest_approach_nm"], ".2f"), r["all_arrived"], fmt(r["max_delay_min"], ".2f"),
                         fmt(extra, ".2f"), tail[:160].replace("|", "/")))
        lines += [f"**{title}**", "", markdown_table(
            ("id", "aircraft", "LoS pairs", "closest (nm)", "all arrived", "max delay (min)", "max extra (%)",
             "trajectory / error"), body), ""]
    lines += ["## Figures", "", f"![histograms]({FIGURES['histograms']})", "",
              f"![by aircraft count]({FIGURES['by_aircraft']})", ""]
    return "\n".join(lines)


def plot_report(rows: Sequence[Mapping[str, Any]], directory: str | os.PathLike) -> dict[str, Path]:
    """The two report figures of ``rows`` in ``directory``; ``{key: path}``."""
    from matplotlib.figure import Figure

    from ..io import savefig_atomic

    ok = [r for r in rows if r.get("error") is None]
    directory = Path(directory)

    def values(key, scale=1.0):
        return np.array([r[key] * scale for r in ok if r.get(key) is not None], dtype=np.float64)

    fig = Figure(figsize=(13.0, 3.8))
    axes = fig.subplots(1, 3)
    for ax, (key, scale, label) in zip(axes, (("mean_delay_min", 1.0, "mean delay per encounter (min)"),
                                              ("mean_extra_path", 100.0, "mean extra path per encounter (%)"),
                                              ("closest_approach_nm", 1.0, "closest approach (nm)"))):
        v = values(key, scale)
        if v.size:
            ax.hist(v, bins=min(40, max(5, int(math.sqrt(v.size)))), color="tab:blue", alpha=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel("encounters")
    fig.suptitle(f"{len(ok)} completed encounters")
    paths = {"histograms": savefig_atomic(fig, directory / FIGURES["histograms"])}

    fig = Figure(figsize=(10.0, 3.8))
    axes = fig.subplots(1, 2)
    for ax, (key, scale, label) in zip(axes, (("max_delay_min", 1.0, "max delay per encounter (min)"),
                                              ("max_extra_path", 100.0, "max extra path per encounter (%)"))):
        pts = [(r["n_aircraft"], r[key] * scale) for r in ok if r.get(key) is not None]
        if pts:
            n, v = np.array(pts, dtype=np.float64).T
            ax.scatter(n, v, s=8, alpha=0.5, color="tab:blue", label="encounter")
            counts = np.unique(n)
            ax.plot(counts, [np.median(v[n == c]) for c in counts], color="tab:red", marker="o", ms=3,
                    label="median")
            ax.legend(loc="best", framealpha=0.6)
        ax.set_xlabel("aircraft")
        ax.set_ylabel(label)
    paths["by_aircraft"] = savefig_atomic(fig, directory / FIGURES["by_aircraft"])
    return paths


def write_parquet(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> Path | None:
    """The rows as a Parquet table at ``path`` (atomically: a temporary file, then a rename); None
    (nothing written) without pyarrow. Columns whose values are lists or dicts hold JSON text."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    import json

    keys: list[str] = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    columns = {}
    for k in keys:
        values = [r.get(k) for r in rows]
        if any(isinstance(v, (list, dict)) for v in values):
            values = [None if v is None else json.dumps(v) for v in values]
        columns[k] = values
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(pa.table(columns), tmp)
    os.replace(tmp, path)
    return path


def write_report(directory: str | os.PathLike, figures: bool = True) -> dict[str, Any]:
    """Write ``report.json``, ``report.md`` (and the figures) of a campaign directory, and
    ``results.parquet`` when pyarrow is installed; returns the dict."""
    from ..io import atomic_write_text, write_result_json

    directory = Path(directory)
    if not directory.is_dir():
        raise ConfigError(f"{directory}: no such campaign directory")
    config = read_config(directory)
    if config is None and not (directory / RESULTS).exists():
        raise ConfigError(f"{directory}: neither {CONFIG} nor {RESULTS}; not a campaign directory")
    rows = list(read_rows(directory).values())
    doc = summarize(rows, read_sessions(directory), config.to_dict() if config else None)
    if figures:
        plot_report(rows, directory)
    write_parquet(rows, directory / PARQUET)
    write_result_json(directory / REPORT_JSON, doc)
    atomic_write_text(directory / REPORT_MD, format_markdown(doc, directory))
    return doc
