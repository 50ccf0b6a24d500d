"""Reading a run directory back (:func:`nftorch.io.write_run` writes one): its result, scenario and tracks."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, ScenarioError
from .io import RUN_FILES, PathLike, read_trajectory_csv
from .scenario import Scenario


def read_run_dir(run_dir: PathLike) -> tuple[dict[str, Any], Scenario, dict[str, np.ndarray]]:
    """``(result dict, Scenario, tracks)`` of a run directory (tracks as
    :func:`~nftorch.io.read_trajectory_csv` returns them); ConfigError naming a missing or malformed file."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir}: no such run directory")
    csv_path, json_path = run_dir / RUN_FILES["trajectory"], run_dir / RUN_FILES["result"]
    for path in (json_path, csv_path):
        if not path.is_file():
            raise ConfigError(f"{path}: missing (not a run directory written by 'nftorch run' or 'simulate')")
    try:
        result = json.loads(json_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{json_path}: not valid JSON ({e})") from None
    if not isinstance(result, dict) or "scenario" not in result:
        raise ConfigError(f"{json_path}: not a run result (no \"scenario\" object)")
    try:
        scenario = Scenario.from_dict(result["scenario"])
    except ScenarioError as e:
        raise ConfigError(f"{json_path}: bad scenario: {e}") from None
    try:
        tracks = read_trajectory_csv(csv_path)
    except (UnicodeDecodeError, csv.Error) as e:
        raise ConfigError(f"{csv_path}: not a trajectory CSV ({e})") from None
    if not tracks:
        raise ConfigError(f"{csv_path}: no trajectory rows")
    return result, scenario, tracks
