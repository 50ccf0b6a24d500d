"""Compare nftorch's ground MPC with BlueSky's MVP on one scenario (issue 8).

    python experiments/compare_bluesky.py --scenario paper3            # any built-in name or JSON file
    python experiments/compare_bluesky.py --scenario ring-8 --traps    # also show the 1.1.1 traps
    python experiments/compare_bluesky.py --scenario paper3 --quick --out /tmp/x   # smoke test

Needs the optional extra (``pip install -e ".[bluesky]"``, bluesky-simulator 1.1.1), or
``--bluesky-python`` naming an interpreter that has it. Runs, on the same scenario:

    bluesky_off      BlueSky headless, conflict detection on, resolution off (unresolved baseline)
    bluesky_mvp      BlueSky headless with MVP (ASAS STATEBASED + RESO MVP)
    nftorch_mpc      nftorch's MPCPlanner (navigation functions on board + ground MPC)
    nftorch_replay   nftorch_mpc's executed trajectory exported as a .scn (waypoints + speeds)
                     and flown by BlueSky with RESO OFF (unless --no-replay): does BlueSky's
                     aircraft model keep nftorch's plan conflict-free?
    bluesky_scn_mvp  BlueSky flying the exported scenario.scn with its RESO MVP (unless --no-reso-nftorch)
    bluesky_scn_nftorch  the same scenario.scn in the same simulator with RESO NFTORCH: nftorch's default
                     planner MPCConfig(seed=--seed) as a BlueSky plugin (nftorch/bsky/reso.py), its
                     vehicle's bank lowered to BlueSky's 25 deg (docs/bluesky.md, "RESO NFTORCH")
    traps_*          with --traps: MVP under the shipped compiled geo functions, and under OpenAP

BlueSky runs in a child process with the settings of ``nftorch.bsky.FAIR_SETTINGS`` (printed
into the table). Every metric comes from :func:`nftorch.metrics.compute_metrics` on the planar
trajectory (BlueSky's lat/lon mapped back), so the rows are computed the same way. Writes into
``--out`` (default ``experiments/results/bluesky/<scenario>``): ``table.md``, ``results.json``,
``trajectories.png`` (one panel per run), ``runs/<run>/trajectory.csv``, and the scenario as
``scenario.scn`` and ``nftorch_trajectory.scn``.
"""

from __future__ import annotations

import dataclasses
import platform
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import explicit_options, fmt, markdown_table, parse_args  # noqa: E402

import nftorch  # noqa: E402
from nftorch import MPCConfig, MPCPlanner, resolve_scenario  # noqa: E402
from nftorch import bsky as nbs  # noqa: E402
from nftorch.io import atomic_write_text, write_result_json, write_trajectory_csv  # noqa: E402
from nftorch.plots import plot_comparison_trajectories  # noqa: E402


@dataclass
class Args:
    """Compare nftorch's MPC with BlueSky's MVP (and no resolution) on one scenario."""

    scenario: str = "paper3"
    """built-in name (paper3, paper6, ring-N, random-N-sSEED) or scenario JSON file"""
    out: str = ""
    """output directory (default experiments/results/bluesky/<scenario name>)"""
    cost: str = "distance"
    """nftorch MPC cost (feasibility, distance, straightness, straightness-reg)"""
    samples: int = 300
    """proposals per MPC step"""
    horizon: int = 6
    """MPC horizon N in segments of T = 3 min"""
    seed: int = 0
    """seed of the MPC planner"""
    bank_limit: float = 0.0
    """if > 0: the MPC's bank-limited turn-rate constraint, degrees (MPCConfig.turn_rate_limit_bank_deg;
    BlueSky's aircraft turn at 25 deg bank). 0: off, as in the paper"""
    max_minutes: float = 240.0
    """time cap of every run (simulated minutes)"""
    dtlook: float = 300.0
    """BlueSky conflict look-ahead, s (DTLOOK; the shipped default 300)"""
    simdt: float = 0.5
    """BlueSky simulation step, s (shipped 0.05; with 0.5 tracks stay within 0.6 nm of it)"""
    bluesky_python: str = ""
    """Python interpreter with bluesky-simulator 1.1.1 (default: this one)"""
    replay: bool = True
    """fly nftorch's executed trajectory in BlueSky too (exported .scn, RESO OFF); --no-replay skips it"""
    replay_every: float = 0.5
    """minutes between the replay's waypoints (ring-8: 0.5 min keeps nftorch's separation within
    0.1 nm; 3 min, the MPC segment, cuts corners and loses separation)"""
    reso_nftorch: bool = True
    """also fly the exported scenario.scn in BlueSky with RESO MVP and with RESO NFTORCH (the in-BlueSky
    rows); --no-reso-nftorch (and --quick) skip them"""
    traps: bool = False
    """also run MVP under the shipped compiled geo functions and under OpenAP, to show the traps"""
    threads: int = 1
    """torch threads of the MPC (1: one core, like BlueSky; on a shared 2-core machine 2 threads
    can be many times slower)"""
    quick: bool = False
    """tiny budget for the smoke test: samples 16, horizon 2, max_minutes 15 (explicit options win)"""


