"""``import_adsb``: recorded state vectors in, nftorch scenarios (and what was really flown) out.

Snapshots (:func:`import_adsb`, ``--at``) take the aircraft in the air at an instant; a window
(:func:`import_adsb_window`, ``--from T1 --to T2``) takes every flight of the layer and workspace
between two times as one scenario with entries (:mod:`nftorch.adsb.day`), named
``<source name>-<T1>-<T2>`` (``switzerland-20180801T0500Z-2200Z``), its files as below.

For each snapshot time, into ``out``:

    NAME.json            the scenario (:func:`nftorch.load_scenario`, ``nftorch run --scenario``)
    NAME.recorded.csv    the recorded trajectories (columns of trajectory.csv; see ``recorded``)
    NAME.adsb.json       where it came from: source, time, centre, layer, horizon, envelope,
                         each aircraft's icao24, callsign, altitude and why its destination is
                         where it is, and the aircraft dropped with the reason

with ``NAME = <source name>-<YYYYmmddTHHMM>Z`` (seconds added when not zero).
:func:`import_adsb_by_level` writes one such folder per flight level, ``out/flL/``.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Sequence

from ..errors import ConfigError, ScenarioError
from ..io import dumps_strict
from .project import SectorPlane
from .read import StateVectors, load_state_vectors
from .recorded import write_recorded_csv
from .day import EXIT_GATE_NM, Window, take_window
from .snapshot import MIN_LEAD_MIN, ADSBWarning, NoAircraftError, Recording, Sector, Snapshot, take_snapshot
from .times import snapshot_times

DEFAULT_LAYER_FL = (340, 380)
DEFAULT_RADIUS_NM = 300.0
DEFAULT_HORIZON_MIN = 30.0
#: flight levels between adjacent cruise levels (1000 ft, RVSM)
LEVEL_STEP_FL = 10


def default_center(vectors: StateVectors) -> tuple[float, float]:
    """The middle of the recording's latitude and longitude ranges."""
    d = vectors.data
    return (float(d["latitude"].min() + d["latitude"].max()) / 2.0,
            float(d["longitude"].min() + d["longitude"].max()) / 2.0)


def write_snapshot(snapshot: Snapshot, out: str | os.PathLike, recorded: bool = True) -> dict[str, Path]:
    """Write the three files of ``snapshot`` into ``out`` (see the module docstring); without
    ``NAME.recorded.csv`` when ``recorded`` is False (nothing will replay the recorded flights)."""
    from ..io import atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = snapshot.scenario.name
    paths = {"scenario": snapshot.scenario.save(out / f"{name}.json"),
             "metadata": atomic_write_text(out / f"{name}.adsb.json", dumps_strict(snapshot.metadata()))}
    if recorded:
        paths["recorded"] = write_recorded_csv(out / f"{name}.recorded.csv", snapshot.recorded)
    snapshot.paths.update(paths)
    return paths


def snapshots(source: str | os.PathLike | StateVectors, at, *, layer: Sequence[int] = DEFAULT_LAYER_FL,
              radius_nm: float = DEFAULT_RADIUS_NM, center: Sequence[float] | None = None,
              horizon_min: float = DEFAULT_HORIZON_MIN, protected_radius_nm: float = 2.5,
              min_lead_min: float = MIN_LEAD_MIN) -> list[Snapshot]:
    """The snapshots of ``source`` at ``at`` (see :func:`import_adsb`), not written."""
    vectors = source if isinstance(source, StateVectors) else load_state_vectors(source)
    sector = _sector(vectors, layer, radius_nm, center, horizon_min, protected_radius_nm, min_lead_min)
    times = _times(at, vectors)
    recording = Recording(vectors, sector.plane)
    found, empty = [], []
    for t in times:
        try:
            found.append(take_snapshot(recording, t, sector))
        except ScenarioError as e:
            if len(times) == 1 or "outside the recording" in str(e):
                raise
            empty.append(f"{t:%Y-%m-%dT%H:%M:%SZ}")
    if not found:
        raise NoAircraftError(f"{vectors.source}: no aircraft at any of the {len(times)} times in {sector.describe()}")
    if empty:
        warnings.warn(f"{vectors.source}: no aircraft in {sector.describe()} at {len(empty)} of {len(times)} "
                      f"times, no scenario written for them: {', '.join(empty)}", ADSBWarning, stacklevel=2)
    return found


