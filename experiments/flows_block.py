"""The traffic benchmark's flows block (issue 36): steady-state ``flow-D-sSEED`` traffic, resolvers side by side.

Imported by ``experiments/traffic_benchmark.py`` (``--family flows``, or ``all``); it holds what is
particular to flows: their names, the row fields a flown flow adds (:func:`flow_fields`), the per-density
aggregate with the domino effect parameter, the table, issue 36's targets and the figures.

A flow (:mod:`nftorch.flow`) is a 100 nm sector held at ``D`` aircraft per 10,000 nm^2 for 3 hours after a
30-min warm-up; only the measurement window (warm-up end to end) is counted, with the TU Delft studies'
metrics (:mod:`nftorch.sector_metrics`): conflicts (state-based, 5 nm, 5 min look-ahead, each pair once
per conflict) and losses of separation per flight hour, the intrusion prevention rate IPR, intrusion
severity ``(R - d_min) / R`` and the domino effect parameter
``DEP = conflicts_resolved / conflicts_unresolved - 1`` against the same flow flown unresolved (the
``straight`` resolver's row of that flow). Every resolver's conflicts are counted at one detection
interval, nftorch's 0.1 min sample (BlueSky's log is read at that interval too). Extra path and fuel are
over every aircraft of the flow that arrived (warm-up included), as in the other blocks.
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from common import fmt, markdown_table, percent_cell as _percent

#: the detection interval every resolver's conflicts are counted at (minutes): nftorch's sample
DETECTION_INTERVAL_MIN = 0.1
#: issue 36: no loss of separation and IPR 1 up to this density
CLEAN_UP_TO_D = 20.0
#: issue 36: extra path at most MVP's plus this (a fraction: 0.2 point)
EXTRA_PATH_SLACK = 0.002


def is_flow(name: str) -> bool:
    return name.startswith("flow-")


def flow_names(densities: list[float], seeds: int, first_seed: int, non_cooperative: list[float]) -> list[str]:
    """``flow-D-sSEED[-ncP]`` for every density, seed and non-cooperative fraction (0: none), seed by seed
    (every density's first flow, then every density's second, ...), so that an interrupted run has flown
    every density alike."""
    return [f"flow-{d:g}-s{first_seed + k}" + (f"-nc{100 * f:g}" if f else "")
            for f in non_cooperative for k in range(seeds) for d in densities]


def flow_group(name: str) -> tuple[float, float]:
    """``(non-cooperative percent, density)`` of a flow's name, its group in the table."""
    parts = name.split("-")
    nc = next((float(p[2:]) for p in parts[3:] if p.startswith("nc")), 0.0)
    return nc, float(parts[1])


def group_label(group: tuple[float, float]) -> str:
    nc, d = group
    return f"D = {d:g}" + (f", {nc:g} % non-coop." if nc else "")


def run_minutes(scenario, cap_min: float) -> float:
    """The closed-loop time a flow needs: its last entry plus an hour (the longest crossing is 30 min, and
    a resolved one takes longer), at least ``cap_min``."""
    return max(cap_min, max(a.enter_min for a in scenario.aircraft) + 60.0)


def flow_fields(traj, scenario, result=None) -> dict:
    """What a flown flow adds to its row: the sector metrics over the measurement window
    (``sector``; its LoS events with ``both_non_cooperative``), the LoS between two non-cooperative
    aircraft (no resolver commands either), and, for an MPC run (``result`` a ``RunResult``), each plan
    step's plan time against the aircraft in the air at its start (``steps``: ``[[in_air, plan_s], ...]``)."""
    from nftorch.flow import window_of
    from nftorch.sector_metrics import flown_sector_metrics

    m = flown_sector_metrics(traj, scenario, window_min=window_of(scenario.name), interval_min=DETECTION_INTERVAL_MIN)
    free = {a.id for a in scenario.aircraft if not a.cooperative}
    events = [{**e, "both_non_cooperative": all(p in free for p in e["pair"])} for e in m.los_events]
    sector = m.summary()
    sector.update(window_min=list(m.window_min), interval_min=m.interval_min, lookahead_min=m.lookahead_min,
                  losses_non_cooperative=sum(e["both_non_cooperative"] for e in events), los_events=events[:50])
    fields = {"sector": sector, "n_non_cooperative": len(free),
              "most_in_air": int(traj.active[0].sum(0).max())}
    if result is not None:
        per = traj.steps_per_segment
        in_air = traj.active[0].sum(0)
        fields["steps"] = [[int(in_air[min(k * per, in_air.numel() - 1)]), float(info.plan_time_s)]
                           for k, info in enumerate(result.plan_infos)]
    return fields


