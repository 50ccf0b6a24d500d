"""BlueSky scenario files in: ``nftorch import-scn FILE.scn --out DIR`` and :func:`import_scn`.

A ``.scn`` file is read as BlueSky 1.1.1 reads it (``bluesky.stack.simstack.readscn``): a line is
``HH:MM:SS.ss>COMMAND ARGS`` (hours and minutes integers, seconds a float); lines shorter than 10
characters and lines starting with ``#`` are skipped, a trailing ``\\`` continues a line, text after
a ``#`` is a comment, a line without a valid time stamp is ignored (BlueSky prints it and goes on),
commands are sorted by time (file order within a time) and one line may hold several commands
separated by ``;`` (``bluesky.stack.stackbase.stack``). Arguments are split at blanks and single
commas, as BlueSky's ``argparser.re_getarg``; ``ACID CMD ARGS`` is ``CMD ACID ARGS`` when ``ACID``
is an aircraft (the stack's swap).

What becomes an aircraft of the scenario (the commands that define traffic):

* ``CRE``/``CREATE acid,type,lat,lon,[hdg,alt,spd]``: start position, heading (compass, true),
  altitude (``FL200`` or feet) and speed (CAS in kt, or Mach: ``M0.8``, ``.8`` and numbers in
  (0.1, 1) as BlueSky's ``txt2spd``; a CAS below BlueSky's CAS/Mach threshold, 2 m/s, is a Mach
  number as in ``vcasormach``), turned into true airspeed at the altitude in ISA with BlueSky's formulas
  (:func:`~nftorch.bsky.mapping.cas_to_tas_kt`, :func:`~nftorch.bsky.mapping.mach_to_tas_kt`).
* at the time stamp of its ``CRE``: ``HDG`` (the start heading; like BlueSky, LNAV off until a
  first waypoint or ``LNAV ON``), ``SPD`` (the start speed), ``ALT`` (the same level within
  200 ft; another is a vertical manoeuvre, not mapped), ``ADDWPT acid lat lon [alt, spd]`` (the
  route), ``DEST acid lat lon`` (its end), ``ORIG acid lat lon`` (kept in the metadata: BlueSky
  does not move an aircraft to its origin), ``LNAV``/``VNAV ON``, ``ZONER`` (the protected zone:
  nftorch's radius is half BlueSky's zone, as in the export).
* destination: with LNAV on, the route's end (``DEST``, else its last waypoint); nftorch flies
  to it directly, so intermediate waypoints and their speed constraints are listed as not mapped.
  Without a route (or with LNAV off): the point straight ahead ``horizon_min`` minutes later at
  its speed, or where it would leave the workspace (its protected disc inside), as ``import-adsb``
  takes a recorded flight's destination. The destination heading is the bearing from the start
  (the scenario default).
* ``RESOOFF acid`` at its creation: the aircraft does not resolve, a non-cooperative aircraft of the
  scenario (``cooperative: false``; BlueSky toggles the flag, so does the import). ``RESOOFF`` is
  what ``export-scn`` writes for one.
* time stamps: an aircraft created at ``t`` enters at ``enter_min = t / 60`` (``export-scn`` writes
  an aircraft with ``enter_min > 0`` under ``enter_min * 60`` s, to 0.01 s). Commands for it at a
  later time (turns, speed and level changes, route edits, ``DEL``) are manoeuvres nftorch's
  planner decides, not traffic; they are listed as not mapped.

Positions: the plane is the export's mapping (:class:`~nftorch.bsky.mapping.BlueSkyMapping`,
``x = lon / deg_per_nm``, ``y = lat / deg_per_nm`` around (0, 0), its exact inverse
:meth:`~nftorch.bsky.mapping.BlueSkyMapping.to_planar`) after a rotation of BlueSky's sphere that
takes the area centre to (0, 0) with north up there. The rotation keeps every distance on the
sphere, so BlueSky's distances and planar ones agree within
:func:`~nftorch.bsky.mapping.mapping_error_bounds` of the largest distance from the centre, at any
latitude; with the centre at (0, 0) it is the identity and a file written by ``export-scn`` reads
back exactly (up to its printed digits). Headings: compass to nftorch's counter-clockwise-from-east
convention (:func:`~nftorch.bsky.mapping.compass_to_math_deg`) after turning them by the rotation's
angle between true north and the plane's north at the aircraft.

Area, layer and workspace as ``import-adsb`` chooses them: the centre is ``center`` or the middle of
the file's latitude and longitude ranges (a file written by ``export-scn`` states its own frame in
its header and is read in it); the workspace is the disc of ``radius_nm`` (300) around it; the layer
``layer`` ``(FL_LO, FL_HI)`` takes the aircraft within 200 ft of it (default: every level, with a
warning when that flattens several levels into one plane). Aircraft outside the layer or workspace,
and one of each pair whose protected discs overlap at the start, are left out. The envelope is the
default [366, 540] kt TAS widened to whole knots to hold every start speed.

Everything not mapped is listed in one :class:`ScnWarning` per file: commands naming navaids,
airports or aircraft instead of coordinates (nftorch has no navigation database), magnetic
headings, vertical manoeuvres, later manoeuvres, aircraft left out and why, and any other command.
Display, run-control and conflict-detection-and-resolution settings (:data:`SETTINGS_COMMANDS`)
are not traffic: they are listed in the metadata only. A file with no aircraft to fly is a
:class:`NoTrafficError` (``nftorch import-scn``: one line, exit status 2).

Writes ``DIR/NAME.json`` (the scenario) and ``DIR/NAME.scn.json`` (where it came from: source,
centre, plane, layer, the mapping's error bounds, each aircraft's callsign, type, level, speed as
given, destination reason, who was left out and why, what was not mapped or ignored).

By level (``--by-level``, :func:`import_scn_by_level`): one scenario per flight level present in the
file, into ``DIR/flL/``, as ``import-adsb --by-level``: each aircraft on the level within 200 ft of its
``CRE`` altitude (multiples of FL10, or ``FL_LO + k 10`` in ``--layer``), the levels in one plane (the
whole file's centre), one warning for the file.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ..adsb.importer import DEFAULT_HORIZON_MIN, DEFAULT_RADIUS_NM, LEVEL_STEP_FL
from ..adsb.snapshot import LEVEL_TOLERANCE_FT
from ..errors import ConfigError, ScenarioError
from .mapping import (KTS_MS, BlueSkyMapping, ScnPlane, cas_to_tas_kt, mach_to_tas_kt, mapping_error_bounds,
                      range_middle)  # ScnPlane: the plane, also nftorch.bsky.scn_import.ScnPlane

#: BlueSky's default protected zone (settings ``asas_pzr``, nm): nftorch radius 2.5 nm
BLUESKY_ZONE_NM = 5.0
#: BlueSky's CAS/Mach threshold (settings ``casmach_threshold``, m/s): a speed below it is a Mach number
CASMACH_THRESHOLD_MS = 2.0
#: an ``ORIG``/``ALT`` this close to the creation's level counts as the same level (ft), as import-adsb's layer
SAME_LEVEL_FT = LEVEL_TOLERANCE_FT
MAX_SCN_BYTES = 20 * 1024 * 1024

#: commands that set up display, run control or conflict detection and resolution, not traffic
SETTINGS_COMMANDS = frozenset("""
    PAN ZOOM TRAIL TRAILS SYMBOL SWRAD DISP COLOUR COL COLOR LABEL LINE LINES POLY POLYGON POLYLINE POLYLINES
    CIRCLE BOX AREA SHOWWIND FILTERALT ECHO PRINT OP RUN START CONTINUE HOLD PAUSE FF FWD DT DTMULT RTF
    REALTIME RT SEED DATE TIME SCEN PLUGIN PLUGINS IMPL IMPLEMENTATION IMPLEMENT ASAS CDMETHOD CD RESO
    RESOOFF RFACH RFACV RMETHH RMETHV DTLOOK DTNOLOOK ZONEDH PZH PZDH PRIORULES NORESO CDMETHOD SSD
    """.split())
_CRE = ("CRE", "CREATE")
_HDG = ("HDG", "HEADING", "TURN")
_SPD = ("SPD", "SPEED")
_ZONER = ("ZONER", "PZR", "RPZ", "PZRADIUS")
#: commands about one aircraft that the import reads
_AIRCRAFT_COMMANDS = (*_HDG, *_SPD, "ALT", "ADDWPT", "DEST", "ORIG", "LNAV", "VNAV", "DEL", "DELETE")
_KNOWN = frozenset((*_CRE, *_ZONER, *_AIRCRAFT_COMMANDS)) | SETTINGS_COMMANDS
#: BlueSky's argument splitter (bluesky.stack.argparser.re_getarg)
_RE_GETARG = re.compile(r'\s*[\'"]?((?<=[\'"])[^\'"]*|(?<![\'"])[^\s,]*)[\'"]?\s*,?\s*(.*)')
#: the frame ``export-scn`` writes in its header (nftorch.bsky.scn.scn_text)
_EXPORT_FRAME = re.compile(r"^# BlueSky scenario exported by nftorch from '(?P<name>[^']*)'|"
                           r"^# Mapping: lat = y_nm \* (?P<dpn>[0-9.eE+-]+), lon = x_nm \* (?P=dpn) "
                           r".*around \(0, 0\)|"
                           r"^# Speed envelope \[(?P<lo>[0-9.]+), (?P<hi>[0-9.]+)\] kt TAS")


class ScnWarning(UserWarning):
    """What a ``.scn`` file holds that its scenario does not (the message lists it)."""


class NoTrafficError(ScenarioError):
    """A ``.scn`` file has no aircraft nftorch can fly."""


# ------------------------------------------------------------------------------------ reading
@dataclass(frozen=True)
class ScnCommand:
    """One stack command of a file: time stamp (s), line number, the command's words (upper case
    except the first, the command name, which is upper-cased)."""

    t_s: float
    line: int
    words: tuple[str, ...]

    @property
    def name(self) -> str:
        return self.words[0]

    @property
    def args(self) -> tuple[str, ...]:
        return self.words[1:]

    def text(self) -> str:
        return f"{_clock(self.t_s)}>{' '.join(self.words)} (line {self.line})"


def split_args(text: str) -> list[str]:
    """A command line's words, split as BlueSky's stack does (blanks, single commas, quotes)."""
    words = []
    rest = text.strip()
    while rest:
        arg, rest = _RE_GETARG.match(rest).groups()
        words.append(arg)
    return words


def read_scn(path: str | Path) -> tuple[list[ScnCommand], list[int], dict[str, str]]:
    """``(commands, bad_lines, header)`` of a ``.scn`` file: its commands sorted by time as BlueSky
    1.1.1's ``readscn`` sorts them, the numbers of the lines BlueSky would skip for a bad time stamp,
    and the frame an ``export-scn`` header states (``name``, ``dpn``, ``lo``, ``hi``; empty otherwise)."""
    from ..scenario import read_bounded

    path = Path(path)
    text = read_bounded(path, MAX_SCN_BYTES, ".scn file").decode("utf-8", errors="replace")
    commands, bad, header = [], [], {}
    prev, first = "", 0
    for number, raw in enumerate(text.splitlines(), start=1):
        if m := _EXPORT_FRAME.match(raw.strip()):
            header.update({k: v for k, v in m.groupdict().items() if v is not None})
        line = raw.strip()
        if len(line) < 10 or line[0] == "#":
            continue
        first = first if prev else number
        line = prev + line
        if line[-1] == "\\":
            prev = f"{line[:-1].strip()} "
            continue
        prev = ""
        line = line.split("#")[0].strip()
        try:
            at = line.index(">")
            hh, mm, ss = line[:at].strip().split(":")[:3]
            t_s = int(hh) * 3600.0 + int(mm) * 60.0 + float(ss)
        except ValueError:
            bad.append(first)
            continue
        if not math.isfinite(t_s):
            bad.append(first)
            continue
        for cmd in line[at + 1:].split(";"):
            words = split_args(cmd)
            if words and words[0]:
                commands.append(ScnCommand(t_s, first, (words[0].upper(), *words[1:])))
    commands.sort(key=lambda c: c.t_s)  # stable: file order within a time, as BlueSky
    return commands, bad, header


def _clock(t_s: float) -> str:
    h, rem = divmod(t_s, 3600.0)
    m, s = divmod(rem, 60.0)
    return f"{int(h):02d}:{int(m):02d}:{s:05.2f}"


# ------------------------------------------------------------------- arguments, as bluesky.tools.misc
def is_lat(text: str) -> bool:
    """Whether a word is a latitude (BlueSky's ``islat``): digits with an optional N/S and DMS marks."""
    t = text.upper().strip().strip("-").strip("+").strip(",").replace('"', "").replace("'", "").replace(".", "")
    if len(t) > 1 and t[0] in "NS":
        t = t[1:]
    try:
        float(t)
    except ValueError:
        return False
    return True


def _dms(text: str, negative_prefix: str, positive_prefix: str) -> float:
    t = text.upper().replace(positive_prefix, "").replace(negative_prefix, "-").replace('"', "'").replace(chr(176), "'")
    sign = -1.0 if "-" in t else 1.0
    if "'" not in t:
        return float(t)
    value, div = 0.0, 1.0
    for part in t.split("'"):
        if part:
            value += sign * abs(float(part)) / div
            div *= 60.0
    return value


def _within(value: float, bound: float, what: str) -> float:
    if not (math.isfinite(value) and abs(value) <= bound):
        raise ValueError(f"{what} {value} outside [-{bound:g}, {bound:g}]")
    return value


def parse_lat(text: str) -> float:
    """Latitude in degrees (``52.3``, ``N52'18'00``, ``S12.5``), as BlueSky's ``txt2lat``."""
    return _within(_dms(text, "S", "N"), 90.0, "latitude")


def parse_lon(text: str) -> float:
    """Longitude in degrees (``4.7``, ``E004'45'``, ``W1.5``), as BlueSky's ``txt2lon``."""
    try:
        value = float(text)
    except ValueError:
        value = _dms(text, "W", "E")
    return _within(value, 360.0, "longitude")


def parse_alt_ft(text: str) -> float:
    """Altitude in feet: ``FL330`` or feet (BlueSky's ``txt2alt``)."""
    if text.upper().startswith("FL") and len(text) >= 4:
        return 100.0 * int(text[2:])
    return _within(float(text), 1e6, "altitude")


def parse_speed(text: str) -> tuple[str, float]:
    """``("mach", M)`` or ``("cas", kt)``, as BlueSky's ``txt2spd`` then ``vcasormach``."""
    t = text.upper()
    v = _within(float(t.replace("M0.", ".").replace("M", ".").replace("..", ".")), 1e5, "speed")
    if 0.1 < v < 1.0 or "M" in t:
        return "mach", v
    if 0.1 < v * KTS_MS < CASMACH_THRESHOLD_MS:
        return "mach", v * KTS_MS
    return "cas", v


def parse_heading(text: str) -> float:
    """A true heading in degrees (``090``, ``90T``); ValueError for a magnetic one or a navaid name."""
    t = text.upper()
    if "M" in t and t.replace("T", "").replace("M", "").replace(".", "").replace("-", "").isdigit():
        raise ValueError("a magnetic heading (no magnetic declination model)")
    if not t.replace("T", "").replace(".", "").replace("-", "").isdigit():
        raise ValueError("a heading towards a waypoint or airport (no navigation database)")
    return float(t.replace("T", ""))


def speed_tas_kt(speed: tuple[str, float], altitude_ft: float) -> float:
    """True airspeed (kt) of a parsed CAS or Mach at ``altitude_ft``, ISA."""
    kind, v = speed
    return mach_to_tas_kt(v, altitude_ft) if kind == "mach" else cas_to_tas_kt(v, altitude_ft)


# --------------------------------------------------------------------------------- the aircraft
@dataclass
class _Flight:
    """What the file says about one aircraft (BlueSky units as given)."""

    callsign: str
    t_s: float
    line: int
    actype: str
    lat: float
    lon: float
    compass_deg: float
    alt_ft: float
    speed: tuple[str, float]
    route: list[tuple[float, float]] = field(default_factory=list)
    dest: tuple[float, float] | None = None
    orig: tuple[float, float] | None = None
    lnav: bool = False
    zone_nm: float | None = None
    drop: str | None = None
    resooff: bool = False


@dataclass
class _Reader:
    """Folds a file's commands into flights, collecting what it cannot map."""

    flights: dict[str, _Flight] = field(default_factory=dict)
    zone_nm: float = BLUESKY_ZONE_NM
    unmapped: dict[str, list[str]] = field(default_factory=dict)
    ignored: Counter = field(default_factory=Counter)

    def note(self, why: str, item: str) -> None:
        self.unmapped.setdefault(why, []).append(item)

    def skip(self, cmd: ScnCommand, why: str) -> None:
        words = " ".join(cmd.words[:3]) + (" ..." if len(cmd.words) > 3 else "")
        self.note(why, f"{words} (line {cmd.line}{f', {_clock(cmd.t_s)}' if cmd.t_s else ''})")

    def run(self, commands: Sequence[ScnCommand]) -> None:
        for cmd in commands:
            words = cmd.words
            if words[0] in self.flights and words[0] not in _KNOWN:  # "ACID CMD ARGS": the stack's swap
                if len(words) == 1:  # "ACID" alone is POS ACID (display)
                    self.ignored["POS"] += 1
                    continue
                cmd = dataclasses.replace(cmd, words=(words[1].upper(), words[0], *words[2:]))
            try:
                self.command(cmd)
            except (ValueError, IndexError):
                self.skip(cmd, "arguments BlueSky would refuse")

    def command(self, cmd: ScnCommand) -> None:
        name, args = cmd.name, cmd.args
        if name in _CRE:
            return self.create(cmd)
        if name == "RESOOFF" and args:
            return self.resooff(cmd)
        if name in SETTINGS_COMMANDS:
            self.ignored[name] += 1
            return None
        if name in _ZONER:
            return self.zone(cmd)
        if name not in _AIRCRAFT_COMMANDS:
            return self.skip(cmd, "not a command nftorch maps")
        f = self.flights.get(args[0].upper()) if args else None
        if f is None:
            return self.skip(cmd, "names no aircraft created before it")
        if f.drop:
            return None
        if cmd.t_s != f.t_s:
            return self.skip(cmd, "a manoeuvre after the aircraft's creation (the planner's to decide)")
        rest = args[1:]
        if name in _HDG:
            f.compass_deg = parse_heading(rest[0])
            f.lnav = False
        elif name in _SPD:
            f.speed = parse_speed(rest[0])
        elif name == "ALT":
            if abs(parse_alt_ft(rest[0]) - f.alt_ft) > SAME_LEVEL_FT:
                self.skip(cmd, "an altitude off the aircraft's level (a vertical manoeuvre; flown at its CRE level)")
        elif name in ("LNAV", "VNAV"):
            on = rest and rest[0].upper() == "ON"
            if name == "LNAV":
                f.lnav = bool(on)
            elif not on:
                self.skip(cmd, "VNAV off (nftorch flies one level)")
        elif name in ("DEL", "DELETE"):
            f.drop = f"deleted at its creation ({cmd.text()})"
        else:
            self.waypoint(cmd, f, name, rest)
        return None

    def create(self, cmd: ScnCommand) -> None:
        a = list(cmd.args) + [""] * 7
        callsign = a[0].upper()
        if not callsign:
            return self.skip(cmd, "no callsign")
        if callsign in self.flights:
            return self.skip(cmd, "an aircraft that already exists (BlueSky ignores it)")
        if not is_lat(a[2]):
            f = _Flight(callsign, cmd.t_s, cmd.line, a[1], math.nan, math.nan, 0.0, 0.0, ("cas", 0.0))
            f.drop = f"created at {a[2]!r}, a navaid, airport or aircraft (no navigation database)"
            self.flights[callsign] = f
            return self.skip(cmd, "created at a navaid, airport or aircraft (no navigation database)")
        lat, lon = parse_lat(a[2]), parse_lon(a[3])
        drop = None
        try:
            hdg = parse_heading(a[4]) if a[4] else 0.0
        except ValueError as e:
            hdg, drop = 0.0, f"{e} {a[4]!r}"
        alt = parse_alt_ft(a[5]) if a[5] else 0.0
        speed = parse_speed(a[6]) if a[6] else ("cas", 0.0)
        self.flights[callsign] = _Flight(callsign, cmd.t_s, cmd.line, a[1], lat, lon, hdg, alt, speed, drop=drop)
        if drop:
            self.skip(cmd, drop.rsplit(" ", 1)[0])
        return None

    def resooff(self, cmd: ScnCommand) -> None:
        """``RESOOFF acid ...``: each named aircraft's "does not resolve" flag toggles, as in BlueSky; one
        that ends with it set is non-cooperative. Only at the aircraft's creation (later: not mapped)."""
        for acid in cmd.args:
            f = self.flights.get(acid.upper())
            if f is None:
                self.skip(cmd, "names no aircraft created before it")
            elif cmd.t_s != f.t_s:
                self.skip(cmd, "a manoeuvre after the aircraft's creation (the planner's to decide)")
            else:
                f.resooff = not f.resooff

    def zone(self, cmd: ScnCommand) -> None:
        radius = float(cmd.args[0]) if cmd.args and cmd.args[0] else -1.0
        if not (math.isfinite(radius) and radius > 0):
            return self.skip(cmd, "no positive zone radius")
        if cmd.t_s > 0:
            return self.skip(cmd, "a zone changed during the run")
        if len(cmd.args) == 1:
            self.zone_nm = radius
            return None
        for acid in cmd.args[1:]:
            f = self.flights.get(acid.upper())
            if f is None:
                self.skip(cmd, "names no aircraft created before it")
            else:
                f.zone_nm = radius
        return None

    def waypoint(self, cmd: ScnCommand, f: _Flight, name: str, rest: Sequence[str]) -> None:
        if not rest or not is_lat(rest[0]):
            why = "a navaid or airport (no navigation database)"
            if name == "ORIG":
                return self.skip(cmd, f"an origin at {why}")
            if name == "ADDWPT" and rest and rest[0].replace("-", "").upper() in ("FLYBY", "FLYOVER", "FLYTURN",
                                                                                "TURNRAD", "TURNRADIUS", "TURNSPD",
                                                                                "TURNSPEED"):
                self.ignored[f"ADDWPT {rest[0].upper()}"] += 1
                return None
            f.drop = f"its route has {name} {rest[0] if rest else ''}: {why}"
            return self.skip(cmd, f"a route through {why}: the aircraft is left out")
        point = (parse_lat(rest[0]), parse_lon(rest[1]))
        if name == "ORIG":
            f.orig = point
        elif name == "DEST":
            f.dest = point
            if not f.route:
                f.lnav = True
        else:
            extra = [v for v in rest[2:] if v]
            if extra and abs(parse_alt_ft(extra[0]) - f.alt_ft) > SAME_LEVEL_FT:
                self.skip(cmd, "a waypoint altitude off the aircraft's level (a vertical manoeuvre)")
            if len(extra) > 1:
                self.skip(cmd, "a waypoint speed constraint (the planner sets the speeds)")
            if len(extra) > 2:
                self.skip(cmd, "a waypoint inserted after or before another (appended to the route)")
            f.route.append(point)
            if len(f.route) == 1:
                f.lnav = True
        return None


# ---------------------------------------------------------------------------------- the import
@dataclass(frozen=True)
class ScnImport:
    """An imported file: the scenario, its metadata (``NAME.scn.json``) and the files written."""

    scenario: Any
    metadata: dict
    warning: str | None
    paths: dict = field(default_factory=dict)


def _layer_ok(alt_ft: float, layer: Sequence[int] | None) -> bool:
    return layer is None or 100.0 * layer[0] - LEVEL_TOLERANCE_FT <= alt_ft <= 100.0 * layer[1] + LEVEL_TOLERANCE_FT


def _straight_destination(x: float, y: float, heading_deg: float, tas_kt: float, horizon_min: float,
                          limit_nm: float) -> tuple[float, float, str]:
    """The point ``horizon_min`` ahead along the heading, or where the route reaches ``limit_nm``."""
    h = math.radians(heading_deg)
    ex, ey = math.cos(h), math.sin(h)
    reach = tas_kt * horizon_min / 60.0
    se = x * ex + y * ey
    exit_nm = -se + math.sqrt(max(0.0, se * se - (x * x + y * y) + limit_nm * limit_nm))
    if reach <= exit_nm:
        return x + reach * ex, y + reach * ey, "horizon"
    return x + exit_nm * ex, y + exit_nm * ey, "workspace edge"


def _check_options(radius_nm: float, layer: Sequence[int] | None, horizon_min: float) -> None:
    if not (math.isfinite(radius_nm) and radius_nm > 0):
        raise ConfigError(f"radius must be a positive number of nm, got {radius_nm}")
    if not (math.isfinite(horizon_min) and horizon_min > 0):
        raise ConfigError(f"horizon must be a positive number of minutes, got {horizon_min}")
    if layer is not None and not (len(layer) == 2 and 0 <= layer[0] <= layer[1] <= 1000):
        raise ConfigError(f"layer must be two flight levels 0 <= FL_LO <= FL_HI <= 1000, got {layer!r}")


def _read(path: Path) -> tuple[list[int], dict[str, str], _Reader]:
    """``(bad_lines, header, reader)``: the file read and folded into flights."""
    commands, bad_lines, header = read_scn(path)
    reader = _Reader()
    reader.run(commands)
    return bad_lines, header, reader


def _default_center(flights: Sequence[_Flight], header: dict[str, str]) -> tuple[float, float]:
    """The frame an ``export-scn`` header states ((0, 0)), else the middle of the file's latitude and
    longitude ranges (start positions, routes and destinations of the aircraft not dropped)."""
    pts = [(f.lat, f.lon) for f in flights if not f.drop] + \
          [p for f in flights if not f.drop for p in f.route + [f.dest] if p is not None]
    if "dpn" in header or not pts:
        return 0.0, 0.0
    return range_middle([p[0] for p in pts], [p[1] for p in pts])


def _notes(left_out: Sequence[str], unmapped: dict[str, list[str]], bad_lines: Sequence[int]) -> list[str]:
    """The parts of a file's warning: aircraft left out, commands not mapped, lines skipped."""
    notes = []
    if left_out:
        notes.append(f"{len(left_out)} aircraft left out: {'; '.join(left_out)}")
    if unmapped:
        notes.append("not mapped: " + "; ".join(
            f"{why} ({len(items)}): {', '.join(items[:4])}{f', and {len(items) - 4} more' if len(items) > 4 else ''}"
            for why, items in unmapped.items()))
    if bad_lines:
        notes.append(f"{len(bad_lines)} line(s) without a valid HH:MM:SS.ss> time stamp, skipped as BlueSky does: "
                     f"{', '.join(map(str, bad_lines[:20]))}{' ...' if len(bad_lines) > 20 else ''}")
    return notes


def scn_scenario(path: str | Path, *, center: Sequence[float] | None = None, radius_nm: float = DEFAULT_RADIUS_NM,
                 layer: Sequence[int] | None = None, horizon_min: float = DEFAULT_HORIZON_MIN,
                 name: str | None = None) -> ScnImport:
    """The scenario of a ``.scn`` file (see the module docstring), not written.

    ``center``: ``(lat, lon)`` of the area centre (default: the frame an ``export-scn`` header states,
    else the middle of the file's latitude and longitude ranges); ``radius_nm``: the workspace radius;
    ``layer``: ``(FL_LO, FL_HI)``, None for every level; ``horizon_min``: how far ahead the
    destination of an aircraft without a route lies. NoTrafficError if no aircraft is left to fly;
    what is not mapped is in ``ScnImport.warning`` (:func:`import_scn` issues it as a :class:`ScnWarning`)."""
    return _scn_scenario(Path(path), center=center, radius_nm=radius_nm, layer=layer, horizon_min=horizon_min,
                         name=name)


def _scn_scenario(path: Path, *, center: Sequence[float] | None, radius_nm: float, layer: Sequence[int] | None,
                  horizon_min: float, name: str | None, level: int | None = None) -> ScnImport:
    """:func:`scn_scenario`; with ``level``, the scenario of that one flight level of a by-level import
    (``layer`` is ``(level, level)``): the aircraft of other levels are not listed as left out and no
    flattening is noted."""
    from ..scenario import DEFAULT_SPEED_LIMITS_KT, MAX_SPEED_KT, Aircraft, Scenario

    _check_options(radius_nm, layer, horizon_min)
    bad_lines, header, reader = _read(path)
    flights = list(reader.flights.values())
    mapping = BlueSkyMapping(deg_per_nm=float(header["dpn"])) if "dpn" in header else BlueSkyMapping()
    if center is None:
        center = _default_center(flights, header)
    if len(center) != 2:
        raise ConfigError(f"center must be (lat, lon), got {center!r}")
    plane = ScnPlane(float(center[0]), float(center[1]), mapping)
    label = name or (header.get("name") or path.stem)
    if not label.strip() or any(c in label for c in "/\\\0") or label in (".", ".."):
        raise ConfigError(f"scenario name {label!r:.80} cannot be a file name in the output directory")
    left_out: list[str] = []
    kept: list[tuple[_Flight, dict]] = []
    levels = Counter()
    for f in flights:
        if f.drop:
            left_out.append(f"{f.callsign} ({f.drop})")
            continue
        if not _layer_ok(f.alt_ft, layer):
            if level is not None:  # on another level: in its own scenario, or listed by the by-level import
                continue
            left_out.append(f"{f.callsign} (at {f.alt_ft:.0f} ft, outside the layer FL{layer[0]:03d}-FL{layer[1]:03d})")
            continue
        tas = speed_tas_kt(f.speed, f.alt_ft) if f.speed[1] > 0 else 0.0
        if not 0.0 < tas <= MAX_SPEED_KT:
            left_out.append(f"{f.callsign} (" + (f"a true airspeed of {tas:.0f} kt" if tas > 0 else
                                                 "no speed: CRE without a speed and no SPD") + ")")
            continue
        r = (f.zone_nm or reader.zone_nm) / 2.0
        x, y = plane.xy_nm(f.lat, f.lon)
        limit = radius_nm - r
        if not math.hypot(x, y) < limit:
            left_out.append(f"{f.callsign} (starts {math.hypot(x, y):.1f} nm from the centre, outside the workspace "
                            f"of radius {radius_nm:g} nm)")
            continue
        heading = plane.heading_deg(f.lat, f.lon, f.compass_deg)
        end = f.dest if f.dest is not None else (f.route[-1] if f.route else None)
        if f.lnav and end is not None:
            dx, dy = plane.xy_nm(*end)
            reason = "DEST" if f.dest is not None else "last waypoint"
            if not math.hypot(dx, dy) < limit:
                left_out.append(f"{f.callsign} (its {reason} is {math.hypot(dx, dy):.1f} nm from the centre, outside "
                                f"the workspace of radius {radius_nm:g} nm)")
                continue
            via = len(f.route) - (0 if f.dest is not None else 1)
            if via > 0:
                reader.note("intermediate waypoints (flown direct to the route's end)", f"{f.callsign}: {via}")
        else:
            dx, dy, reason = _straight_destination(x, y, heading, tas, horizon_min, radius_nm - 2.0 * r)
            if end is not None:
                reader.note("a route with LNAV off after HDG (flown straight ahead)", f.callsign)
        d = {"id": f.callsign, "x_nm": x, "y_nm": y, "heading_deg": heading, "speed_kt": tas,
             "dest_x_nm": dx, "dest_y_nm": dy, "radius_nm": r, "type": f.actype or None}
        if f.t_s > 0:
            d["enter_min"] = f.t_s / 60.0
        if f.resooff:
            d["cooperative"] = False
        levels[round(f.alt_ft / 100.0)] += 1
        kept.append((f, {**d, "_reason": reason, "_tas": tas}))
    aircraft, info = [], []
    for f, d in kept:
        clash = [a for a in aircraft if a.enter_min == d.get("enter_min", 0.0)
                 and math.hypot(a.x_nm - d["x_nm"], a.y_nm - d["y_nm"]) <= a.radius_nm + d["radius_nm"]]
        if clash:
            left_out.append(f"{f.callsign} (its protected zone overlaps {clash[0].id}'s at the start)")
            continue
        reason, tas = d.pop("_reason"), d.pop("_tas")
        aircraft.append(Aircraft.from_dict({k: v for k, v in d.items() if v is not None}))
        info.append({"callsign": f.callsign, "type": f.actype, "created_s": f.t_s, "line": f.line,
                     "altitude_ft": f.alt_ft, "speed_as_given": {f.speed[0]: f.speed[1]}, "tas_kt": round(tas, 4),
                     "destination_reason": reason, "orig": f.orig})
    notes = _notes(left_out, reader.unmapped, bad_lines)
    if layer is None and len(levels) > 1:
        notes.append(f"{sum(levels.values())} aircraft on {len(levels)} flight levels "
                     f"({', '.join(f'FL{v:03d}' for v in sorted(levels))}) flattened into one plane: vertically "
                     "separated crossings count as conflicts (--layer FL_LO FL_HI takes one layer)")
    if not aircraft and level is not None:  # the by-level import lists the level as skipped, and why
        return ScnImport(None, {"level_fl": level, "left_out": left_out, "not_mapped": reader.unmapped}, None)
    if not aircraft:
        raise NoTrafficError(f"{path}: no aircraft nftorch can fly ({len(flights)} created): {' -- '.join(notes)}"
                             if notes else f"{path}: no aircraft nftorch can fly (no CRE)")
    speeds = [a.speed_kt for a in aircraft]
    d_lo, d_hi = DEFAULT_SPEED_LIMITS_KT
    if "lo" in header:
        d_lo, d_hi = float(header["lo"]), float(header["hi"])
    limits = (min(d_lo, math.floor(min(speeds))), max(d_hi, math.ceil(max(speeds))))
    scenario = Scenario(label, float(radius_nm), tuple(aircraft), speed_limits_kt=limits)
    extent = max(max(math.hypot(a.x_nm, a.y_nm), math.hypot(a.dest_x_nm, a.dest_y_nm)) for a in aircraft)
    lo, hi = mapping_error_bounds(extent, mapping.deg_per_nm)
    warning = f"{path.name}: {' -- '.join(notes)}" if notes else None
    metadata = {
        "source": str(path), "name": label, "center_lat_deg": plane.lat_deg, "center_lon_deg": plane.lon_deg,
        "deg_per_nm": mapping.deg_per_nm, "frame": "export-scn header" if "dpn" in header else "centred",
        "workspace_radius_nm": float(radius_nm), "layer_fl": None if layer is None else list(layer),
        "level_fl": level,
        "horizon_min": horizon_min, "speed_limits_kt": list(limits),
        "bluesky_to_planar_distance_ratio": [lo, hi], "extent_nm": extent,
        "aircraft": info, "left_out": left_out, "not_mapped": reader.unmapped,
        "ignored": dict(sorted(reader.ignored.items())), "bad_lines": bad_lines,
    }
    return ScnImport(scenario, metadata, warning)


def import_scn(path: str | Path, out: str | Path, **options) -> ScnImport:
    """Import a ``.scn`` file into ``out``: ``NAME.json`` and ``NAME.scn.json`` (see the module docstring);
    ``options`` as :func:`scn_scenario`. What the scenario leaves out is one :class:`ScnWarning`."""
    from ..io import atomic_write_text, dumps_strict

    result = scn_scenario(path, **options)
    if result.warning:
        warnings.warn(result.warning, ScnWarning, stacklevel=2)
    return _write(result, out)


def _write(result: ScnImport, out: str | Path) -> ScnImport:
    from ..io import atomic_write_text, dumps_strict

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = result.scenario.name
    result.paths["scenario"] = result.scenario.save(out / f"{name}.json")
    result.paths["metadata"] = atomic_write_text(out / f"{name}.scn.json", dumps_strict(result.metadata))
    return result


def flight_level(alt_ft: float, base_fl: int = 0, step_fl: int = LEVEL_STEP_FL) -> int | None:
    """The flight level ``base_fl + k step_fl`` within 200 ft of ``alt_ft`` (``import-adsb --by-level``'s
    levels and tolerance), None if it is further than that from every one."""
    level = base_fl + step_fl * round((alt_ft / 100.0 - base_fl) / step_fl)
    return level if abs(alt_ft - 100.0 * level) <= LEVEL_TOLERANCE_FT else None


def import_scn_by_level(path: str | Path, out: str | Path, *, layer: Sequence[int] | None = None,
                        step_fl: int = LEVEL_STEP_FL, center: Sequence[float] | None = None,
                        radius_nm: float = DEFAULT_RADIUS_NM, horizon_min: float = DEFAULT_HORIZON_MIN,
                        name: str | None = None) -> dict[int, ScnImport]:
    """:func:`import_scn` one flight level at a time: every level present in the file, each into
    ``out/flL/`` (``NAME.json``, ``NAME.scn.json``), as ``import-adsb --by-level`` writes them.

    An aircraft's level is that of its ``CRE`` altitude (the level the import flies it at; an ``ALT`` at
    its creation more than 200 ft off it is a vertical manoeuvre, not mapped, as in the flattened
    import): the level ``L`` within 200 ft of it, ``L`` a multiple of ``step_fl`` (10: the 1000 ft
    cruise levels), or, with ``layer`` ``(FL_LO, FL_HI)``, one of ``FL_LO, FL_LO + step_fl, ..., FL_HI``
    (import-adsb's levels of a layer), aircraft outside the layer left out. An aircraft further than
    200 ft from every level is left out. The levels share the centre (``center``, else the whole
    file's, as :func:`scn_scenario` chooses it) and so the plane. What no level's scenario holds is one
    :class:`ScnWarning` for the file (aircraft left out on each level and between levels, commands not
    mapped, levels where nothing is left to fly, which are not written); NoTrafficError if no level has
    an aircraft to fly. Returns the written imports by level."""
    path = Path(path)
    _check_options(radius_nm, layer, horizon_min)
    if isinstance(step_fl, bool) or not isinstance(step_fl, int) or step_fl <= 0:
        raise ConfigError(f"step_fl must be a positive whole number of flight levels, got {step_fl!r}")
    bad_lines, header, reader = _read(path)
    flights = list(reader.flights.values())
    if center is None:
        center = _default_center(flights, header)
    base = 0 if layer is None else int(layer[0])
    grid = f"multiples of FL{step_fl}" if layer is None else \
        f"FL{base:03d}, FL{base + step_fl:03d}, ... up to FL{int(layer[1]):03d}"
    levels: dict[int, int] = Counter()
    left_out: list[str] = []
    for f in flights:
        if f.drop:
            continue  # listed by every level's import
        level = flight_level(f.alt_ft, base, step_fl)
        if not _layer_ok(f.alt_ft, layer):
            left_out.append(f"{f.callsign} (at {f.alt_ft:.0f} ft, outside the layer FL{layer[0]:03d}-FL{layer[1]:03d})")
        elif level is None or (layer is not None and level > layer[1]):
            left_out.append(f"{f.callsign} (at {f.alt_ft:.0f} ft, more than {LEVEL_TOLERANCE_FT:.0f} ft off every "
                            f"flight level ({grid}))")
        else:
            levels[level] += 1
    found: dict[int, ScnImport] = {}
    unmapped: dict[str, list[str]] = {}
    skipped = []
    for level in sorted(levels):
        res = _scn_scenario(path, center=center, radius_nm=radius_nm, layer=(level, level), horizon_min=horizon_min,
                            name=name, level=level)
        left_out.extend(w for w in res.metadata["left_out"] if w not in left_out)
        for why, items in res.metadata["not_mapped"].items():
            have = unmapped.setdefault(why, [])
            have.extend(i for i in items if i not in have)
        if res.scenario is None:
            skipped.append(f"FL{level:03d}")
        else:
            found[level] = res
    if not levels:  # nothing on any level: each dropped aircraft's reason, from the flattened reading
        left_out = [f"{f.callsign} ({f.drop})" for f in flights if f.drop] + left_out
        unmapped = reader.unmapped
    notes = _notes(left_out, unmapped, bad_lines)
    if skipped:
        notes.append(f"{len(skipped)} flight level(s) with no aircraft nftorch can fly, not written: {', '.join(skipped)}")
    if not found:
        raise NoTrafficError(f"{path}: no aircraft nftorch can fly on any flight level ({len(flights)} created): "
                             f"{' -- '.join(notes)}" if notes else f"{path}: no aircraft nftorch can fly (no CRE)")
    if notes:
        warnings.warn(f"{path.name}: {' -- '.join(notes)}", ScnWarning, stacklevel=2)
    for level, res in found.items():
        _write(res, Path(out) / f"fl{level}")
    return found


# ------------------------------------------------------------------------------------ the command
def configure(p) -> None:
    """Add the ``import-scn`` arguments to an ``argparse`` parser."""
    p.add_argument("source", metavar="FILE.scn", help="a BlueSky scenario file")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--center", nargs=2, type=float, default=None, metavar=("LAT", "LON"),
                   help="area centre, degrees (default: the frame of a file export-scn wrote, else the middle of "
                        "the file's latitude and longitude ranges)")
    p.add_argument("--radius", type=float, default=DEFAULT_RADIUS_NM, metavar="NM",
                   help="workspace radius around the centre, nm (default 300, the built-in scenarios' workspace)")
    p.add_argument("--layer", nargs=2, type=int, default=None, metavar=("FL_LO", "FL_HI"),
                   help="take only aircraft within 200 ft of these flight levels, both included (default: every "
                        "level, flattened into one plane)")
    p.add_argument("--by-level", action="store_true",
                   help="one scenario per flight level present in the file (multiples of FL10, or FL_LO, FL_LO + 10, "
                        "..., FL_HI with --layer; each aircraft within 200 ft of its level, by its CRE altitude) into "
                        "DIR/flL/, as import-adsb --by-level: aircraft on different levels are vertically separated, "
                        "which the planar model cannot see (without it every level is one plane)")
    p.add_argument("--horizon", type=float, default=DEFAULT_HORIZON_MIN, metavar="MIN",
                   help="destination of an aircraft without a route: straight ahead this many minutes later, or "
                        "where it would leave the workspace (default 30)")
    p.add_argument("--name", default=None, help="scenario name (default: the file's name)")


