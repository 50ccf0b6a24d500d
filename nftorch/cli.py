"""The ``nftorch`` command line (also ``python -m nftorch``).

Subcommands live in :data:`COMMANDS`: each is a :class:`Command` with a function adding its
arguments and a function running it (returning the exit status). Adding one (``run``, ``animate``,
``bench``, ...) is a pair of functions and one entry. A command with its own parser (``bench``)
sets ``forward=True``: everything after its name reaches ``run`` unparsed as ``args.forwarded``,
after the global options (``nftorch --threads 2 bench --quick``) have been parsed.

Exit status: 0 success; 2 bad input (argparse usage errors, and any
:class:`~nftorch.errors.NFTorchError`, reported as one line ``nftorch: error: <message>`` on stderr,
no traceback); 1 an operating-system error reading or writing files (one line too), and for
``audit`` a failed check (it reports an unreadable file as bad input, 2); 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Mapping, Sequence

from .argtypes import fraction as _fraction
from .argtypes import NONE as _NONE
from .argtypes import nonnegative_float as _nonnegative_float
from .argtypes import nonnegative_float_or_none as _limit_or_none
from .argtypes import nonnegative_int as _nonnegative_int
from .argtypes import positive_float as _positive_float
from .argtypes import positive_float_or_none as _positive_or_none
from .argtypes import positive_int as _positive_int
from .errors import ConfigError, NFTorchError, NumericalError
from .tables import fmt as _fmt

PROG = "nftorch"
EXIT_OK, EXIT_OS_ERROR, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


@dataclass(frozen=True)
class Command:
    """A subcommand: ``configure(parser)`` adds its arguments, ``run(args)`` returns the exit status.

    ``forward``: the command parses its own arguments; ``args.forwarded`` holds the words after its
    name (``--help`` included) and ``configure`` adds nothing.
    """

    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    forward: bool = False


# ---------------------------------------------------------------------------------- helpers
def _out_dir(path: str) -> Path:
    """``--out`` as a directory, created now so that a bad path fails before any long computation."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    return out


def format_summary(result: Mapping, out_dir: Path | None = None) -> str:
    """A few human-readable lines from a result dict (``"scenario"`` and ``"metrics"`` keys)."""
    sc, m = result["scenario"], result["metrics"]
    radii = [ac["radius_nm"] for ac in sc["aircraft"]]
    lines = [f"scenario {sc['name']}: {len(sc['aircraft'])} aircraft, "
             f"{_fmt(result.get('minutes'), 'g')} min simulated"
             + (f" ({result['mode']})" if result.get("mode") else "")]
    if len(radii) > 1:
        threshold = 2 * min(radii)
        lines.append(f"min separation: {_fmt(m['min_separation_nm'], '.2f')} nm "
                     f"(loss of separation below {threshold:g} nm); "
                     f"pairs losing separation: {m['los_count']}")
    else:
        lines.append("min separation: n/a (single aircraft)")
    lo, hi = sc["speed_limits_kt"]
    lines.append(f"speed: {_fmt(m['min_speed_kt'])}-{_fmt(m['max_speed_kt'])} kt "
                 f"(envelope {lo:g}-{hi:g} kt, {100 * m['speed_violation_fraction']:.1f}% of samples outside)")
    arrivals = ", ".join(f"{k} {_fmt(v, '.1f', 'not arrived')}" + ("" if v is None else " min")
                         for k, v in m["arrival_time_min"].items())
    lines.append(f"arrival: {arrivals}")
    if "wall_time_s" in m:
        lines.append(f"wall time: {_fmt(m['wall_time_s'], '.2f')} s")
    if out_dir is not None:
        lines.append(f"output: {out_dir}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------- simulate
def _configure_simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, metavar="S",
                   help="built-in name (paper3, paper6, ring-N, random-N-sSEED) or JSON scenario file")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--minutes", type=float, default=300.0, metavar="M",
                   help="simulated time limit in minutes (default 300; stops early once all have arrived)")
    p.add_argument("--preset", choices=("default", "legacy", "paper", "paper-nf"), default="default",
                   help="on-board loop: 'default' (the flyable vehicle: 30 deg bank, speed envelope held, 1 kt/s, "
                        "the filed speed, the on-board MVP backup dnf-mvp-resume; d_s = 3.5 nm, K_theta = 3/min), 'legacy' "
                        "(the default before issue 33: the field brakes freely, no acceleration limit, law dnf-saturated), "
                        "'paper' (the paper MPC's loop: d_s = 100 nm, K_theta = 1/min, no bank limit) or 'paper-nf' "
                        "(the pure-NF figures 3, 4, 11: law dnf, K_u = 0.015, K_b = 1, product coupling)")
    p.add_argument("--law", default=None, metavar="NAME",
                   help="control law (default: the preset's; the default preset's is dnf-mvp-resume)")
    p.add_argument("--no-plots", action="store_true", help="write result.json and trajectory.csv only")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float64",
                   help="floating-point precision of the rollout (default float64)")


