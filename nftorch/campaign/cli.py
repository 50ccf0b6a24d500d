"""``nftorch campaign`` and ``nftorch campaign-report``: argument setup and running (entries in nftorch.cli).

``nftorch campaign --encounters SPEC --out DIR [...]`` runs or resumes a campaign and writes its
report; ``nftorch campaign --rerun ID --out DIR`` runs one encounter of DIR again in this process
(same seed, same planner), writes its run directory with plots to ``DIR/rerun/ID`` and says
whether the new row equals the stored one apart from timings.
"""

from __future__ import annotations

import argparse
import json


def configure(p: argparse.ArgumentParser) -> None:
    from ..argtypes import nonnegative_float as _nonnegative_float
    from ..argtypes import nonnegative_int as _nonnegative_int
    from ..argtypes import positive_float as _positive_float
    from ..argtypes import positive_int as _positive_int
    from ..costs import COSTS
    from .engine import ENGINES

    p.add_argument("--encounters", metavar="SPEC",
                   help="traffic-2..30:0-9999 (family, aircraft range, seed range: one encounter per seed), "
                        "random-2..12:0-99, ring-8..32, ring-8, a built-in name, a directory of scenario "
                        "JSON files, or a list file (one scenario name or path per line)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="campaign directory (created; rerunning the same command resumes it)")
    p.add_argument("--planner-config", metavar="FILE",
                   help="JSON object of MPCConfig fields (nested ones such as refine as objects); "
                        "its seed is ignored")
    p.add_argument("--cost", choices=sorted(COSTS), default=None,
                   help="MPC cost (overrides --planner-config; default: the default planner's, detour)")
    p.add_argument("--samples", type=_positive_int, default=None, metavar="K",
                   help="proposals per MPC step (overrides --planner-config; default: the default planner's, 60)")
    p.add_argument("--max-minutes", type=_positive_float, default=None, metavar="M",
                   help="simulated time limit per encounter (overrides --planner-config; default 240)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="fault applied to every encounter, repeatable (as in nftorch run --fault); "
                        "surveillance noise is seeded with the encounter seed")
    p.add_argument("--seed", type=_nonnegative_int, default=0,
                   help="campaign seed; each encounter's planner seed derives from it and the encounter id (default 0)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="W",
                   help="parallel encounters: worker processes, or Ray CPUs (default 1)")
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="local: process pool (default); ray: Ray tasks (pip install -e \".[ray]\")")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="Ray cluster to join (default: start a local one with --workers CPUs)")
    p.add_argument("--keep-trajectories", action="store_true",
                   help="write every encounter's trajectory (default: only those with a LoS or a non-arrival)")
    p.add_argument("--stop-after", type=_nonnegative_float, default=None, metavar="MIN",
                   help="start no encounter after MIN minutes of wall time; those in flight finish, the report "
                        "covers the rows so far, and the same command later goes on")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--rerun", metavar="ID", default=None,
                   help="run encounter ID of the campaign in --out again, alone, and compare with its row")


def _planner(args: argparse.Namespace) -> dict:
    from .config import load_planner_file, planner_from_dict

    data = load_planner_file(args.planner_config) if args.planner_config else {}
    for key in ("cost", "samples", "max_minutes"):
        if getattr(args, key) is not None:
            data[key] = getattr(args, key)
    planner_from_dict(data)  # validate the overrides too
    return data


def _run_rerun(args: argparse.Namespace) -> int:
    from ..io import write_run
    from .runner import rerun_encounter, row_differences

    row, stored, artifact = rerun_encounter(args.out, args.rerun, encounters=args.encounters)
    out = None
    if artifact is not None:
        from pathlib import Path

        out = Path(args.out) / "rerun" / "".join(c if c.isalnum() or c in "-_." else "_" for c in args.rerun)
        write_run(out, artifact.summary, artifact.trajectory, artifact.scenario, goals_nm=artifact.goals_nm)
    print(json.dumps(row, indent=2))
    if out is not None:
        print(f"run directory: {out}")
    if stored is None:
        print("no stored row to compare with")
    else:
        diff = row_differences(row, stored)
        print("same row as stored (apart from timings)" if not diff else f"differs from the stored row in: {', '.join(diff)}")
    return 0


def run(args: argparse.Namespace) -> int:
    from ..errors import ConfigError
    from .runner import run_campaign

    if args.rerun is not None:
        return _run_rerun(args)
    if not args.encounters:
        raise ConfigError("campaign: --encounters SPEC is required (or --rerun ID to rerun one encounter)")
    s = run_campaign(args.encounters, args.out, planner=_planner(args), seed=args.seed, faults=args.fault,
                     workers=args.workers, engine=args.engine, ray_address=args.ray_address,
                     keep_trajectories=args.keep_trajectories, progress=not args.no_progress,
                     stop_after_min=args.stop_after)
    print(f"campaign {s.out_dir}: {s.encounters} encounters, {s.skipped} already done, {s.ran} run now "
          f"({s.engine}, {s.workers} worker(s), {s.wall_time_s:.1f} s); failed {s.failed}, LoS {s.los}, "
          f"not arrived {s.not_arrived}")
    if not s.complete:
        print(f"stopped after {args.stop_after:g} min with {s.encounters - s.skipped - s.ran} encounters to go: "
              f"rerun the same command to go on")
    if s.report is not None:
        from .report import format_bound

        los = s.report["los"]
        if los["n"]:
            print(f"LoS rate {los['count']}/{los['n']}: below {format_bound(los['upper95'])} at 95 %")
        print(f"report: {s.out_dir / 'report.md'}")
    return 0


def configure_report(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="campaign directory (results.jsonl, campaign.json)")
    p.add_argument("--no-figures", action="store_true", help="report.md and report.json only")


def run_report(args: argparse.Namespace) -> int:
    from .report import REPORT_MD, format_bound, write_report

    doc = write_report(args.dir, figures=not args.no_figures)
    los = doc["los"]
    print(f"{doc['rows']} encounters ({doc['failed']} failed); LoS {los['count']}/{los['n']}"
          + (f", below {format_bound(los['upper95'])} at 95 %" if los["n"] else ""))
    print(f"report: {args.dir.rstrip('/')}/{REPORT_MD}")
    return 0