def run(args) -> int:
    """Run ``import-scn`` on parsed ``args``: the warning and a summary line; errors raise (nftorch.cli)."""
    options = dict(center=args.center, radius_nm=args.radius, layer=None if args.layer is None else tuple(args.layer),
                   horizon_min=args.horizon, name=args.name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ScnWarning)
        if args.by_level:
            by_level = import_scn_by_level(args.source, args.out, **options)
            results = [by_level[level] for level in sorted(by_level)]
        else:
            results = [import_scn(args.source, args.out, **options)]
    for w in caught:
        if issubclass(w.category, ScnWarning):
            print(f"nftorch: warning: {' '.join(str(w.message).split())}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    for result in results:
        sc, path = result.scenario, result.paths["scenario"]
        print(f"{path}: {sc.n_aircraft} aircraft"
              + (f", {len(result.metadata['left_out'])} left out" if result.metadata["left_out"] else "")
              + ("" if args.by_level else f"; run it with: nftorch run --scenario {path} --out runs/{sc.name}"))
    if args.by_level:
        first = results[0].paths["scenario"]
        print(f"{len(results)} scenario(s) on {len(results)} flight level(s) "
              f"({', '.join(f'FL{v:03d}' for v in sorted(by_level))}); run one with: nftorch run --scenario {first} "
              f"--out runs/{first.parent.name}-{first.stem}")
    return 0