def _run_simulate(args: argparse.Namespace) -> int:
    import torch

    from .io import write_run
    from .scenario import resolve_scenario
    from .simulation import ModelConfig, simulate

    scenario = resolve_scenario(args.scenario)
    model = {"paper": ModelConfig.paper, "paper-nf": ModelConfig.paper_nf,
             "legacy": ModelConfig.legacy}.get(args.preset, ModelConfig)()
    if args.law is not None:
        model = replace(model, law=args.law)
    out = _out_dir(args.out)
    result = simulate(scenario, minutes=args.minutes, model=model,
                      dtype=getattr(torch, args.dtype), progress=True)
    summary = result.to_dict()
    write_run(out, summary, result.trajectory, scenario, plots=not args.no_plots)
    print(format_summary(summary, out))
    return EXIT_OK


# ---------------------------------------------------------------------------------- field
def _configure_field(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, metavar="PATH", help="image file (.png, .pdf, .svg, ...)")
    p.add_argument("--k", type=float, default=None, help="navigation-function exponent k (default: FieldParams)")
    p.add_argument("--eps-nh", type=float, default=None, help="epsilon_nh (default: FieldParams)")
    p.add_argument("--heading-deg", type=float, default=90.0, metavar="H",
                   help="desired arrival heading in degrees, counter-clockwise from +x (default 90)")


def _run_field(args: argparse.Namespace) -> int:
    from .plots import plot_field

    path = plot_field(args.out, k=args.k, eps_nh=args.eps_nh, goal_heading_deg=args.heading_deg)
    print(f"wrote {path}")
    return EXIT_OK


# ------------------------------------------------------------------------------------ run
def _configure_run(p: argparse.ArgumentParser) -> None:
    from .config_args import add_config_arguments

    p.add_argument("--scenario", required=True, metavar="S",
                   help="built-in name (paper3, paper6, ring-N, random-N-sSEED, traffic-N-sSEED) or JSON scenario file")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--preset", choices=("default", "paper"), default="default",
                   help="planner and on-board loop: 'default' (the traffic resolver, docs/model.md) or 'paper' "
                        "(the paper's settings: cost distance, uniform proposal, Table 2's chain, d_s = 100 nm, "
                        "K_theta = 1/min, no bank limit); the settings below change it")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="ground-link/surveillance fault, repeatable: link-loss:START-END[:AC1,AC2], "
                        "stale:DELAY[:START-END][:IDS], no-plan:AC1[,AC2], noise:POS_NM,HDG_DEG,SPD_KT")
    p.add_argument("--fault-seed", type=_nonnegative_int, default=0, help="seed of the surveillance noise (default 0)")
    p.add_argument("--no-plots", action="store_true", help="write result.json and trajectory.csv only")
    add_config_arguments(p)


def format_run_summary(result: Mapping) -> str:
    """The planner lines of a ``nftorch run`` summary (``RunResult.to_dict()`` keys)."""
    cfg = result.get("planner", {})
    steps = result.get("mpc_steps", 0)
    plan_time = result.get("plan_time_s")
    per_step = plan_time / steps if steps and isinstance(plan_time, (int, float)) else None
    fallback = result.get("fallback_steps") or []
    search = cfg.get('search', {})
    lines = [f"planner: cost {cfg.get('cost')}, {search.get('samples')} samples in {search.get('rounds')} rounds, "
             f"horizon {cfg.get('horizon')} "
             f"x {_fmt(cfg.get('sampling_time_min'), 'g')} min, seed {cfg.get('seed')}",
             f"MPC steps: {steps}; plan time {_fmt(plan_time, '.2f')} s ({_fmt(per_step, '.3f')} s/step); "
             f"fallback steps: " + (f"{len(fallback)} ({', '.join(map(str, fallback[:10]))}"
                                     + (", ..." if len(fallback) > 10 else "") + ")" if fallback else "none")
             + (f", {plain} in the plain field" if (plain := sum(bool(st.get("plain_field")) for st in
                                                               result.get("steps") or [])) else "")
]
    if not result.get("complete", True):
        lines.append("run interrupted: partial result")
    return "\n".join(lines)


