"""Degraded operation: ground-link faults, noisy surveillance and wind, with safety measured under each.

    python experiments/faults.py                       # defaults: ~15 min on 2 cores
    python experiments/faults.py --quick --out /tmp/f  # tiny budget (smoke test)

Encounters: paper3, paper6, ring-8 and ``n_random`` seeded random encounters (3-6 aircraft), or
``--scenarios`` (names or scenario-file globs, e.g. the traffic benchmark's recorded snapshots)::

    python experiments/faults.py --scenarios "experiments/results/traffic/recorded/*Z.json" \
        --conditions link-loss,no-plan --link-start 0 --samples 300 --out /tmp/f
Conditions (one closed-loop run each of the default planner, ``MPCConfig().with_options(samples=...)``):

    nominal                      no fault, calm air
    link-loss                    ground link lost for every aircraft during [link_start, link_end) min
    stale                        every plan applied one sampling period late
    no-plan                      the first aircraft (AC1 in the built-in encounters) never receives a
                                 plan (the others do)
    noise                        surveillance errors of 2 nm, 3 deg, 10 kt (1 sigma)
    wind-<level>-nominal         wind in the plant, the planner assumes calm air
    wind-<level>-expected        wind in the plant, the planner minimises the expected cost over
                                 ``wind_samples`` realisations of the same wind statistics

Per condition: losses of separation (total), minimum separation, envelope violations (fraction of
flying aircraft-samples), arrival delay of the last aircraft against the nominal run, and for the
link loss the violation fraction before, during and after the window (does it recover?).
Writes ``table.md``, ``results.json`` and plots into ``--out``.
"""

from __future__ import annotations

import math
import statistics
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from matplotlib.figure import Figure
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import fmt, is_scenario_file, markdown_table, parse_args  # noqa: E402

from nftorch import MPCConfig, MPCPlanner, paper3, paper6, random_encounter, ring  # noqa: E402
from nftorch.io import atomic_write_text, savefig_atomic, write_result_json  # noqa: E402
from nftorch.wind import WindConfig  # noqa: E402


@dataclass
class Args:
    """Safety and efficiency of the MPC + navigation-function loop under ground faults and wind."""

    samples: int = 0
    """proposals per MPC step (0: the default planner's own, 60)"""
    n_random: int = 20
    """seeded random encounters besides paper3, paper6 and ring-8"""
    scenarios: str = ""
    """encounters to run instead of paper3, paper6, ring-8 and the random ones: comma-separated scenario
    names (traffic-30-s1000, ring-16, ...) or scenario files, with globs (quote them)"""
    first_seed: int = 700
    """seed of the first random encounter"""
    link_start: float = 9.0
    """link-loss window start (min)"""
    link_end: float = 30.0
    """link-loss window end (min)"""
    wind_kt: str = "30"
    """wind levels: uniform and random components of this many kt each (comma-separated)"""
    wind_samples: int = 3
    """realisations the expected-value planner averages over"""
    max_minutes: float = 150.0
    """closed-loop time cap"""
    conditions: str = ""
    """conditions to run (comma-separated names, e.g. nominal,link-loss; empty: all). nominal is always run
    (the arrival delays are against it)"""
    link_aware: bool = True
    """the ground predicts the aircraft its uplink does not reach as they fly (MPCConfig.faults.link_aware);
    --no-link-aware plans as if every uplink arrived"""
    survey_margin_sigmas: float = 1.0
    """under noise, the ground widens each protected radius it clears by this many standard deviations of the
    predicted-position error (MPCConfig.faults.survey_margin_sigmas; 0: clear on the surveys as if exact)"""
    seed: int = 0
    """planner seed (fault and wind seeds derive from it)"""
    out: str = "experiments/results/faults"
    """output directory"""
    quick: bool = False
    """tiny budget for the smoke test"""