def _finite(values) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(v)]


def _mean(values) -> float:
    vals = _finite(values)
    return statistics.fmean(vals) if vals else math.nan


def dep_of(row: dict, unresolved: dict | None) -> float:
    """DEP of one flown flow against its unresolved row (NaN without it, or with no unresolved conflict)."""
    if unresolved is None or "sector" not in unresolved:
        return math.nan
    without = unresolved["sector"]["conflicts"]
    return row["sector"]["conflicts"] / without - 1.0 if without else math.nan


def aggregate(rows: list[dict], unresolved: dict[str, dict]) -> dict:
    """One resolver's flows of one group: sums over the flows for the counts and flight hours, so the
    rates are per flight hour of the group; IPR pooled ``(sum C - sum L) / sum C``; DEP pooled
    ``sum C / sum C_unresolved - 1`` over the flows that have their unresolved row."""
    sec = [r["sector"] for r in rows]
    hours = sum(s["flight_hours"] for s in sec)
    conflicts, losses = sum(s["conflicts"] for s in sec), sum(s["losses"] for s in sec)
    paired = [r for r in rows if r["encounter"] in unresolved]
    c_with = sum(r["sector"]["conflicts"] for r in paired)
    c_without = sum(unresolved[r["encounter"]]["sector"]["conflicts"] for r in paired)
    severities = [e["severity"] for s in sec for e in s["los_events"]]
    plan = _finite(r.get("plan_time_per_step_s") for r in rows)
    audited = [r for r in rows if "max_accel_kt_s" in r]
    return {
        "flows": len(rows),
        "los_flows": sum(s["losses"] > 0 for s in sec),
        "conflicts": conflicts, "losses": losses, "flight_hours": hours,
        "losses_non_cooperative": sum(s.get("losses_non_cooperative", 0) for s in sec),
        "conflicts_per_hour": conflicts / hours if hours else math.nan,
        "losses_per_hour": losses / hours if hours else math.nan,
        "ipr": (conflicts - losses) / conflicts if conflicts else math.nan,
        "severity_mean": statistics.fmean(severities) if severities else math.nan,
        "severity_max": max(severities, default=math.nan),
        "dep": c_with / c_without - 1.0 if c_without else math.nan,
        "dep_flows": len(paired),
        "closest_nm": min(_finite(r.get("closest_approach_nm") for r in rows), default=math.nan),
        "all_arrived": sum(bool(r.get("all_arrived")) for r in rows),
        "extra_mean": _mean(r.get("mean_extra_path") for r in rows),
        "extra_fuel_mean": _mean(r.get("mean_extra_fuel_fraction") for r in rows),
        "mean_in_air": _mean(s["flight_hours"] * 60.0 / (s["window_min"][1] - s["window_min"][0]) for s in sec),
        "most_in_air": max((r.get("most_in_air", 0) for r in rows), default=0),
        "plan_time_median_s": float(np.median(plan)) if plan else math.nan,
        "fallback_steps": sum(r.get("fallback_steps", 0) for r in rows),
        "planned": any("fallback_steps" in r for r in rows),
        "max_accel_kt_s": max(_finite(r.get("max_accel_kt_s") for r in audited), default=math.nan),
        "max_bank_ratio": max(_finite(r.get("max_bank_ratio") for r in audited), default=math.nan),
        "max_envelope_excess_kt": max(_finite(r.get("max_envelope_excess_kt") for r in audited), default=math.nan),
        "audited": bool(audited),
    }


