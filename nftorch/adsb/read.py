"""Recorded ADS-B state vectors: read a CSV, a Parquet file or a ``traffic`` sample, and check them.

Columns (the names OpenSky and ``traffic`` use; units as ``traffic`` has them):

    timestamp      time of the state vector: ISO 8601 text (UTC unless an offset is given),
                   a datetime column, or a number of seconds since 1970-01-01 UTC
    icao24         transponder address: one aircraft
    callsign       optional: used for the aircraft's id in the scenario
    latitude       degrees north (WGS84)
    longitude      degrees east
    altitude       barometric altitude, ft
    groundspeed    kt
    track          degrees clockwise from true north
    vertical_rate  optional, ft/min (without it, level flight is judged from the altitudes)

SOURCE is a path ending in ``.csv`` (optionally ``.gz``), ``.parquet`` or ``.pq``; with ``traffic``
installed, also any other file ``traffic.core.Traffic.from_file`` reads, or the name of a sample
shipped inside the ``traffic`` package (``switzerland``, ``quickstart``, ...), which is read
straight from the package's files (nothing is downloaded).

Every problem is a :class:`~nftorch.errors.ScenarioError` naming the file and, where one is at
fault, the row (``file.csv:LINE`` counts the header as line 1; other formats ``file row N``, from
0) and the flight: missing columns, unparsable times, missing or non-finite values in a used column.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import ScenarioError
from ._deps import has, require

REQUIRED = ("timestamp", "icao24", "latitude", "longitude", "altitude", "groundspeed", "track")
OPTIONAL = ("callsign", "vertical_rate")
#: numeric columns that must be finite on every row
_NUMERIC = ("latitude", "longitude", "altitude", "groundspeed", "track")
#: file suffixes read with pandas alone
_CSV_SUFFIXES = (".csv", ".csv.gz")
_PARQUET_SUFFIXES = (".parquet", ".pq")


@dataclass(frozen=True)
class StateVectors:
    """Checked state vectors of one recording.

    ``data`` is a pandas DataFrame sorted by ``icao24`` then ``timestamp`` (``datetime64[ns, UTC]``),
    with the columns of the module docstring (``callsign`` filled with ``""`` and ``vertical_rate``
    with NaN where absent) plus ``row``, the row's position in the source (see :meth:`where`).
    ``name`` is the source's short name (file stem or sample name), ``source`` the path or sample.
    """

    data: object
    name: str
    source: str
    csv_lines: bool

    def where(self, row: int) -> str:
        """``file.csv:LINE`` or ``file row N`` for the source row ``row`` (0-based data row)."""
        return f"{self.source}:{row + 2}" if self.csv_lines else f"{self.source} row {row}"

    @property
    def span(self) -> tuple:
        """``(first, last)`` timestamps of the recording (pandas Timestamps, UTC)."""
        ts = self.data["timestamp"]
        return ts.min(), ts.max()


def _sample_file(name: str) -> Path | None:
    """The file of the ``traffic`` sample ``name`` inside the installed package, if there is one."""
    if not has("traffic"):
        return None
    import importlib.util

    spec = importlib.util.find_spec("traffic")
    roots = list(spec.submodule_search_locations or []) if spec else []
    for root in roots:
        samples = Path(root) / "data" / "samples"
        for pattern in (f"{name}.json.gz", f"{name}.jsonl"):
            found = sorted(samples.glob(f"**/{pattern}"))
            if found:
                return found[0]
    return None


def _read_frame(source: str | os.PathLike):
    """``(DataFrame, short name, source label, csv_lines)`` of ``source`` (see the module docstring)."""
    require("pandas", "pyproj")
    import pandas as pd

    text = os.fspath(source)
    path = Path(text)
    lower = text.lower()
    if path.is_file():
        try:
            if lower.endswith(_CSV_SUFFIXES):
                return pd.read_csv(path, dtype={"icao24": str, "callsign": str}), _stem(path), text, True
            if lower.endswith(_PARQUET_SUFFIXES):
                require("pyarrow", why=f"reading {text}")
                return pd.read_parquet(path), _stem(path), text, False
        except (ValueError, OSError) as e:  # pandas' parser errors are ValueErrors
            raise ScenarioError(f"{text}: cannot read: {' '.join(str(e).split())[:300]}") from None
        require("traffic", why=f"reading {text} (not .csv or .parquet)")
        from traffic.core import Traffic

        try:
            t = Traffic.from_file(path)
        except Exception as e:  # traffic raises many kinds; the message is what the user needs
            raise ScenarioError(f"{text}: traffic cannot read it: {' '.join(str(e).split())[:300]}") from None
        if t is None:
            raise ScenarioError(f"{text}: traffic cannot read it (unknown format)")
        return t.data, _stem(path), text, False
    if path.suffix or os.sep in text:
        raise ScenarioError(f"{text}: no such file")
    sample = _sample_file(text)
    if sample is None:
        if not has("traffic"):
            require("traffic", why=f"reading the traffic sample {text!r}")
        raise ScenarioError(f"{text!r}: no such file, nor a sample shipped with traffic")
    try:
        frame = pd.read_json(sample, lines=sample.suffix == ".jsonl", dtype={"icao24": str, "callsign": str})
    except ValueError as e:
        raise ScenarioError(f"{sample}: cannot read the traffic sample: {e}") from None
    return frame, text, f"traffic sample {text!r} ({sample})", False


def _stem(path: Path) -> str:
    name = path.name
    for suffix in _CSV_SUFFIXES + _PARQUET_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def _parse_times(col, where, flights):
    """``col`` as ``datetime64[ns, UTC]``, or ScenarioError naming the first bad row."""
    import numpy as np
    import pandas as pd

    if pd.api.types.is_datetime64_any_dtype(col):
        ts = pd.to_datetime(col)
        ts = ts.dt.tz_localize("UTC") if ts.dt.tz is None else ts.dt.tz_convert("UTC")
    elif pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
        values = col.astype("float64")
        bad = ~np.isfinite(values.to_numpy())
        ts = pd.to_datetime(values.where(~bad), unit="s", utc=True)
    else:
        text = col.astype("string")
        ts = pd.to_datetime(text, utc=True, errors="coerce", format="ISO8601")
        numeric = pd.to_numeric(text, errors="coerce")
        ts = ts.where(ts.notna() | numeric.isna(), pd.to_datetime(numeric, unit="s", utc=True, errors="coerce"))
    ts = ts.astype("datetime64[ns, UTC]")
    bad = np.flatnonzero(ts.isna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise ScenarioError(
            f"{where(i)} (flight {flights[i]}): timestamp {col.iloc[i]!r:.60} is not a time "
            f"(ISO 8601 text, or seconds since 1970-01-01 UTC); {len(bad)} row(s) like it")
    return ts


def load_state_vectors(source: str | os.PathLike) -> StateVectors:
    """Read and check the state vectors of ``source`` (see the module docstring)."""
    import numpy as np
    import pandas as pd

    frame, name, label, csv_lines = _read_frame(source)
    if not isinstance(frame, pd.DataFrame):
        raise ScenarioError(f"{label}: not a table of state vectors")
    missing = [c for c in REQUIRED if c not in frame.columns]
    if missing:
        raise ScenarioError(
            f"{label}: missing column(s) {', '.join(missing)} (needs {', '.join(REQUIRED)}; optional "
            f"{', '.join(OPTIONAL)}; found {', '.join(map(str, frame.columns[:20]))})")
    if frame.empty:
        raise ScenarioError(f"{label}: no state vectors (no rows)")
    frame = frame.reset_index(drop=True)
    probe = StateVectors(None, name, label, csv_lines)
    icao = frame["icao24"].astype("string").str.strip()
    bad = np.flatnonzero((icao.isna() | (icao == "")).to_numpy())
    if len(bad):
        raise ScenarioError(f"{probe.where(int(bad[0]))}: icao24 is empty; {len(bad)} row(s) like it")
    flights = icao.to_numpy(dtype=object)
    out = pd.DataFrame({"row": np.arange(len(frame)), "icao24": flights})
    out["callsign"] = (frame["callsign"].astype("string").str.strip().fillna("").to_numpy(dtype=object)
                       if "callsign" in frame.columns else "")
    out["timestamp"] = _parse_times(frame["timestamp"], probe.where, flights).to_numpy()
    for c in _NUMERIC + ("vertical_rate",):
        if c not in frame.columns:
            out[c] = math.nan
            continue
        values = pd.to_numeric(frame[c], errors="coerce").astype("float64").to_numpy()
        out[c] = values
        if c == "vertical_rate":
            continue
        bad = np.flatnonzero(~np.isfinite(values))
        if len(bad):
            i = int(bad[0])
            what = "position" if c in ("latitude", "longitude") else c
            raise ScenarioError(
                f"{probe.where(i)} (flight {flights[i]}): {c} is {frame[c].iloc[i]!r:.40}, not a finite number "
                f"(a NaN {what}); {len(bad)} row(s) like it: drop them from the file first")
    lat, lon = out["latitude"].to_numpy(), out["longitude"].to_numpy()
    bad = np.flatnonzero((np.abs(lat) > 90.0) | (np.abs(lon) > 180.0))
    if len(bad):
        i = int(bad[0])
        raise ScenarioError(f"{probe.where(i)} (flight {flights[i]}): position ({lat[i]}, {lon[i]}) "
                            "is not a latitude/longitude in degrees")
    out = out.sort_values(["icao24", "timestamp", "row"], kind="stable").reset_index(drop=True)
    return StateVectors(out, name, label, csv_lines)