QUICK = {"samples": 16, "horizon": 2, "max_minutes": 15.0, "reso_nftorch": False}

LABELS = {
    "bluesky_off": "BlueSky, no resolution",
    "bluesky_mvp": "BlueSky MVP",
    "nftorch_mpc": "nftorch MPC",
    "nftorch_replay": "nftorch MPC flown by BlueSky",
    "bluesky_scn_mvp": "BlueSky MVP on scenario.scn",
    "bluesky_scn_nftorch": "BlueSky RESO NFTORCH on scenario.scn",
    "traps_compiled_geo": "BlueSky MVP, shipped compiled geo (trap)",
    "traps_openap": "BlueSky MVP, OpenAP performance (trap)",
}


# --------------------------------------------------------------------------------- metrics
def max_turn_rate_deg_min(traj: Any, every_min: float = 0.1) -> float:
    """Largest heading rate (deg/min) over ``every_min`` windows while flying (same resolution for
    every run: nftorch's 0.1 min step)."""
    step = max(1, round(every_min / traj.dt))
    theta = traj.states[0, :, ::step, 2].double().numpy()
    act = traj.active[0, :, ::step].numpy()
    if theta.shape[1] < 2:
        return float("nan")
    d = np.abs(np.degrees(np.diff(theta, axis=1)))
    d = np.where(act[:, 1:] & act[:, :-1], d, 0.0)
    return float(d.max() / (step * traj.dt))


def summary(name: str, m: Any, traj: Any, extra: dict | None = None) -> dict:
    ext = [v for v in m.extra_path_fraction.values() if v is not None]
    arr = [v for v in m.arrival_time_min.values() if v is not None]
    row = {
        "run": name,
        "label": LABELS.get(name, name),
        "los_pairs": m.los_count,
        "los_events": m.los_events,
        "min_separation_nm": m.min_separation_nm,
        "arrival_time_min": m.arrival_time_min,
        "last_arrival_min": max(arr) if arr else None,
        "mean_arrival_min": float(np.mean(arr)) if arr else None,
        "all_arrived": m.all_arrived,
        "path_length_nm": m.path_length_nm,
        "direct_distance_nm": m.direct_distance_nm,
        "extra_path_fraction": m.extra_path_fraction,
        "mean_extra_path": float(np.mean(ext)) if ext else None,
        "max_extra_path": float(np.max(ext)) if ext else None,
        "min_speed_kt": m.min_speed_kt,
        "max_speed_kt": m.max_speed_kt,
        "speed_violation_fraction": m.speed_violation_fraction,
        "max_turn_rate_deg_min": max_turn_rate_deg_min(traj),
        "wall_time_s": m.wall_time_s,
    }
    row.update(extra or {})
    return row


# ----------------------------------------------------------------------------------- table
def _pct(v: Any) -> str:
    return fmt(None if v is None else 100.0 * v, ".1f") + ("%" if v is not None else "")