def _run_run(args: argparse.Namespace) -> int:
    from .config_args import given_options
    from .faults import check_faults, parse_fault
    from .io import write_run
    from .planner import MPCConfig, MPCPlanner
    from .scenario import resolve_scenario

    base = MPCConfig.paper() if args.preset == "paper" else MPCConfig()
    config = base.with_options(**given_options(args))
    faults = tuple(parse_fault(spec) for spec in args.fault)
    planner = MPCPlanner(config)  # loads (and validates) a proposal checkpoint before any work
    scenario = resolve_scenario(args.scenario)
    check_faults(faults, scenario.ids)
    out = _out_dir(args.out)
    # KeyboardInterrupt before any step: 130
    try:
        result = planner.run(scenario, progress=True, faults=faults, fault_seed=args.fault_seed)
    except NumericalError as exc:
        partial = getattr(exc, "partial", None)
        if partial is not None:  # save what was executed, then report the one-line error
            summary = partial.to_dict()
            write_run(out, summary, partial.trajectory, scenario, goals_nm=partial.applied_goals_nm[..., :2],
                      plots=not args.no_plots)
        raise
    summary = result.to_dict()
    traj = result.trajectory
    summary.setdefault("minutes", round((traj.states.shape[2] - 1) * traj.dt, 9))
    write_run(out, summary, traj, scenario, goals_nm=result.applied_goals_nm[..., :2], plots=not args.no_plots)
    print(format_summary(summary))
    print(format_run_summary(summary))
    print(f"output: {out}")
    if not result.complete:
        print(f"{PROG}: interrupted after {result.mpc_steps} MPC step(s); partial result written to {out}",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK


# -------------------------------------------------------------------------------- animate
def _configure_animate(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="run directory (trajectory.csv and result.json, from run or simulate)")
    p.add_argument("--out", default=None, metavar="PATH", help="GIF file (default DIR/animation.gif)")
    p.add_argument("--fps", type=_positive_float, default=10.0, help="frames per second (default 10)")
    p.add_argument("--every-min", type=_positive_float, default=1.0, metavar="M",
                   help="simulated minutes between frames (default 1)")


def _load_run_dir(run_dir: Path):
    """``(result dict, Scenario, tracks)`` of a run directory (:func:`nftorch.run_dir.read_run_dir`)."""
    from .run_dir import read_run_dir

    return read_run_dir(run_dir)


def _run_animate(args: argparse.Namespace) -> int:
    from . import plots

    run_dir = Path(args.dir)
    result, scenario, tracks = _load_run_dir(run_dir)
    out = Path(args.out) if args.out else run_dir / "animation.gif"
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a directory")
    if set(tracks) != set(scenario.ids):
        raise ConfigError(f"{run_dir / 'trajectory.csv'}: aircraft {sorted(tracks)} do not match the scenario "
                          f"of result.json {sorted(scenario.ids)}")
    metrics = result.get("metrics")
    arrival = metrics.get("arrival_time_min") if isinstance(metrics, dict) else None
    n_frames = len(plots.animation_times(tracks, args.every_min))
    path = plots.animate_run(tracks, scenario, out, fps=args.fps, every_min=args.every_min,
                             arrival_time_min=arrival if isinstance(arrival, dict) else None,
                             title=f"{scenario.name}" + (f" ({result['mode']})" if isinstance(result.get("mode"), str)
                                                          and result.get("mode") else ""))
    print(f"wrote {path} ({n_frames} frames, {n_frames / args.fps:.1f} s at {args.fps:g} fps)")
    return EXIT_OK


# ---------------------------------------------------------------------------------- audit
EXIT_AUDIT_FAILED = 1


def _configure_audit(p: argparse.ArgumentParser) -> None:
    from .audit import AuditLimits

    d = AuditLimits()
    p.add_argument("dir", metavar="DIR", help="run directory (trajectory.csv and result.json: from run or simulate, "
                                              "or another resolver's run written in that format)")
    p.add_argument("--accel-limit", type=_positive_float, default=d.accel_limit_kt_s, metavar="KT_S",
                   help=f"longitudinal acceleration limit, kt per second (default {d.accel_limit_kt_s:g})")
    p.add_argument("--bank-deg", type=_positive_float, default=d.bank_deg, metavar="DEG",
                   help=f"bank limit phi: heading rates up to g tan(phi) / V at the flown speed V (default {d.bank_deg:g})")
    p.add_argument("--envelope-tolerance", type=_nonnegative_float, default=d.envelope_tolerance_kt, metavar="KT",
                   help=f"how far outside the scenario's speed envelope a sample may lie (default {d.envelope_tolerance_kt:g} kt)")
    p.add_argument("--json", action="store_true", help="print the audit as JSON (nftorch.audit.Audit.to_dict)")
    p.epilog = ("exit status: 0 every check passes; 1 some check fails; 2 bad input (a missing or malformed "
                "run directory, a bad option; also an unreadable file)")


def format_audit(audit) -> str:
    """One line per check of an :class:`~nftorch.audit.Audit` (value, limit, PASS/FAIL, where), then the
    speed range, the sharpest turn and the verdict."""
    from .audit import CHECKS

    lo, hi = audit.speed_limits_kt
    t0, t1 = audit.t_range_min
    replayed = (f" ({len(audit.replayed)} flying recorded tracks: judged on separation only)"
                if audit.replayed else "")
    lines = [f"audit of {audit.scenario or 'a run'}: {audit.n_aircraft} aircraft{replayed}, {audit.n_samples} "
             f"samples, {t0:g}-{t1:g} min"]
    labels = {"separation": "separation", "envelope": "envelope excess", "heading_rate": "heading rate",
              "acceleration": "acceleration"}
    specs = {"separation": ".3f", "envelope": ".2f", "heading_rate": ".1f", "acceleration": ".2f"}
    for name, c in zip(CHECKS, audit.checks):
        head = f"{labels[name]:<16} {_fmt(c.value, specs[name]):>9} {c.unit:<7}  limit {_fmt(c.limit, specs[name])} {c.unit}"
        if c.value is None:
            why = "single aircraft" if name == "separation" else "every aircraft flies a recorded track"
            lines.append(f"{head}  PASS  (no sample: {why})")
            continue
        failing = audit.failing_aircraft(name)
        where = f"{', '.join(c.aircraft)} at {c.t_min:.2f} min"
        if name == "envelope":
            where += f" ({c.speed_kt:.1f} kt; envelope {lo:g}-{hi:g} kt)"
        elif name == "heading_rate":
            where += f" (at {c.speed_kt:.1f} kt: bank ratio {c.ratio:.3f} of {audit.limits.bank_deg:g} deg)"
        elif name == "acceleration":
            where += f" (to {c.speed_kt:.1f} kt)"
        count = (f"; {c.violations} {'pair-samples' if name == 'separation' else 'samples'} fail, "
                 f"{len(failing)} of {audit.n_aircraft} aircraft" if not c.passed else "")
        lines.append(f"{head}  {'PASS' if c.passed else 'FAIL'}  {where}{count}")
    s, f, turn = audit.slowest, audit.fastest, audit.sharpest_turn
    if s is not None:
        lines.append(f"speed            {s.value:.1f} kt ({s.aircraft} at {s.t_min:.2f} min) to {f.value:.1f} kt "
                     f"({f.aircraft} at {f.t_min:.2f} min)")
    if turn is not None:
        lines.append(f"sharpest turn    {turn.value:.1f} deg/min ({turn.aircraft} at {turn.t_min:.2f} min, "
                     f"at {turn.speed_kt:.1f} kt)")
    lines.append("audit: " + ("PASS" if audit.passed else
                              "FAIL (" + ", ".join(n for n, c in zip(CHECKS, audit.checks) if not c.passed) + ")"))
    return "\n".join(lines)


def _run_audit(args: argparse.Namespace) -> int:
    from .audit import AuditLimits, audit_run
    from .io import dumps_strict

    limits = AuditLimits(accel_limit_kt_s=args.accel_limit, bank_deg=args.bank_deg,
                         envelope_tolerance_kt=args.envelope_tolerance)
    try:
        audit = audit_run(args.dir, limits)
    except OSError as e:  # an unreadable file is bad input here: exit 1 means a failed check
        raise ConfigError(f"{getattr(e, 'filename', None) or args.dir}: {e.strerror or e}") from None
    sys.stdout.write(dumps_strict(audit.to_dict()) if args.json else format_audit(audit) + "\n")
    return EXIT_OK if audit.passed else EXIT_AUDIT_FAILED


# ---------------------------------------------------------------------------------- bench
def _run_bench(args: argparse.Namespace) -> int:
    """Run the source checkout's ``experiments/bench.py`` as ``__main__`` (the benchmark is not part of
    the installed package); its ``sys.exit`` status ends the command."""
    import runpy

    script = Path(__file__).resolve().parents[1] / "experiments" / "bench.py"
    if not script.is_file():
        raise NFTorchError("the benchmark is not installed with nftorch: it lives in the source repository's "
                           "experiments/bench.py (run nftorch bench, or python experiments/bench.py, in a checkout)")
    saved = sys.argv
    # the global --threads first, so that a --threads after ``bench`` overrides it
    sys.argv = [str(script), "--threads", str(args.threads), *args.forwarded]
    try:
        runpy.run_path(str(script), init_globals={"PROG": f"{PROG} bench"}, run_name="__main__")
    finally:
        sys.argv = saved
    return EXIT_OK


#: subcommand name -> Command; add entries here
COMMANDS: dict[str, Command] = {
    "simulate": Command("fly a scenario with the on-board loop alone (no ground planner): the navigation-function law, and the default vehicle's MVP backup",
                        _configure_simulate, _run_simulate),
    "field": Command("plot a single aircraft's dipolar navigation function (paper Fig. 1)",
                     _configure_field, _run_field),
    "run": Command("fly a scenario with the ground MPC planner choosing intermediate goals",
                   _configure_run, _run_run),
    "animate": Command("write an animated GIF of a run directory",
                       _configure_animate, _run_animate),
    "audit": Command("check a run directory against the vehicle's limits: separation, speed envelope, heading "
                     "rate at the flown speed, acceleration (exit 1 if a check fails)", _configure_audit, _run_audit),
    "bench": Command("benchmark rollouts and end-to-end runs (docs/performance.md): runs a source checkout's "
                     "experiments/bench.py; `nftorch bench --help` lists its options", lambda p: None, _run_bench,
                     forward=True),
    "export-scn": Command("write a scenario (optionally a flown trajectory as waypoints) as a BlueSky .scn file",
                          lambda p: _bluesky().add_export_arguments(p), lambda a: _bluesky().run_export_scn(a)),
    "import-scn": Command("turn a BlueSky .scn file's traffic (CRE, ADDWPT, DEST, HDG, SPD, ALT, time stamps) into a "
                          "scenario", lambda p: _scn_import().configure(p), lambda a: _scn_import().run(a)),
    "bluesky-plugin": Command("install nftorch as a BlueSky plugin (then RESO NFTORCH in BlueSky; docs/bluesky.md)",
                              lambda p: _bsky_plugin().configure(p), lambda a: _bsky_plugin().run(a)),
    "campaign": Command("run or resume a safety campaign over many encounters (results.jsonl, report.md)",
                        lambda p: _campaign().configure(p), lambda a: _campaign().run(a)),
    "campaign-report": Command("write the report (report.md, report.json, figures) of a campaign directory",
                               lambda p: _campaign().configure_report(p), lambda a: _campaign().run_report(a)),
    "import-adsb": Command("turn recorded ADS-B state vectors into scenarios (needs pip install -e \".[traffic]\")",
                           lambda p: _adsb_cli().configure(p), lambda a: _adsb_cli().run(a)),
}


def _adsb_cli():
    from .adsb import cli  # nftorch import-adsb; imports without the traffic extra installed

    return cli


def _bluesky():
    from .bsky import scn  # imports without BlueSky installed

    return scn


def _scn_import():
    from .bsky import scn_import  # imports without BlueSky installed

    return scn_import


def _bsky_plugin():
    from .bsky import plugin  # imports without BlueSky installed

    return plugin


def _campaign():
    from .campaign import cli  # nftorch campaign and campaign-report

    return cli


# ------------------------------------------------------------------------------------ main
def build_parser(commands: Mapping[str, Command] = COMMANDS) -> argparse.ArgumentParser:
    """The argument parser with one subparser per entry of ``commands``."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Ground-assisted conflict resolution with dipolar navigation functions.")
    parser.add_argument("--threads", type=_positive_int, default=1, metavar="N",
                        help="torch intra-op threads (default 1: the rollouts' tensors are small, and more threads "
                             "are much slower on a loaded machine; docs/performance.md)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, cmd in commands.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help, add_help=not cmd.forward)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _error(message: str) -> None:
    one_line = " ".join(str(message).split())
    print(f"{PROG}: error: {one_line}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)  # usage errors: SystemExit(2) from argparse
    if COMMANDS[args.command].forward:
        at = argv.index(args.command)
        args = parser.parse_args(argv[:at + 1])  # the global options alone, strictly
        args.forwarded = argv[at + 1:]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    import torch

    torch.set_num_threads(args.threads)
    try:
        return args._run(args)
    except NFTorchError as e:
        _error(str(e) or type(e).__name__)
        return EXIT_USAGE
    except OSError as e:
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        _error(f"{where}{e.strerror or e}")
        return EXIT_OS_ERROR
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
