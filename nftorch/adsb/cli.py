"""``nftorch import-adsb``: the subcommand's arguments and run (see :mod:`nftorch.adsb.importer`).

Importing this module needs none of the optional dependencies; running the command without them
is one error line naming ``pip install -e ".[traffic]"`` (exit status 2).
"""

from __future__ import annotations

import argparse
import sys
import warnings


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", metavar="SOURCE",
                   help="CSV or Parquet of state vectors (timestamp, icao24, callsign, latitude, longitude, "
                        "altitude, groundspeed, track[, vertical_rate]), a file traffic reads, "
                        "or a traffic sample name (e.g. switzerland)")
    p.add_argument("--at", metavar="TIME",
                   help="snapshot time (ISO 8601, UTC unless an offset is given, e.g. 2018-08-01T10:00; a bare "
                        "10:00 is on the recording's day), "
                        "a range START/END/STEP (e.g. 2018-08-01T06:00/2018-08-01T21:00/1h), "
                        "'all' (every whole hour of the recording) or 'all/STEP'; or give --from and --to")
    p.add_argument("--from", dest="start", metavar="T1",
                   help="with --to, instead of --at: one scenario of every flight in the layer and workspace between "
                        "T1 and T2 (times as --at takes one), each entering where and when it entered in level "
                        "flight, its destination where it left or where it was at T2 (--horizon is not used)")
    p.add_argument("--to", dest="end", metavar="T2", help="the end of the --from window")
    p.add_argument("--non-cooperative", type=float, default=0.0, metavar="FRACTION",
                   help="with --from/--to: this fraction of the aircraft are cooperative: false (each carries its "
                        "recorded track in the scenario and flies it whatever the others do), chosen by --seed "
                        "(default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the --non-cooperative choice (default 0)")
    p.add_argument("--exit-gate", type=float, default=None, metavar="NM",
                   help="with --from/--to: every aircraft's exit gate half-width (default 5, as the built-in flows; "
                        "0: none, arrival within 2 nm of the destination only): each destination is where the flight "
                        "flew on out of the workspace, layer, recording or window, so it has arrived once abeam it "
                        "within NM")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--layer", nargs=2, type=int, default=[340, 380], metavar=("FL_LO", "FL_HI"),
                   help="altitude layer in flight levels, both included (default 340 380)")
    p.add_argument("--by-level", action="store_true",
                   help="import every flight level of --layer apart (FL_LO, FL_LO + 10, ..., FL_HI, each aircraft "
                        "within 200 ft of its level) into DIR/flL/: aircraft on different levels are vertically "
                        "separated in the air, which the planar model cannot see (without it the whole layer is "
                        "one plane)")
    p.add_argument("--radius", type=float, default=300.0, metavar="NM",
                   help="workspace radius around the centre, nm (default 300, the built-in scenarios' workspace: "
                        "the on-board model is scaled by it, see docs/model.md)")
    p.add_argument("--center", nargs=2, type=float, default=None, metavar=("LAT", "LON"),
                   help="workspace centre, degrees (default: the middle of the recording's extent)")
    p.add_argument("--horizon", type=float, default=30.0, metavar="MIN",
                   help="destination: where each flight was this many minutes later, or where it left the "
                        "layer, the workspace or the recording (default 30)")
    p.add_argument("--min-lead", type=float, default=1.0, metavar="MIN",
                   help="leave out one of each pair whose recorded positions come within the protected distance "
                        "in the first MIN minutes: vertically separated in the air, flattened a loss of separation "
                        "no turn avoids (default 1; 0 leaves out only pairs that overlap at the start)")


def run(args: argparse.Namespace) -> int:
    from ._deps import require

    require("pandas", "pyproj")
    from .importer import import_adsb, import_adsb_by_level
    from .snapshot import ADSBWarning

    from ..errors import ConfigError
    from .importer import import_adsb_window, import_adsb_window_by_level

    windowed = args.start is not None or args.end is not None
    if windowed == (args.at is not None) or (windowed and (args.start is None or args.end is None)):
        raise ConfigError("import-adsb: give either --at TIME or both --from T1 and --to T2")
    if args.non_cooperative and not windowed:
        raise ConfigError("import-adsb: --non-cooperative needs --from and --to")
    if args.exit_gate is not None and not windowed:
        raise ConfigError("import-adsb: --exit-gate needs --from and --to")
    options = dict(layer=tuple(args.layer), radius_nm=args.radius, center=args.center, min_lead_min=args.min_lead)
    window_options = dict(options, non_cooperative=args.non_cooperative, seed=args.seed)
    if args.exit_gate is not None:
        window_options["exit_gate_nm"] = args.exit_gate
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ADSBWarning)
        if windowed and args.by_level:
            by_level = import_adsb_window_by_level(args.source, args.start, args.end, args.out, **window_options)
            snaps = [by_level[level] for level in sorted(by_level)]
        elif windowed:
            snaps = [import_adsb_window(args.source, args.start, args.end, args.out, **window_options)]
        elif args.by_level:
            by_level = import_adsb_by_level(args.source, args.at, args.out, horizon_min=args.horizon, **options)
            snaps = [s for level in sorted(by_level) for s in by_level[level]]
        else:
            snaps = import_adsb(args.source, args.at, args.out, horizon_min=args.horizon, **options)
    for w in caught:
        if issubclass(w.category, ADSBWarning):
            print(f"nftorch: warning: {' '.join(str(w.message).split())}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    for s in snaps:
        sc = s.scenario
        lo, hi = sc.speed_limits_kt
        when = (f"entering between {s.time:%Y-%m-%dT%H:%M:%SZ} and {s.end:%Y-%m-%dT%H:%M:%SZ} (at most "
                f"{s.most_in_the_air()} in the air at once)" if windowed else f"at {s.time:%Y-%m-%dT%H:%M:%SZ}")
        print(f"{s.paths['scenario']}: {sc.n_aircraft} aircraft {when}"
              + (f", {len(s.dropped)} dropped" if s.dropped else "")
              + (f", envelope widened to [{lo:g}, {hi:g}] kt" if s.envelope_widened else "")
              + ((f", exit gates {s.exit_gate_nm:g} nm" if s.exit_gate_nm else ", no exit gates") if windowed else "")
              + f"; recorded: {s.paths['recorded'].name}")
    first = snaps[0].paths["scenario"]
    levels = (f" on {len(by_level)} flight levels ({', '.join(f'FL{v:03d}' for v in sorted(by_level))})"
              if args.by_level else "")
    print(f"{len(snaps)} scenario(s){levels}; run one with: nftorch run --scenario {first} "
          f"--out runs/{first.parent.name + '-' if args.by_level else ''}{first.stem}")
    return 0