def summary_table(rows: list[dict]) -> str:
    headers = ["run", "LoS pairs", "min separation (nm)", "last arrival (min)", "mean arrival (min)",
               "all arrived", "extra path: mean / max", "speed range (kt)", "outside envelope",
               "max turn rate (deg/min)", "wall time (s)", "BlueSky's own count: conflicts / LoS"]
    out = []
    for r in rows:
        bs = r.get("bluesky")
        own = f"{len(bs['bluesky_conflict_pairs'])} / {len(bs['bluesky_los_pairs'])}" if bs else "-"
        out.append([f"`{r['run']}` {r['label']}", r["los_pairs"], fmt(r["min_separation_nm"], ".2f"),
                    fmt(r["last_arrival_min"], ".1f"), fmt(r["mean_arrival_min"], ".1f"),
                    "yes" if r["all_arrived"] else "**no**",
                    f"{_pct(r['mean_extra_path'])} / {_pct(r['max_extra_path'])}",
                    f"{fmt(r['min_speed_kt'], '.0f')}-{fmt(r['max_speed_kt'], '.0f')}",
                    _pct(r["speed_violation_fraction"]), fmt(r["max_turn_rate_deg_min"], ".0f"),
                    fmt(r["wall_time_s"], ".2f"), own])
    return markdown_table(headers, out)


def per_aircraft_table(rows: list[dict], ids: tuple[str, ...]) -> str:
    headers = ["aircraft", "direct (nm)"]
    for r in rows:
        headers += [f"{r['run']}: arrival (min)", f"{r['run']}: extra path"]
    out = []
    for i in ids:
        line = [i, fmt(rows[0]["direct_distance_nm"][i], ".1f")]
        for r in rows:
            line += [fmt(r["arrival_time_min"][i], ".1f"), _pct(r["extra_path_fraction"][i])]
        out.append(line)
    return markdown_table(headers, out)


