"""The child-process side of a campaign: run one encounter, return its row (and its trajectory if kept).

:func:`run_encounter` is what every engine calls (a local worker process, a Ray task, a rerun in
the calling process), with the same arguments, so an encounter gives the same row everywhere. It
never raises for a failing encounter: the error becomes the row's ``error``. It writes no file;
the parent writes the row and, when returned, the trajectory.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

from .outcome import empty_row, needs_trajectory, result_row
from .spec import Encounter


@dataclass(frozen=True)
class Task:
    """Everything a worker needs besides the encounter: the planner JSON, fault specs, what to keep."""

    planner: dict[str, Any]
    faults: tuple[str, ...] = ()
    keep_trajectories: bool = False


@dataclass
class Artifact:
    """A run to write as a run directory (``nftorch.io.write_run``): summary dict, trajectory, scenario."""

    summary: dict[str, Any]
    trajectory: Any
    scenario: Any
    goals_nm: Any = None


def init_worker() -> None:
    """Process initializer: one torch thread (the rollouts' tensors are small; docs/performance.md)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split()) or type(exc).__name__}"


def _artifact(result) -> Artifact:
    summary = result.to_dict()
    traj = result.trajectory
    summary.setdefault("minutes", round((traj.states.shape[2] - 1) * traj.dt, 9))
    return Artifact(summary, traj, result.scenario, result.applied_goals_nm[..., :2])


def run_encounter(encounter: Encounter, task: Task) -> tuple[dict[str, Any], Artifact | None]:
    """Build, plan and fly ``encounter`` with ``task``'s planner (seeded with ``encounter.seed``)."""
    import torch

    from ..errors import NumericalError
    from ..faults import check_faults, parse_fault
    from ..planner import MPCPlanner
    from ..scenario import resolve_scenario
    from .config import planner_from_dict

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    started = time.perf_counter()
    row = empty_row(encounter)
    try:
        scenario = resolve_scenario(encounter.source)
        row.update(scenario=scenario.name, n_aircraft=scenario.n_aircraft)
        faults = tuple(parse_fault(spec) for spec in task.faults)
        check_faults(faults, scenario.ids)
        planner = MPCPlanner(planner_from_dict(task.planner, seed=encounter.seed))
        result = planner.run(scenario, progress=False, faults=faults, fault_seed=encounter.seed)
    except NumericalError as exc:
        row.update(error=_error_text(exc), wall_time_s=time.perf_counter() - started)
        partial = getattr(exc, "partial", None)
        return row, (_artifact(partial) if partial is not None else None)
    except Exception as exc:  # a failing encounter records its error; the campaign goes on
        row.update(error=_error_text(exc), wall_time_s=time.perf_counter() - started)
        return row, None
    row = result_row(encounter, result, time.perf_counter() - started)
    keep = task.keep_trajectories or needs_trajectory(row)
    return row, (_artifact(result) if keep else None)
