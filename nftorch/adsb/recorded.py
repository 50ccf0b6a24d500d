"""The recorded trajectories of a snapshot, written beside its scenario in ``trajectory.csv``'s columns.

``t_min,id,x_nm,y_nm,heading_deg,speed_kt``: minutes from the snapshot time, planar position,
heading (degrees counter-clockwise from +x, in [0, 360)) and recorded ground speed, one row per
recorded sample (every 10 s or so, as recorded, plus the interpolated start and, when the
destination is the horizon, the interpolated end), rows ordered by time, then aircraft.
:func:`nftorch.io.read_trajectory_csv` reads it back.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np

from ..io import CSV_DECIMALS, CSV_HEADER, atomic_write_text


def recorded_csv_text(recorded: Mapping[str, np.ndarray]) -> str:
    """The CSV text of ``{id: (n, 5) [t_min, x_nm, y_nm, heading_deg, speed_kt]}``."""
    rows = []
    for order, (ac_id, track) in enumerate(recorded.items()):
        for r in np.asarray(track, dtype=float):
            rows.append((r[0], order, ac_id, r[1], r[2], r[3] % 360.0, r[4]))
    rows.sort(key=lambda r: (round(r[0], CSV_DECIMALS), r[1]))
    fmt = f"{{:.{CSV_DECIMALS}f}}"
    lines = [",".join(CSV_HEADER)]
    for t, _, ac_id, x, y, h, v in rows:
        h = 0.0 if round(h, CSV_DECIMALS) >= 360.0 else h
        nums = [fmt.format(round(value, CSV_DECIMALS) + 0.0) for value in (t, x, y, h, v)]
        quoted = '"' + ac_id.replace('"', '""') + '"' if any(c in ac_id for c in ',"\r\n') else ac_id
        lines.append(",".join([nums[0], quoted] + nums[1:]))
    return "\n".join(lines) + "\n"


def write_recorded_csv(path: str | os.PathLike, recorded: Mapping[str, np.ndarray]) -> Path:
    """Write :func:`recorded_csv_text` to ``path`` atomically; returns the path."""
    return atomic_write_text(Path(path), recorded_csv_text(recorded))