def groups_of(rows_by: dict[str, list[dict]]) -> list[tuple[float, float]]:
    return sorted({flow_group(r["encounter"]) for rows in rows_by.values() for r in rows})


def _unresolved(rows_by: dict[str, list[dict]]) -> dict[str, dict]:
    return {r["encounter"]: r for r in rows_by.get("straight", [])}


def summaries(rows_by: dict[str, list[dict]]) -> dict[str, dict[str, dict]]:
    """``{group label: {resolver: aggregate}}``."""
    ref = _unresolved(rows_by)
    return {group_label(g): {p: aggregate(sel, ref) for p, rs in rows_by.items()
                             if (sel := [r for r in rs if flow_group(r["encounter"]) == g])}
            for g in groups_of(rows_by)}


def table(rows_by: dict[str, list[dict]]) -> str:
    """One line per group (density, non-cooperative share) and resolver."""
    headers = ["flows", "resolver", "mean / most in the air", "LoS (flows)", "conflicts / h", "LoS / h",
               "IPR", "intrusion severity mean / max", "DEP", "closest (nm)", "all home", "extra path mean",
               "extra fuel mean", "plan s/step median", "fallback steps", "max accel (kt/s)", "max bank ratio",
               "envelope excess max (kt)"]
    ref = _unresolved(rows_by)
    body = []
    for g in groups_of(rows_by):
        for planner, rows in rows_by.items():
            sel = [r for r in rows if flow_group(r["encounter"]) == g]
            if not sel:
                continue
            a = aggregate(sel, ref)
            nc = f" ({a['losses_non_cooperative']} between two non-coop.)" if a["losses_non_cooperative"] else ""
            body.append([
                group_label(g), planner, f"{fmt(a['mean_in_air'], '.1f')} / {a['most_in_air']}",
                f"{a['los_flows']} / {a['flows']}", fmt(a["conflicts_per_hour"], ".3f"),
                fmt(a["losses_per_hour"], ".3f") + nc, fmt(a["ipr"], ".3f"),
                f"{fmt(a['severity_mean'], '.3f')} / {fmt(a['severity_max'], '.3f')}",
                "" if planner == "straight" else fmt(a["dep"], ".3f"), fmt(a["closest_nm"], ".2f"),
                f"{a['all_arrived']}/{a['flows']}", _percent(a["extra_mean"]), _percent(a["extra_fuel_mean"]),
                fmt(a["plan_time_median_s"], ".2f", none=""), a["fallback_steps"] if a["planned"] else "",
                fmt(a["max_accel_kt_s"], ".2f", none="") if a["audited"] else "",
                fmt(a["max_bank_ratio"], ".2f", none="") if a["audited"] else "",
                fmt(a["max_envelope_excess_kt"], ".1f", none="") if a["audited"] else ""])
    return markdown_table(headers, body)