def _sector(vectors: StateVectors, layer, radius_nm, center, horizon_min, protected_radius_nm,
            min_lead_min) -> Sector:
    if center is None:
        center = default_center(vectors)
    if len(center) != 2 or len(layer) != 2:
        raise ConfigError(f"center must be (lat, lon) and layer (FL_LO, FL_HI), got {center!r}, {layer!r}")
    return Sector(SectorPlane(float(center[0]), float(center[1])), float(radius_nm), (int(layer[0]), int(layer[1])),
                  float(horizon_min), float(protected_radius_nm), min_lead_min=float(min_lead_min))


def window(source: str | os.PathLike | StateVectors, start, end, *, layer: Sequence[int] = DEFAULT_LAYER_FL,
           radius_nm: float = DEFAULT_RADIUS_NM, center: Sequence[float] | None = None,
           protected_radius_nm: float = 2.5, min_lead_min: float = MIN_LEAD_MIN, non_cooperative: float = 0.0,
           seed: int = 0, exit_gate_nm: float | None = EXIT_GATE_NM) -> Window:
    """The window of ``source`` from ``start`` to ``end`` (see :func:`import_adsb_window`), not written."""
    vectors = source if isinstance(source, StateVectors) else load_state_vectors(source)
    sector = _sector(vectors, layer, radius_nm, center, DEFAULT_HORIZON_MIN, protected_radius_nm, min_lead_min)
    t1, t2 = (_one_time(value, vectors, option) for value, option in ((start, "--from"), (end, "--to")))
    return take_window(Recording(vectors, sector.plane), t1, t2, sector, non_cooperative=non_cooperative, seed=seed,
                       exit_gate_nm=exit_gate_nm)


def import_adsb_window(source: str | os.PathLike, start, end, out: str | os.PathLike, *,
                       write_recorded: bool = True, **kwargs) -> Window:
    """Every flight of ``source`` in the layer and workspace between ``start`` and ``end`` (times as
    ``--at`` takes one, or pandas Timestamps) as one scenario with entries, written into ``out``
    (:mod:`nftorch.adsb.day`): each flight enters where and when it entered in level flight, its
    destination is where it left, its recording ended or the window closed. ``layer``,
    ``radius_nm``, ``center``, ``protected_radius_nm`` and ``min_lead_min`` as for :func:`import_adsb`
    (the lead is counted from each entry); ``non_cooperative`` the fraction of aircraft made
    ``cooperative: false``, chosen by ``seed``, each with its recorded track as its scenario ``track``
    (:func:`~nftorch.adsb.day.take_window`, :func:`~nftorch.adsb.day.scenario_track`); ``exit_gate_nm`` every
    aircraft's exit gate (default 5 nm, as the flows'; None or 0: none; its destination is an exit). Returns the
    written window (``.scenario``, ``.recorded``, ``.paths``); the aircraft left out are listed in an
    :class:`ADSBWarning`."""
    found = window(source, start, end, **kwargs)
    write_snapshot(found, out, recorded=write_recorded)
    return found


def import_adsb_window_by_level(source: str | os.PathLike, start, end, out: str | os.PathLike, *,
                                layer: Sequence[int] = DEFAULT_LAYER_FL, step_fl: int = LEVEL_STEP_FL,
                                write_recorded: bool = True, **kwargs) -> dict[int, Window]:
    """:func:`import_adsb_window` one flight level at a time into ``out/flL/`` (the levels as
    :func:`import_adsb_by_level` takes them; a level with no flight is skipped with a warning)."""
    return _by_level(source, layer, step_fl, lambda vectors, level: window(vectors, start, end, layer=(level, level),
                                                                       **kwargs),
                     out, write_recorded, kwargs, f"between {start!s:.40} and {end!s:.40}")


def _by_level(source, layer: Sequence[int], step_fl: int, take, out, write_recorded: bool, kwargs: dict,
              when: str) -> dict:
    """``take(vectors, level)`` (a snapshot, a list of them or a window) for every flight level of
    ``layer``, each written into ``out/flL/``; the levels share the workspace centre (``kwargs["center"]``,
    set to the recording's middle if absent); a level with no aircraft is skipped with an
    :class:`ADSBWarning`, none at all is a :class:`NoAircraftError` naming ``when``."""
    lo, hi = _levels(layer, step_fl)
    vectors = load_state_vectors(source)
    if kwargs.get("center") is None:
        kwargs["center"] = default_center(vectors)
    found: dict = {}
    for level in range(lo, hi + 1, step_fl):
        try:
            taken = take(vectors, level)
        except NoAircraftError as e:
            warnings.warn(f"FL{level:03d} skipped: {e}", ADSBWarning, stacklevel=3)
            continue
        for item in taken if isinstance(taken, list) else [taken]:
            write_snapshot(item, Path(out) / f"fl{level}", recorded=write_recorded)
        found[level] = taken
    if not found:
        raise NoAircraftError(f"{vectors.source}: no aircraft on any flight level of FL{lo:03d}-FL{hi:03d} {when}")
    return found