def git_state() -> str:
    """``git describe --always --dirty`` of the repository, or ``unknown``."""
    import subprocess

    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                             timeout=10, cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def settings_text(args: Args, report: dict, mpc_cfg: MPCConfig, mapping: nbs.BlueSkyMapping,
                  scenario: Any) -> str:
    lo, hi = nbs.mapping_error_bounds(scenario.workspace_radius_nm, mapping.deg_per_nm)
    s = report["settings"]
    tas = report["tas_readback_kt"]
    return "\n".join([
        f"- BlueSky: {nbs.BLUESKY_DIST} {report['bluesky_version']}, headless (`bluesky.init(mode='sim', "
        "detached=True)`), in a child process, stepped with `bluesky.sim.step()`.",
        "- BlueSky settings file (written by the run): " + ", ".join(f"`{k} = {v!r}`" for k, v in s.items()) + ".",
        f"- Geo functions in use: `{report['geo_functions']}` (checked before flying: the bearing of (j, i) "
        f"is that of (i, j) + 180 deg: {report['bearing_check_ok']}); conflict detection `{report['cd_method']}` "
        f"(`ASAS STATEBASED`), resolution `RESO MVP` or `RESO OFF`, `RFACH {report['resofach']:g}`, "
        f"protected zone `ZONER` {sorted(set(round(v, 3) for v in report['rpz_nm']))} nm "
        f"(= r_i + r_j), `ZONEDH 1000`, `DTLOOK {report['dtlookahead_s'][0]:g}` s, MVP horizontal "
        "(heading + speed), no priority rules.",
        f"- Performance: `{report['perf_model']}` (nftorch's own `PerfBase` subclass): TAS limits "
        f"[{report['vmin_vmax_kt'][0][0]:g}, {report['vmin_vmax_kt'][1][0]:g}] kt = the scenario's envelope, "
        "enforced by MVP's cap and the commanded-speed limiter; acceleration 2 m/s^2 and bank 25 deg "
        "(BlueSky defaults). OpenAP is loaded but replaced before any aircraft exists (`PERF OFF` is not used).",
        f"- Mapping: lat = y/60, lon = x/60 degrees around (0, 0); compass = (90 - math) mod 360; "
        f"FL{mapping.flight_level}, type {mapping.actype}; BlueSky/planar distance ratio in "
        f"[{lo:.5f}, {hi:.6f}] over the workspace. TAS read back after `CRE`: "
        f"{min(tas):.4f}-{max(tas):.4f} kt (CAS {report['cas_kt'][0]:.2f} kt, Mach {report['mach'][0]:.4f}); "
        f"altitude read back {sorted(set(report['alt_readback_ft']))} ft.",
        f"- Each aircraft flies to its destination by one `ADDWPT acid lat lon FL{mapping.flight_level}`; "
        f"it has arrived (and is deleted) within {mapping.arrival_radius_nm:g} nm of it (planar), as in nftorch. "
        f"The replay flies `nftorch_trajectory.scn`: nftorch's executed trajectory as waypoints every "
        f"{args.replay_every:g} min with the speed of the leg after each, then the destination, `RESO OFF` "
        "(detection on).",
        f"- nftorch: `MPCPlanner(MPCConfig().with_options(cost={mpc_cfg.cost!r}, samples={mpc_cfg.search.samples}, "
        f"horizon={mpc_cfg.horizon}, seed={mpc_cfg.seed}, max_minutes={mpc_cfg.max_minutes:g}, "
        f"turn_rate_limit_bank_deg={mpc_cfg.turn_rate_limit_bank_deg}))`, "
        f"T = {mpc_cfg.sampling_time_min:g} min, dt = {mpc_cfg.model.dt_min:g} min, candidate rollouts "
        f"{mpc_cfg.dtype}; torch {torch.__version__}, torch threads: {torch.get_num_threads()}.",
        "- Metrics: `nftorch.metrics.compute_metrics` on every run's planar trajectory (BlueSky: every "
        f"{args.simdt:g} s; nftorch: every {mpc_cfg.model.dt_min:g} min); LoS = a pair closer than r_i + r_j "
        "while both fly; max turn rate over 0.1 min windows. Wall time: BlueSky's simulation loop "
        "(init, ~5 s, excluded); nftorch's whole closed loop (planning and simulation), on a 2-core machine "
        "shared with other jobs (timings vary by 2x between runs).",
        f"- BlueSky step: `simdt = {args.simdt:g}` s. Against the shipped 0.05 s, MVP's tracks on ring-8 and "
        "paper6 stay within 0.6 nm and its minimum separation within 0.4 nm (its 1 s update falls at "
        "other instants); no LoS appears or disappears.",
    ])