def targets(rows_by: dict[str, list[dict]], resolver: str = "nftorch", reference: str = "mvp-openap") -> list[str]:
    """Issue 36's targets per group, for ``resolver`` against the flyable MVP ``reference`` on the flows both
    flew: 0 LoS and IPR 1 up to D = :data:`CLEAN_UP_TO_D`, fewer LoS than the reference above it; DEP at
    most the reference's; extra path at most the reference's + 0.2 point. "open" where the reference has
    no rows (or DEP no unresolved rows). A LoS between two non-cooperative aircraft is nobody's to prevent
    (neither is commanded, and the unresolved flight has it too): the LoS targets count the others, and IPR
    1.0 on the conflicts a resolver can act on holds exactly when none of those is left (every LoS is a
    conflict)."""
    mine = rows_by.get(resolver, [])
    theirs = {r["encounter"]: r for r in rows_by.get(reference, [])}
    ref = _unresolved(rows_by)
    out = []
    for g in groups_of({resolver: mine}):
        sel = [r for r in mine if flow_group(r["encounter"]) == g]
        a = aggregate(sel, ref)
        checks = []
        free = a["losses_non_cooperative"]
        apart = f", {free} between two non-coop. not counted" if free else ""
        if g[1] <= CLEAN_UP_TO_D:
            mine_los = a["losses"] - free
            checks.append(("0 LoS", mine_los == 0, f"{mine_los} LoS{apart}"))
            if free:
                checks.append(("IPR 1.0 on the conflicts a resolver can act on", mine_los == 0,
                               f"{mine_los} LoS outside pairs of two non-coop."))
            else:
                checks.append(("IPR 1.0", a["ipr"] == 1.0 or not a["conflicts"], f"IPR {fmt(a['ipr'], '.3f')}"))
        both = [r for r in sel if r["encounter"] in theirs]
        if both:
            m, t = aggregate(both, ref), aggregate([theirs[r["encounter"]] for r in both], ref)
            if g[1] > CLEAN_UP_TO_D:
                ml, tl = m["losses"] - m["losses_non_cooperative"], t["losses"] - t["losses_non_cooperative"]
                checks.append((f"fewer LoS than {reference}", ml < tl or ml == 0, f"{ml} vs {tl}{apart}"))
            if math.isfinite(m["dep"]) and math.isfinite(t["dep"]):
                checks.append((f"DEP <= {reference}'s", m["dep"] <= t["dep"], f"{m['dep']:.3f} vs {t['dep']:.3f}"))
            if math.isfinite(m["extra_mean"]) and math.isfinite(t["extra_mean"]):
                checks.append((f"extra path <= {reference}'s + 0.2 pt", m["extra_mean"] <= t["extra_mean"] + EXTRA_PATH_SLACK,
                               f"{100 * m['extra_mean']:.2f} vs {100 * t['extra_mean']:.2f} %"))
        cells = [f"{name}: {'met' if ok else 'not met'} ({why})" for name, ok, why in checks]
        if not both:
            cells.append(f"against {reference}: open (no rows)")
        out.append(f"- {group_label(g)} ({len(sel)} flows{f', {len(both)} flown by both' if both else ''}): "
                   + "; ".join(cells))
    return out


def plot_against_density(rows_by: dict[str, list[dict]], path: Path) -> None:
    """Each metric against D, per resolver (cooperative flows: lines; with non-cooperative aircraft: dashed)."""
    from nftorch.io import savefig_atomic

    stats = summaries(rows_by)
    panels = (("conflicts_per_hour", "conflicts per flight hour"), ("losses_per_hour", "LoS per flight hour"),
              ("ipr", "intrusion prevention rate"), ("dep", "domino effect parameter"),
              ("extra_mean", "mean extra path (%)"), ("severity_mean", "intrusion severity (mean)"))
    fig = Figure(figsize=(13, 7), layout="constrained")
    axes = fig.subplots(2, 3, sharex=True).ravel()
    groups = groups_of(rows_by)
    for k, planner in enumerate(rows_by):
        for nc in sorted({g[0] for g in groups}):
            ds = [g[1] for g in groups if g[0] == nc and planner in stats[group_label(g)]]
            if not ds:
                continue
            aggs = [stats[group_label((nc, d))][planner] for d in ds]
            for ax, (key, label) in zip(axes, panels):
                if key == "dep" and planner == "straight":
                    continue
                scale = 100.0 if key == "extra_mean" else 1.0
                ax.plot(ds, [scale * a[key] for a in aggs], marker="o", color=f"C{k}", ls="--" if nc else "-",
                        label=f"{planner}" + (f", {nc:g} % non-coop." if nc else ""))
                ax.set_ylabel(label)
    for ax in axes:
        ax.grid(alpha=0.3)
    for ax in axes[3:]:
        ax.set_xlabel("density D (aircraft per 10,000 nm^2)")
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7)
    savefig_atomic(fig, path)