def _one_time(value, vectors: StateVectors, option: str):
    import pandas as pd

    if isinstance(value, str):
        if "/" in value or value.strip().lower().startswith("all"):
            raise ConfigError(f"{option} {value!r}: expected one time (ISO 8601, e.g. 2018-08-01T05:00)")
        return snapshot_times(value, vectors.span)[0]
    try:
        ts = pd.Timestamp(value)
    except (ValueError, TypeError):
        raise ConfigError(f"{option}: {value!r:.60} is not a time") from None
    return ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")


def _levels(layer: Sequence[int], step_fl: int) -> tuple[int, int]:
    lo, hi = (int(v) for v in layer)
    if not (step_fl > 0 and lo <= hi):
        raise ConfigError(f"layer must be (FL_LO, FL_HI) with FL_LO <= FL_HI and step_fl > 0, "
                          f"got {layer!r}, {step_fl!r}")
    return lo, hi


def _times(at, vectors: StateVectors) -> list:
    import pandas as pd

    if isinstance(at, str):
        return snapshot_times(at, vectors.span)
    items = list(at) if isinstance(at, (list, tuple)) else [at]
    out = []
    for item in items:
        if isinstance(item, str):
            out.extend(snapshot_times(item, vectors.span))
            continue
        try:
            ts = pd.Timestamp(item)
        except (ValueError, TypeError):
            raise ConfigError(f"at: {item!r:.60} is not a time") from None
        out.append(ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC"))
    return out


def import_adsb(source: str | os.PathLike, at, out: str | os.PathLike, *,
                layer: Sequence[int] = DEFAULT_LAYER_FL, radius_nm: float = DEFAULT_RADIUS_NM,
                center: Sequence[float] | None = None, horizon_min: float = DEFAULT_HORIZON_MIN,
                protected_radius_nm: float = 2.5, min_lead_min: float = MIN_LEAD_MIN,
                write_recorded: bool = True) -> list[Snapshot]:
    """Turn the recorded state vectors of ``source`` into scenarios written into ``out``.

    ``source``: a CSV/Parquet file, a file ``traffic`` reads or a ``traffic`` sample name
    (:mod:`nftorch.adsb.read`); ``at``: a time, ``START/END/STEP``, ``all`` (:mod:`nftorch.adsb.times`),
    or a list of times; ``layer``: flight levels ``(FL_LO, FL_HI)``; ``radius_nm``: workspace radius
    around ``center`` ``(lat, lon)`` (default the middle of the recording); ``horizon_min``: how far
    ahead the destination is taken; ``min_lead_min``: one of each pair whose recorded positions come
    within the protected distance this soon is left out (:mod:`nftorch.adsb.snapshot`);
    ``write_recorded=False`` writes no ``NAME.recorded.csv``. Returns the written snapshots
    (``.scenario``, ``.recorded``, ``.paths``). Bad input is a ScenarioError or ConfigError naming the
    file, row or flight; aircraft left out are listed in an :class:`ADSBWarning`; times of a range
    with no aircraft are skipped with one.
    """
    found = snapshots(source, at, layer=layer, radius_nm=radius_nm, center=center, horizon_min=horizon_min,
                      protected_radius_nm=protected_radius_nm, min_lead_min=min_lead_min)
    for snap in found:
        write_snapshot(snap, out, recorded=write_recorded)
    return found


def import_adsb_by_level(source: str | os.PathLike, at, out: str | os.PathLike, *,
                         layer: Sequence[int] = DEFAULT_LAYER_FL, step_fl: int = LEVEL_STEP_FL,
                         write_recorded: bool = True, **kwargs) -> dict[int, list[Snapshot]]:
    """:func:`import_adsb` one flight level at a time: every level ``L`` of ``layer`` (``FL_LO``,
    ``FL_LO + step_fl``, ..., up to ``FL_HI``), each aircraft within 200 ft of it, into ``out/flL/``.

    Aircraft on different levels are vertically separated in the air; the planar model cannot see
    that, so a whole layer imported flat (:func:`import_adsb`) counts their crossings as conflicts.
    Levels share the workspace centre (given, or the middle of the recording). Aircraft more than
    200 ft off every level are in no snapshot. A level with no aircraft at any time is skipped with
    an :class:`ADSBWarning`; ``write_recorded`` and ``kwargs`` as for :func:`import_adsb`. Returns the snapshots by level.
    """
    return _by_level(source, layer, step_fl, lambda vectors, level: snapshots(vectors, at, layer=(level, level),
                                                                          **kwargs),
                     out, write_recorded, kwargs, f"at {at!r:.80}")
