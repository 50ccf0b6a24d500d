"""The snapshot times of ``--at``: one time, a range with a step, or ``all``.

* one time: ISO 8601, UTC unless an offset is given: ``2018-08-01T10:00``, ``2018-08-01 10:00:00Z``;
  a bare time of day (``10:00``, ``10:00:30Z``) is on the recording's day, when it covers one UTC day;
* a range: ``START/END/STEP``, both ends included when on the grid, the step a duration pandas
  reads (``1h``, ``30min``, ``90s``, ``1h30min``): ``2018-08-01T06:00/2018-08-01T21:00/1h``;
* ``all``: every whole hour inside the recording, ``all/STEP`` every STEP from the recording's
  first whole hour.
"""

from __future__ import annotations

import re

from ..errors import ConfigError

_TIME_OF_DAY = re.compile(r"(\d{1,2}:\d{2}(?::\d{2}(?:\.\d+)?)?)\s*(?:Z|UTC)?", re.I)


def _fmt(ts) -> str:
    return f"{ts:%Y-%m-%dT%H:%M:%SZ}"


def _time(text: str, spec: str, span: tuple):
    import pandas as pd

    text = text.strip()
    bare = _TIME_OF_DAY.fullmatch(text)
    if bare:  # pandas would put it on today's date
        day = span[0].strftime("%Y-%m-%d")
        if span[1].strftime("%Y-%m-%d") != day:
            raise ConfigError(f"--at {spec!r}: {text!r} has no date, and the recording spans more than one day "
                              f"({_fmt(span[0])} to {_fmt(span[1])}): give it as e.g. {day}T{text}")
        text = f"{day}T{bare.group(1)}Z"
    try:
        ts = pd.Timestamp(text)
    except (ValueError, TypeError):
        ts = None
    if ts is None or ts is pd.NaT:
        raise ConfigError(f"--at {spec!r}: {text!r} is not a time (ISO 8601, e.g. 2018-08-01T10:00)")
    return ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")


def _step(text: str, spec: str):
    import pandas as pd

    try:
        step = pd.Timedelta(text.strip())
    except (ValueError, TypeError):
        step = None
    if step is None or step is pd.NaT or step <= pd.Timedelta(0):
        raise ConfigError(f"--at {spec!r}: step {text!r} is not a positive duration (e.g. 1h, 30min, 90s)")
    return step


def snapshot_times(spec: str, span: tuple) -> list:
    """The times (pandas Timestamps, UTC) ``spec`` names; ``span`` = the recording's (first, last)."""
    import pandas as pd

    parts = spec.strip().split("/")
    if parts[0].lower() == "all":
        if len(parts) > 2:
            raise ConfigError(f"--at {spec!r}: 'all' takes at most a step (all or all/STEP)")
        step = _step(parts[1], spec) if len(parts) == 2 else pd.Timedelta("1h")
        start, end = span[0].ceil("h"), span[1]
    elif len(parts) == 1:
        return [_time(parts[0], spec, span)]
    elif len(parts) == 3:
        start, end, step = _time(parts[0], spec, span), _time(parts[1], spec, span), _step(parts[2], spec)
        if end < start:
            raise ConfigError(f"--at {spec!r}: the range ends before it starts")
    else:
        raise ConfigError(f"--at {spec!r}: expected a time, START/END/STEP or all")
    times = []
    t = start
    while t <= end and len(times) <= 10000:
        times.append(t)
        t = t + step
    if len(times) > 10000:
        raise ConfigError(f"--at {spec!r}: more than 10000 snapshot times; use a longer step")
    if not times:
        raise ConfigError(f"--at {spec!r}: no whole {step} step inside the recording "
                          f"({_fmt(span[0])} to {_fmt(span[1])})")
    return times