def plot_plan_time(rows_by: dict[str, list[dict]], path: Path) -> None:
    """Plan time per step against the aircraft in the air at the step, every step of every flow flown by an MPC
    resolver, with the median per 5 aircraft."""
    from nftorch.io import savefig_atomic

    fig = Figure(figsize=(6.5, 4.5), layout="constrained")
    ax = fig.subplots()
    for k, (planner, rows) in enumerate(rows_by.items()):
        steps = np.array([s for r in rows for s in r.get("steps", [])], dtype=float).reshape(-1, 2)
        if not len(steps):
            continue
        ax.scatter(steps[:, 0], steps[:, 1], s=4, alpha=0.25, color=f"C{k}")
        bins = np.floor(steps[:, 0] / 5.0) * 5.0 + 2.5
        centres = sorted(set(bins))
        ax.plot(centres, [np.median(steps[bins == c, 1]) for c in centres], color=f"C{k}", marker="o",
                label=f"{planner}: median per 5 aircraft")
    ax.set_xlabel("aircraft in the air at the step")
    ax.set_ylabel("plan time per step (s)")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    savefig_atomic(fig, path)


def worst_aircraft(name: str, track_path: Path, count: int = 6) -> list[tuple[int, float]]:
    """The ``count`` aircraft of flow ``name`` with the largest extra path in its saved 1-min track
    (``tracks/PLANNER/NAME.npz``): ``[(index, extra path fraction), ...]``, largest first. From 1-min samples,
    so an aircraft's path is short by up to a minute's flight (a direct flight reads slightly below 0)."""
    from nftorch import resolve_scenario

    sc = resolve_scenario(name)
    z = np.load(track_path)
    pos, act = z["positions_nm"], z["active"]
    direct = np.asarray(sc.direct_distance_nm())
    extra = np.full(sc.n_aircraft, -np.inf)
    for a in range(sc.n_aircraft):
        k = np.flatnonzero(act[a])
        if k.size > 1 and direct[a] > 0:
            p = pos[a, k[0]:min(k[-1] + 2, pos.shape[1])]
            extra[a] = np.hypot(*np.diff(p, axis=0).T).sum() / direct[a] - 1.0
    order = np.argsort(-extra)[:count]
    return [(int(a), float(extra[a])) for a in order if np.isfinite(extra[a])]


def plot_worst_tracks(rows: list[dict], planner: str, tracks_dir: Path, path: Path) -> bool:
    """The tracks of the six aircraft with the largest extra path over ``planner``'s flows (each with the
    traffic in the air while it flew, grey; its entry a dot, its destination a cross). False (nothing
    written) where a flow's track is missing (tracks are not committed)."""
    from nftorch import resolve_scenario
    from nftorch.io import savefig_atomic

    found = []
    for r in rows:
        track = tracks_dir / planner / f"{r['encounter']}.npz"
        if not track.exists():
            return False
        found += [(extra, r["encounter"], a, track) for a, extra in worst_aircraft(r["encounter"], track)]
    found = sorted(found, reverse=True)[:6]
    if not found:
        return False
    fig = Figure(figsize=(12, 8), layout="constrained")
    for ax, (extra, name, a, track) in zip(fig.subplots(2, 3).ravel(), found):
        sc = resolve_scenario(name)
        z = np.load(track)
        pos, act = z["positions_nm"], z["active"]
        k = np.flatnonzero(act[a])
        during = act[:, k[0]:k[-1] + 1]
        for b in np.flatnonzero(during.any(1)):
            kb = k[0] + np.flatnonzero(during[b])
            ax.plot(pos[b, kb, 0], pos[b, kb, 1], color="0.82", lw=0.4)
        ax.plot(pos[a, k, 0], pos[a, k, 1], color="C3", lw=1.3)
        ax.plot(*pos[a, k[0]], "o", color="C2")
        ac = sc.aircraft[a]
        ax.plot(ac.dest_x_nm, ac.dest_y_nm, "kx")
        ax.set_title(f"{name} {ac.id}: +{100 * extra:.0f} % path, {k[0]}-{k[-1]} min", fontsize=8)
        ax.set_aspect("equal")
        lim = 1.05 * max(100.0, float(np.abs(pos[a, k]).max()))
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
    fig.suptitle(f"{planner}: the six aircraft with the largest extra path over the flows flown (1-min tracks)")
    savefig_atomic(fig, path, dpi=60)
    return True
