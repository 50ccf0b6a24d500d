"""The append-only store of a campaign directory: ``results.jsonl``, ``campaign.json``, ``sessions.jsonl``.

Lossless under any kill (SIGKILL included):

* only the campaign's parent process writes, and it holds an exclusive ``flock`` on ``DIR/.lock``
  while it does (the kernel drops it when the process dies), so two campaigns never write one
  directory;
* a row is one line, written with one ``os.write`` of the whole line on an ``O_APPEND``
  descriptor, then ``fsync``: a kill leaves either the full line or, at worst, a partial last
  line without its newline;
* on opening, a trailing partial line is truncated away (its encounter is run again), complete
  lines are parsed and keyed by encounter ``id``; a row is appended only for an encounter not in
  the store, so no row is ever duplicated.

``sessions.jsonl`` gets one line per start (time, engine, workers); the report's wall time is the
sum over sessions of the time from its start to its last row (rows carry ``session`` and
``finished_utc``).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Iterator

from ..errors import ConfigError
from .config import CampaignConfig

RESULTS, CONFIG, SESSIONS, LOCK = "results.jsonl", "campaign.json", "sessions.jsonl", ".lock"
TRAJECTORIES = "trajectories"


def _append_line(fd: int, record: dict[str, Any]) -> None:
    data = (json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n").encode("utf-8")
    view = memoryview(data)
    while view:  # one write for a regular file; the loop only finishes a short write
        view = view[os.write(fd, view):]
    os.fsync(fd)


def _split_lines(path: Path) -> tuple[list[bytes], int]:
    """Complete lines of ``path`` and the byte length they take (a partial last line excluded)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return [], 0
    end = data.rfind(b"\n") + 1
    return data[:end].splitlines(), end


def read_rows(directory: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """``{id: row}`` of the complete lines of ``DIR/results.jsonl`` (read only; a partial last line ignored)."""
    path = Path(directory) / RESULTS
    rows: dict[str, dict[str, Any]] = {}
    lines, _ = _split_lines(path)
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ConfigError(f"{path}:{number}: not a JSON row ({e}); the file was changed by hand?") from None
        if not isinstance(row, dict) or not isinstance(row.get("id"), str):
            raise ConfigError(f"{path}:{number}: a row must be a JSON object with a string 'id'")
        rows.setdefault(row["id"], row)  # the first row of an id wins
    return rows


def read_config(directory: str | os.PathLike) -> CampaignConfig | None:
    """The ``campaign.json`` of ``directory``, or None if there is none."""
    path = Path(directory) / CONFIG
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: not a readable campaign config ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: not a campaign config (not a JSON object)")
    return CampaignConfig.from_dict(data, str(path))


def read_sessions(directory: str | os.PathLike) -> list[dict[str, Any]]:
    """The session records of ``directory`` (complete lines only)."""
    lines, _ = _split_lines(Path(directory) / SESSIONS)
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except (UnicodeDecodeError, json.JSONDecodeError):
            continue
    return out


class ResultStore:
    """The writing side of a campaign directory (see the module docstring); use as a context manager."""

    def __init__(self, directory: str | os.PathLike, config: CampaignConfig):
        self.dir = Path(directory)
        if self.dir.exists() and not self.dir.is_dir():
            raise ConfigError(f"--out {self.dir}: exists and is not a directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.config = config
        self._lock_fd = os.open(self.dir / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            raise ConfigError(f"{self.dir}: another campaign is writing to this directory (it holds {LOCK})") from None
        try:
            self._check_config()
            self.truncated_bytes = self._truncate_partial()
            self.rows = read_rows(self.dir)
            self._fd = os.open(self.dir / RESULTS, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except BaseException:
            os.close(self._lock_fd)
            raise
        self.session = len(read_sessions(self.dir))

    def _check_config(self) -> None:
        from ..io import write_result_json

        old = read_config(self.dir)
        if old is None:
            if (self.dir / RESULTS).exists():
                raise ConfigError(f"{self.dir}: has {RESULTS} but no {CONFIG}; not a campaign directory to resume")
            write_result_json(self.dir / CONFIG, self.config.to_dict())
            return
        diff = old.differences(self.config)
        if diff:
            raise ConfigError(f"{self.dir}: made by a different campaign (differs in {', '.join(diff)}); "
                              f"use a new --out directory, or the same options to resume")

    def _truncate_partial(self) -> int:
        path = self.dir / RESULTS
        if not path.exists():
            return 0
        _, end = _split_lines(path)
        extra = path.stat().st_size - end
        if extra:
            with open(path, "r+b") as f:
                f.truncate(end)
                f.flush()
                os.fsync(f.fileno())
        return extra

    def start_session(self, **info: Any) -> None:
        fd = os.open(self.dir / SESSIONS, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            _, end = _split_lines(self.dir / SESSIONS)
            if os.fstat(fd).st_size != end:  # a partial line from a killed start
                os.ftruncate(fd, end)
            _append_line(fd, {"session": self.session, "started_utc": time.time(), **info})
        finally:
            os.close(fd)

    def __contains__(self, encounter_id: str) -> bool:
        return encounter_id in self.rows

    def append(self, row: dict[str, Any]) -> bool:
        """Append ``row`` (stamped with the session and time) unless its id is stored; True if written."""
        if row["id"] in self.rows:
            return False
        row = {**row, "session": self.session, "finished_utc": time.time()}
        _append_line(self._fd, row)
        self.rows[row["id"]] = row
        return True

    def trajectory_dir(self, encounter_id: str) -> Path:
        """``DIR/trajectories/<id>``, the id made a safe file name (plus a hash of it if that changed it)."""
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in encounter_id).lstrip(".") or "_"
        if safe != encounter_id:
            safe += "-" + hashlib.sha256(encounter_id.encode("utf-8")).hexdigest()[:8]
        return self.dir / TRAJECTORIES / safe

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self.rows.values())

    def close(self) -> None:
        for fd in (getattr(self, "_fd", None), getattr(self, "_lock_fd", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._fd = self._lock_fd = None

    def __enter__(self) -> "ResultStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