# ------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(Args, argv, description=__doc__.split("\n")[0])
    if args.quick:
        given = explicit_options(Args, argv)
        args = dataclasses.replace(args, **{k: v for k, v in QUICK.items() if k not in given})
    started = time.perf_counter()
    problems = [msg for bad, msg in (
        (args.threads < 1, "--threads must be >= 1"),
        (not 0 < args.simdt <= 5, "--simdt must be in (0, 5] s"),
        (not args.dtlook > 0, "--dtlook must be positive"),
        (not args.max_minutes > 0, "--max-minutes must be positive"),
        (args.bank_limit < 0, "--bank-limit must be >= 0"),
        (not args.replay_every > 0, "--replay-every must be positive")) if bad]
    if problems:
        print(f"compare_bluesky: {'; '.join(problems)}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    scenario = resolve_scenario(args.scenario)
    out = Path(args.out or Path("experiments/results/bluesky") / re.sub(r"[^A-Za-z0-9_.-]", "_", scenario.name))
    out.mkdir(parents=True, exist_ok=True)
    python = args.bluesky_python or None
    ok, why = nbs.bluesky_available(python)
    if not ok:
        print(f"compare_bluesky: {why}", file=sys.stderr)
        return 2
    mapping = nbs.BlueSkyMapping()
    bs_kw = dict(mapping=mapping, settings={"simdt": args.simdt}, max_minutes=args.max_minutes,
                 dtlook_s=args.dtlook, python=python)

    rows, trajs, runs_out = [], {}, {}

    def bluesky(name: str, resolution: str, **kw) -> None:
        t = time.perf_counter()
        r = nbs.run_bluesky(scenario, resolution, **{**bs_kw, **kw})
        print(f"  {name}: {time.perf_counter() - t:.1f} s", flush=True)
        trajs[name] = r.trajectory
        rows.append(summary(name, r.metrics, r.trajectory, {"bluesky": r.report, "init_time_s": r.init_time_s}))
        write_trajectory_csv(out / "runs" / name / "trajectory.csv", r.trajectory, scenario.ids,
                             every=max(1, int(0.1 / r.trajectory.dt + 1e-9)))
        runs_out[name] = r.to_dict()

    print(f"compare_bluesky: {scenario.name} ({scenario.n_aircraft} aircraft) -> {out}", flush=True)
    nbs.export_scn(scenario, out / "scenario.scn", mapping=mapping, dtlook_s=args.dtlook)
    bluesky("bluesky_off", "OFF")
    bluesky("bluesky_mvp", "MVP")

    # the paper's planner, as in the committed comparison; experiments/traffic_benchmark.py compares the default
    cfg = MPCConfig.paper(cost=args.cost, samples=args.samples, horizon=args.horizon, seed=args.seed,
                          max_minutes=args.max_minutes,
                          turn_rate_limit_bank_deg=args.bank_limit if args.bank_limit > 0 else None)
    t = time.perf_counter()
    res = MPCPlanner(cfg).run(scenario, progress=False)
    print(f"  nftorch_mpc: {time.perf_counter() - t:.1f} s", flush=True)
    trajs["nftorch_mpc"] = res.trajectory
    rows.append(summary("nftorch_mpc", res.metrics, res.trajectory,
                        {"mpc_steps": res.mpc_steps, "fallback_steps": res.fallback_steps}))
    csv = write_trajectory_csv(out / "runs" / "nftorch_mpc" / "trajectory.csv", res.trajectory, scenario.ids)
    runs_out["nftorch_mpc"] = res.to_dict()
    replay_scn = nbs.export_scn(scenario, out / "nftorch_trajectory.scn", csv, mapping=mapping,
                                resolution="OFF", dtlook_s=args.dtlook, waypoint_every_min=args.replay_every)
    if args.replay:
        bluesky("nftorch_replay", "OFF", scn=replay_scn)
    if args.reso_nftorch:  # in BlueSky: MVP and nftorch's plugin flying the same .scn in the same simulator
        bluesky("bluesky_scn_mvp", "MVP", scn=out / "scenario.scn")
        bluesky("bluesky_scn_nftorch", "NFTORCH", scn=out / "scenario.scn")
        nft = rows[-1]["bluesky"]["nftorch"]
        rows[-1].update(mpc_steps=nft["plans"], fallback_steps=sum(p["fallback"] for p in nft["log"]),
                        refused_plans=len(nft["refused"]))
    if args.traps:
        bluesky("traps_compiled_geo", "MVP", settings={"simdt": args.simdt, "prefer_compiled": True},
                allow_traps=True)
        bluesky("traps_openap", "MVP", perf="OPENAP", allow_traps=True)  # BlueSky's OpenAP as shipped: CAS limits read as TAS

    report = rows[1]["bluesky"]
    main_runs = [r for r in rows if not r["run"].startswith("traps_")]
    trap_runs = [r for r in rows if r["run"].startswith("traps_")]
    panels = [(LABELS[r["run"]], trajs[r["run"]]) for r in main_runs]
    plot_comparison_trajectories(panels, scenario, out / "trajectories.png", ncols=min(len(panels), 4),
                                 title=f"{scenario.name}: BlueSky (no resolution, MVP) and nftorch MPC")
    sections = [
        f"# {scenario.name}: nftorch MPC against BlueSky MVP",
        "",
        f"Generated by `experiments/compare_bluesky.py --scenario {args.scenario}"
        + (" --traps" if args.traps else "") + (" --quick" if args.quick else "")
        + ("" if args.reso_nftorch or args.quick else " --no-reso-nftorch")
        + (f" --bank-limit {args.bank_limit:g}" if args.bank_limit > 0 else "")
        + (f" --replay-every {args.replay_every:g}" if args.replay_every != 0.5 else "")
        + f"` (nftorch {nftorch.__version__} at git {git_state()}, {platform.python_implementation()} "
        f"{platform.python_version()}). "
        f"{scenario.n_aircraft} aircraft, workspace {scenario.workspace_radius_nm:g} nm, protected radius "
        f"{sorted(set(a.radius_nm for a in scenario.aircraft))} nm (LoS below r_i + r_j), envelope "
        f"[{scenario.speed_limits_kt[0]:g}, {scenario.speed_limits_kt[1]:g}] kt TAS.",
        "",
        summary_table(main_runs),
        "",
        "Extra path is flown / direct - 1 up to the arrival, so a straight flight shows -0.5 % (it stops 2 nm "
        "short of its 400 nm route). A 25 deg bank turn (BlueSky's) at 454 kt is 67 deg/min. "
        "BlueSky's own count (its conflict detection, its distances) exists for the BlueSky runs only.",
        "",
        "Per aircraft (arrival = first time within 2 nm of the destination; extra path = flown / direct - 1):",
        "",
        per_aircraft_table(main_runs, scenario.ids),
        "",
        "![trajectories](trajectories.png)",
        "",
    ]
    if trap_runs:
        sections += ["## The bluesky-simulator 1.1.1 traps on this scenario", "",
                     "Same MVP run with one fair setting undone: the shipped `prefer_compiled = True` "
                     "(compiled geo functions, `ASAS STATEBASED`), or BlueSky's default OpenAP performance "
                     "model instead of the envelope.", "",
                     summary_table([rows[1]] + trap_runs), ""]
    if args.reso_nftorch:
        nft_row = next(r for r in rows if r["run"] == "bluesky_scn_nftorch")
        sections += ["## In BlueSky: RESO MVP and RESO NFTORCH on the same .scn", "",
                     "Both rows fly `scenario.scn` (the export of this scenario: `ASAS CSTATEBASED`, its zone, "
                     "look-ahead and `RFACH`, the aircraft's `CRE` and `ADDWPT`) in the same simulator and settings; "
                     "only its `RESO` line differs (`PLUGIN LOAD NFTORCH` + `RESO NFTORCH` for nftorch's row). "
                     "`RESO NFTORCH` is nftorch's default planner `MPCConfig(seed="
                     f"{args.seed})` (not the paper planner of the `nftorch_mpc` row), its vehicle's bank limit "
                     "lowered to BlueSky's 25 deg, planning every T = 3 min from BlueSky's state; between plans "
                     "BlueSky flies the on-board law's rates each ASAS second (docs/bluesky.md). "
                     f"MPC steps {nft_row['mpc_steps']}, fallback steps {nft_row['fallback_steps']}, "
                     f"refused plan steps {nft_row['refused_plans']}.", ""]
    sections += ["## Settings", "", settings_text(args, report, cfg, mapping, scenario), ""]
    text = "\n".join(sections)
    atomic_write_text(out / "table.md", text)
    write_result_json(out / "results.json", {
        "scenario": scenario.to_dict(), "args": dataclasses.asdict(args), "mapping": mapping.to_dict(),
        "fair_settings": nbs.FAIR_SETTINGS, "rows": rows, "runs": runs_out, "git": git_state(),
        "script_time_s": time.perf_counter() - started,
    })
    print(summary_table(rows))
    print(f"wrote {out / 'table.md'} ({time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except nftorch.NFTorchError as e:
        print(f"compare_bluesky: error: {e}", file=sys.stderr)
        sys.exit(2)
