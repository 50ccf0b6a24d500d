"""Running a campaign: the encounters of a SPEC through an engine into a campaign directory.

:func:`run_campaign` parses the SPEC, opens (or resumes) the directory's store, runs every
encounter without a row on the engine, appends each row as it arrives, writes the trajectories of
encounters with a loss of separation or a non-arrival (all with ``keep_trajectories``), and at the
end writes the report. :func:`rerun_encounter` runs one encounter of a campaign again in this
process, from its row and ``campaign.json``, to inspect it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..errors import ConfigError
from .config import CampaignConfig, planner_from_dict, planner_to_dict
from .engine import make_engine
from .outcome import VOLATILE_FIELDS
from .spec import Encounter, encounters_digest, parse_spec
from .store import ResultStore, read_config, read_rows
from .worker import Artifact, Task, run_encounter


@dataclass
class CampaignSummary:
    """What a call of :func:`run_campaign` did, and the state of the directory after it."""

    out_dir: Path
    encounters: int
    skipped: int  # already in results.jsonl when this session started
    ran: int  # rows written by this session
    failed: int  # rows with an error, whole campaign
    los: int  # encounters with a loss of separation, whole campaign
    not_arrived: int  # encounters where some aircraft did not arrive, whole campaign
    wall_time_s: float  # this session
    engine: str
    workers: int
    report: dict[str, Any] | None = field(default=None, repr=False)
    complete: bool = True  # every encounter has a row (False after a --stop-after)


def _planner_dict(planner) -> dict[str, Any]:
    from ..planner import MPCConfig

    if planner is None:
        return planner_to_dict(MPCConfig())
    if isinstance(planner, MPCConfig):
        return planner_to_dict(planner)
    if isinstance(planner, Mapping):
        return planner_to_dict(planner_from_dict(planner))
    raise ConfigError(f"planner must be an MPCConfig or a dict of its fields, got {type(planner).__name__}")


def write_artifact(store: ResultStore, encounter_id: str, artifact: Artifact) -> str:
    """Write ``artifact`` as a run directory (no plots) under ``DIR/trajectories``; its path relative to DIR."""
    from ..io import write_run

    out = store.trajectory_dir(encounter_id)
    write_run(out, artifact.summary, artifact.trajectory, artifact.scenario, goals_nm=artifact.goals_nm, plots=False)
    return out.relative_to(store.dir).as_posix()


def run_campaign(
    encounters: str,
    out: str | os.PathLike,
    *,
    planner: Any = None,
    seed: int = 0,
    faults: Sequence[str] = (),
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    keep_trajectories: bool = False,
    progress: bool = True,
    report: bool = True,
    stop_after_min: float | None = None,
) -> CampaignSummary:
    """Run (or resume) the campaign of ``encounters`` (a SPEC, see :mod:`nftorch.campaign.spec`) into ``out``.

    Args:
        planner: an :class:`~nftorch.MPCConfig`, a dict of its fields, or None for the default;
            its ``seed`` is ignored (each encounter's planner seed derives from ``seed`` and its id).
        seed: the campaign seed.
        faults: ``--fault`` specs (:mod:`nftorch.faults`) applied to every encounter.
        workers, engine, ray_address: where the encounters run (:mod:`nftorch.campaign.engine`);
            not part of the campaign's identity, so a campaign can resume on another engine.
        keep_trajectories: write every encounter's trajectory, not only those with a loss of
            separation or a non-arrival.
        report: write ``report.md``, ``report.json`` and the figures at the end.
        stop_after_min: None, or start no encounter after this many minutes of wall time: the ones
            in flight finish and are written, the report covers the rows so far, and the same call
            later goes on (a campaign run in time slots). ``CampaignSummary.complete`` says whether
            every encounter has a row.

    A directory made with a different SPEC, seed, planner or faults is refused (ConfigError).
    """
    from ..faults import parse_fault

    if stop_after_min is not None and (isinstance(stop_after_min, bool) or not isinstance(stop_after_min, (int, float))
                                       or not stop_after_min >= 0):
        raise ConfigError(f"stop_after_min must be None or a number >= 0, got {stop_after_min!r}")
    faults = tuple(faults)
    for spec in faults:
        parse_fault(spec)  # malformed specs fail before any work
    encounter_list = parse_spec(encounters, seed)
    planner_json = _planner_dict(planner)
    config = CampaignConfig(spec=encounters, seed=seed, planner=planner_json, faults=faults,
                            encounter_count=len(encounter_list), digest=encounters_digest(encounter_list))
    task = Task(planner=planner_json, faults=faults, keep_trajectories=keep_trajectories)
    started = time.perf_counter()
    deadline = None if stop_after_min is None else _now() + 60.0 * stop_after_min

    def stop() -> bool:
        return deadline is not None and _now() >= deadline

    with ResultStore(out, config) as store:
        todo = [e for e in encounter_list if e.id not in store]
        skipped = len(encounter_list) - len(todo)
        ran = 0
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(encounter_list), initial=skipped, desc="campaign", unit="enc")
        counts = _counts(store.rows.values())
        if bar is not None:
            bar.set_postfix(counts)
        if todo:
            runner = make_engine(engine, workers, ray_address)
            store.start_session(engine=engine, workers=workers, pid=os.getpid())
            try:
                for enc, row, artifact in runner.run(todo, task, stop):
                    if artifact is not None:
                        row["trajectory"] = write_artifact(store, enc.id, artifact)
                    if store.append(row):
                        ran += 1
                        for key, hit in _flags(row).items():
                            counts[key] += hit
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(counts)
            except BaseException:  # Ctrl-C or a write error: do not wait for the encounters in flight
                runner.close(wait=False)
                raise
            finally:
                if bar is not None:
                    bar.close()
            runner.close()
        elif bar is not None:
            bar.close()
        out_dir = store.dir
        complete = all(e.id in store for e in encounter_list)
    doc = None
    if report:
        from .report import write_report

        doc = write_report(out_dir)
    return CampaignSummary(out_dir=out_dir, encounters=len(encounter_list), skipped=skipped, ran=ran,
                           failed=counts["failed"], los=counts["LoS"], not_arrived=counts["not_arrived"],
                           wall_time_s=time.perf_counter() - started, engine=engine, workers=workers, report=doc,
                           complete=complete)


#: the clock of ``stop_after_min`` (a test replaces it)
_now = time.monotonic


def _flags(row: Mapping[str, Any]) -> dict[str, int]:
    failed = row.get("error") is not None
    return {"failed": int(failed), "LoS": int(bool(row.get("los_pairs"))),
            "not_arrived": int(not failed and row.get("all_arrived") is False)}


def _counts(rows) -> dict[str, int]:
    counts = {"failed": 0, "LoS": 0, "not_arrived": 0}
    for row in rows:
        for key, hit in _flags(row).items():
            counts[key] += hit
    return counts


def rerun_encounter(directory: str | os.PathLike, encounter_id: str, *,
                    encounters: str | None = None) -> tuple[dict[str, Any], dict[str, Any] | None, Artifact | None]:
    """Run encounter ``encounter_id`` of the campaign in ``directory`` again, in this process.

    Returns ``(new row, stored row or None, artifact)``. The encounter is found in the stored
    rows, else in ``encounters`` (the SPEC, if given). Writes nothing.
    """
    directory = Path(directory)
    config = read_config(directory)
    if config is None:
        raise ConfigError(f"{directory}: no campaign.json (not a campaign directory)")
    stored = read_rows(directory).get(encounter_id)
    if stored is not None:
        enc = Encounter(stored["id"], stored["source"], stored["seed"])
    else:
        if encounters is None:
            raise ConfigError(f"{directory}: no row for {encounter_id!r} in results.jsonl; "
                              f"give --encounters SPEC to find it in the encounter set")
        match = [e for e in parse_spec(encounters, config.seed) if e.id == encounter_id]
        if not match:
            raise ConfigError(f"encounter {encounter_id!r} is not in --encounters {encounters!r}")
        enc = match[0]
    task = Task(planner=config.planner, faults=config.faults, keep_trajectories=True)
    row, artifact = run_encounter(enc, task)
    return row, stored, artifact


def row_differences(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    """Fields (other than timings, bookkeeping and ``trajectory``) on which two rows differ."""
    skip = set(VOLATILE_FIELDS) | {"trajectory"}
    return sorted(k for k in set(a) | set(b) if k not in skip and a.get(k) != b.get(k))
