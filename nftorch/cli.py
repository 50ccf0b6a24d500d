"""The ``nftorch`` command line (also ``python -m nftorch``).

Subcommands live in :data:`COMMANDS`: each is a :class:`Command` with a function adding its
arguments and a function running it (returning the exit status). Adding one (``run``, ``animate``,
``bench``, ...) is a pair of functions and one entry.

Exit status: 0 success; 2 bad input (argparse usage errors, and any
:class:`~nftorch.errors.NFTorchError`, reported as one line ``nftorch: error: <message>`` on stderr,
no traceback); 1 an operating-system error reading or writing files (one line too); 130
interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

from .errors import ConfigError, NFTorchError

PROG = "nftorch"
EXIT_OK, EXIT_OS_ERROR, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


@dataclass(frozen=True)
class Command:
    """A subcommand: ``configure(parser)`` adds its arguments, ``run(args)`` returns the exit status."""

    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# ---------------------------------------------------------------------------------- helpers
def _out_dir(path: str) -> Path:
    """``--out`` as a directory, created now so that a bad path fails before any long computation."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _fmt(value, spec: str = ".1f", none: str = "n/a") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return none
    return format(value, spec)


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
    p.add_argument("--law", default=None, metavar="NAME",
                   help="control law (default: the model's default, dnf-saturated)")
    p.add_argument("--no-plots", action="store_true", help="write result.json and trajectory.csv only")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float64",
                   help="floating-point precision of the rollout (default float64)")


def _run_simulate(args: argparse.Namespace) -> int:
    import torch

    from .io import write_run
    from .scenario import resolve_scenario
    from .simulation import ModelConfig, simulate

    scenario = resolve_scenario(args.scenario)
    model = ModelConfig() if args.law is None else ModelConfig(law=args.law)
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


#: subcommand name -> Command; add entries here
COMMANDS: dict[str, Command] = {
    "simulate": Command("fly a scenario with the navigation-function law alone (no ground planner)",
                        _configure_simulate, _run_simulate),
    "field": Command("plot a single aircraft's dipolar navigation function (paper Fig. 1)",
                     _configure_field, _run_field),
}


# ------------------------------------------------------------------------------------ main
def build_parser(commands: Mapping[str, Command] = COMMANDS) -> argparse.ArgumentParser:
    """The argument parser with one subparser per entry of ``commands``."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Ground-assisted conflict resolution with dipolar navigation functions.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, cmd in commands.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _error(message: str) -> None:
    one_line = " ".join(str(message).split())
    print(f"{PROG}: error: {one_line}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    args = build_parser().parse_args(argv)  # usage errors: SystemExit(2) from argparse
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