def encounters(args: Args):
    if args.scenarios.strip():
        import glob
        import warnings

        from nftorch import resolve_scenario

        specs = []
        for item in (v.strip() for v in args.scenarios.split(",") if v.strip()):
            matches = sorted(glob.glob(item)) if any(c in item for c in "*?[") else [item]
            if not matches:
                raise SystemExit(f"faults.py: error: no scenario file matches {item!r}")
            specs += [m for m in matches if is_scenario_file(m)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # recorded snapshots warn about what their import left out
            return [resolve_scenario(spec) for spec in (specs[:1] if args.quick else specs)]
    found = [paper3(), paper6(), ring(8)] if not args.quick else [paper3()]
    for k in range(args.n_random if not args.quick else 1):
        found.append(random_encounter(3 + k % 4, seed=args.first_seed + k))
    return found


def conditions(args: Args) -> dict[str, dict]:
    """name -> keyword arguments of one run: config overrides, faults, plant wind."""
    out = {
        "nominal": {},
        "link-loss": {"faults": [f"link-loss:{args.link_start:g}-{args.link_end:g}"]},
        "stale": {"faults": ["stale:1"]},
        "no-plan": {"faults": ["no-plan:{first}"]},  # the scenario's first aircraft
        "noise": {"faults": ["noise:2,3,10"]},
    }
    for level in (float(v) for v in args.wind_kt.split(",") if v.strip()):
        wind = WindConfig(uniform_kt=(level, 0.0), random_kt=level, correlation_nm=150.0)
        out[f"wind-{level:g}-nominal"] = {"wind": wind}
        out[f"wind-{level:g}-expected"] = {"wind": wind, "config": {"wind_model": wind, "wind_samples": args.wind_samples}}
    return out


def window_violation(result, start_min: float, end_min: float) -> float:
    """Fraction of flying aircraft-samples outside the envelope within ``[start, end)`` minutes."""
    traj = result.trajectory
    t = traj.times_min
    sel = (t >= start_min) & (t < end_min)
    speed = traj.speeds_kt[0][:, sel]
    flying = traj.active[0][:, sel]
    lo, hi = result.scenario.speed_limits_kt
    if not flying.any():
        return math.nan
    s = speed[flying]
    return float(((s < lo) | (s > hi)).double().mean())


def last_arrival(result) -> float:
    values = [v for v in result.metrics.arrival_time_min.values()]
    return max(values) if all(v is not None for v in values) else math.nan


def base_config(args: Args, horizon: int) -> MPCConfig:
    """The planner every condition modifies: the default ``MPCConfig()`` with ``args``' seed, time cap,
    link awareness and survey margin, and its own search unless ``--samples`` sets the proposals."""
    budget = {"samples": args.samples} if args.samples else {}  # 0: the default planner's own search
    return MPCConfig().with_options(**budget, seed=args.seed, max_minutes=args.max_minutes, horizon=horizon,
                                    link_aware=args.link_aware, survey_margin_sigmas=args.survey_margin_sigmas)


def main(argv=None) -> int:
    args = parse_args(Args, argv)
    if args.quick:
        args = replace(args, samples=12, max_minutes=30.0, link_start=3.0, link_end=12.0, wind_kt="30", wind_samples=2)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    horizon = 3 if args.quick else MPCConfig().horizon
    base = base_config(args, horizon)
    scs = encounters(args)
    conds = conditions(args)
    if args.conditions.strip():
        wanted = {"nominal", *(c.strip() for c in args.conditions.split(",") if c.strip())}
        unknown = wanted - set(conds)
        if unknown:
            raise SystemExit(f"faults.py: error: unknown condition(s) {sorted(unknown)}; known: {sorted(conds)}")
        conds = {name: spec for name, spec in conds.items() if name in wanted}
    print("encounters:", ", ".join(s.name for s in scs))
    rows: dict[str, list] = {name: [] for name in conds}
    bar = tqdm(total=len(scs) * len(conds), desc="fault runs", unit="run")
    for k, sc in enumerate(scs):
        for name, spec in conds.items():
            cfg = base.with_options(**spec.get("config", {}))
            faults = [f.format(first=sc.aircraft[0].id) for f in spec.get("faults", ())]
            result = MPCPlanner(cfg).run(sc, progress=False, faults=faults,
                                         fault_seed=args.seed + k, wind=spec.get("wind"), wind_seed=args.seed + k)
            rows[name].append(result)
            bar.update(1)
    bar.close()

    nominal_last = [last_arrival(r) for r in rows["nominal"]]
    summary = {}
    for name, runs in rows.items():
        delays = [last_arrival(r) - n for r, n in zip(runs, nominal_last) if not math.isnan(last_arrival(r) - n)]
        entry = {
            "los": sum(r.metrics.los_count for r in runs),
            "encounters_with_los": [r.scenario.name for r in runs if r.metrics.los_count > 0],
            "min_separation_nm": min(r.metrics.min_separation_nm for r in runs),
            "closest_encounter": min(runs, key=lambda r: r.metrics.min_separation_nm).scenario.name,
            "speed_violation_mean": statistics.fmean(r.metrics.speed_violation_fraction for r in runs),
            "all_arrived": sum(r.metrics.all_arrived for r in runs),
            "arrival_delay_mean_min": statistics.fmean(delays) if delays else math.nan,
            "fallback_steps": sum(len(r.fallback_steps) for r in runs),
        }
        if name == "link-loss":
            for phase, (a, b) in {"before": (0.0, args.link_start), "during": (args.link_start, args.link_end),
                                  "after": (args.link_end, args.max_minutes)}.items():
                vals = [window_violation(r, a, b) for r in runs]
                vals = [v for v in vals if not math.isnan(v)]
                entry[f"violation_{phase}"] = statistics.fmean(vals) if vals else math.nan
        summary[name] = entry

    headers = ["condition", "LoS", "encounters with LoS", "min sep (nm)", "closest in", "speed viol.", "all arrived", "arrival delay (min)", "fallback steps"]
    table = [[name, s["los"], len(s["encounters_with_los"]), fmt(s["min_separation_nm"], ".2f"), s["closest_encounter"],
              fmt(100 * s["speed_violation_mean"], ".2f") + "%",
              f"{s['all_arrived']}/{len(scs)}", fmt(s["arrival_delay_mean_min"], "+.1f"), s["fallback_steps"]]
             for name, s in summary.items()]
    ll = summary.get("link-loss")
    md = [
        "# Degraded operation: ground faults, noisy surveillance and wind", "",
        f"Command: `python experiments/faults.py{' --quick' if args.quick else ''}"
        f"{f' --n-random {args.n_random}' if args.n_random != Args.n_random else ''}"
        f"{f' --conditions {args.conditions}' if args.conditions else ''}"
        f"{f' --scenarios {chr(34)}{args.scenarios}{chr(34)}' if args.scenarios else ''}"
        f"{f' --link-start {args.link_start:g}' if args.link_start != Args.link_start else ''}"
        f"{f' --link-end {args.link_end:g}' if args.link_end != Args.link_end else ''}"
        f"{f' --samples {args.samples}' if args.samples != Args.samples else ''}"
        f"{f' --max-minutes {args.max_minutes:g}' if args.max_minutes != Args.max_minutes else ''}"
        f"{'' if args.link_aware else ' --no-link-aware'}"
        f"{f' --survey-margin-sigmas {args.survey_margin_sigmas:g}' if args.survey_margin_sigmas != Args.survey_margin_sigmas else ''}"
        f"{f' --out {args.out}' if args.out != Args.out else ''}`; the default planner "
        f"(cost `{base.cost}`, proposal `{base.search.proposal}`), "
        f"{base.search.samples} samples, horizon {horizon}; link loss {args.link_start:g}-{args.link_end:g} min for every "
        f"aircraft; wind levels {args.wind_kt} kt (uniform east component and random component of that size, "
        f"correlation 150 nm); expected-value planning over {args.wind_samples} realisations.", "",
        "Encounters: " + ", ".join(s.name for s in scs), "",
        markdown_table(headers, table), "",
    ]
    if ll is not None:
        md += [f"Link loss, envelope violations before / during / after the window: "
               f"{fmt(100 * ll['violation_before'], '.2f')}% / {fmt(100 * ll['violation_during'], '.2f')}% / "
               f"{fmt(100 * ll['violation_after'], '.2f')}%.", ""]
    atomic_write_text(out / "table.md", "\n".join(md) + "\n")
    write_result_json(out / "results.json", {"args": vars(args), "summary": summary,
                                             "encounters": [s.name for s in scs]})

    fig = Figure(figsize=(10, 4), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    names = list(summary)
    ax1.bar(range(len(names)), [100 * summary[n]["speed_violation_mean"] for n in names])
    ax1.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax1.set_ylabel("envelope violations (% of flying samples)")
    ax2.bar(range(len(names)), [summary[n]["min_separation_nm"] for n in names], color="tab:green")
    ax2.axhline(5.0, color="red", ls="--", label="5 nm (loss of separation)")
    ax2.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax2.set_ylabel("minimum separation over all encounters (nm)")
    ax2.legend()
    savefig_atomic(fig, out / "faults.png")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
