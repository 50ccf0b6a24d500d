"""Engines that run encounters in parallel and hand back results as they finish.

* :class:`LocalEngine` (``--engine local``, the default): a ``concurrent.futures``
  ``ProcessPoolExecutor`` of ``workers`` spawned processes (no state shared with the parent), one
  torch thread each. If a worker process dies (killed, out of memory), the pool is rebuilt and
  the encounters that were in flight are submitted again; one that was in flight at
  ``MAX_ATTEMPTS`` such deaths gets an error row.
* :class:`RayEngine` (``--engine ray``): one Ray task per encounter (``num_cpus=1``) on a local
  ``ray.init(num_cpus=workers)`` or the cluster at ``address``. Ray is an optional extra
  (``pip install -e ".[ray]"``). With a cluster, the nodes need nftorch installed and, for
  scenario files, the same paths.

Both call :func:`~nftorch.campaign.worker.run_encounter` and keep at most ``2 x workers``
encounters submitted, so a killed campaign loses at most those. :meth:`run` yields
``(encounter, row, artifact)`` in completion order; once its ``stop()`` returns True it submits no
more encounters and yields the ones in flight as they finish (the campaign's ``--stop-after``).
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Iterator, Protocol

from ..errors import ConfigError
from .outcome import empty_row
from .spec import Encounter
from .worker import Task, init_worker, run_encounter

ENGINES = ("local", "ray")
MAX_ATTEMPTS = 3

Outcome = tuple  # (Encounter, row dict, Artifact | None)


def _never() -> bool:
    return False


class Engine(Protocol):
    name: str
    workers: int

    def run(self, encounters: Iterable[Encounter], task: Task,
            stop: Callable[[], bool] = _never) -> Iterator[Outcome]: ...

    def close(self, wait: bool = True) -> None: ...


def _died_row(encounter: Encounter, why: str) -> dict:
    row = empty_row(encounter)
    row["error"] = why
    return row


class LocalEngine:
    """A pool of ``workers`` spawned processes (see the module docstring)."""

    name = "local"

    def __init__(self, workers: int = 1):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ConfigError(f"workers must be a positive integer, got {workers!r}")
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=init_worker)

    def run(self, encounters: Iterable[Encounter], task: Task,
            stop: Callable[[], bool] = _never) -> Iterator[Outcome]:
        queue = list(encounters)[::-1]  # pop() takes the next in SPEC order
        attempts: dict[str, int] = {}
        pending: dict = {}
        self._pool = self._new_pool()
        while (queue and not stop()) or pending:
            while queue and len(pending) < 2 * self.workers and not stop():
                enc = queue.pop()
                pending[self._pool.submit(run_encounter, enc, task)] = enc
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                enc = pending.pop(fut)
                try:
                    row, artifact = fut.result()
                except BrokenProcessPool:
                    broken = True
                    pending[fut] = enc  # handled with the other in-flight ones below
                    continue
                yield enc, row, artifact
            if broken:
                self._pool.shutdown(wait=False, cancel_futures=True)
                for fut, enc in list(pending.items()):
                    attempts[enc.id] = attempts.get(enc.id, 0) + 1
                    if attempts[enc.id] >= MAX_ATTEMPTS:
                        yield enc, _died_row(enc, f"WorkerDied: the worker process died {MAX_ATTEMPTS} times "
                                                  f"while this encounter was running"), None
                    else:
                        queue.append(enc)
                pending.clear()
                self._pool = self._new_pool()
        self.close()

    def close(self, wait: bool = True) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool = None


def _ray_task(encounter: Encounter, task: Task):
    init_worker()
    return run_encounter(encounter, task)


class RayEngine:
    """Ray tasks on a local ``ray.init`` or a cluster (see the module docstring)."""

    name = "ray"

    def __init__(self, workers: int = 1, address: str | None = None):
        try:
            import ray
        except ImportError:
            raise ConfigError('--engine ray needs Ray: install the extra with pip install -e ".[ray]" '
                              '(or pip install "nftorch[ray]")') from None
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ConfigError(f"workers must be a positive integer, got {workers!r}")
        self.ray, self.workers, self.address = ray, workers, address
        self._started = False
        if not ray.is_initialized():
            kwargs = dict(include_dashboard=False, log_to_driver=False)
            if address:
                ray.init(address=address, **kwargs)
            else:  # the local raylet and its workers inherit this environment (a runtime_env costs ~10 s)
                saved = os.environ.get("OMP_NUM_THREADS")
                os.environ["OMP_NUM_THREADS"] = "1"
                try:
                    ray.init(num_cpus=workers, **kwargs)
                finally:
                    if saved is None:
                        os.environ.pop("OMP_NUM_THREADS", None)
                    else:
                        os.environ["OMP_NUM_THREADS"] = saved
            self._started = True
        self._remote = ray.remote(num_cpus=1, max_retries=MAX_ATTEMPTS - 1)(_ray_task)

    def run(self, encounters: Iterable[Encounter], task: Task,
            stop: Callable[[], bool] = _never) -> Iterator[Outcome]:
        ray = self.ray
        queue = list(encounters)[::-1]
        task_ref = ray.put(task)
        pending: dict = {}
        while (queue and not stop()) or pending:
            while queue and len(pending) < 2 * self.workers and not stop():
                enc = queue.pop()
                pending[self._remote.remote(enc, task_ref)] = enc
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                enc = pending.pop(ref)
                try:
                    row, artifact = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died MAX_ATTEMPTS times, or Ray failed
                    yield enc, _died_row(enc, f"{type(exc).__name__}: {' '.join(str(exc).split())[:500]}"), None
                    continue
                yield enc, row, artifact

    def close(self, wait: bool = True) -> None:
        if self._started and self.ray.is_initialized():
            self.ray.shutdown()
        self._started = False


def make_engine(name: str, workers: int = 1, address: str | None = None) -> Engine:
    """The engine called ``name`` (``local`` or ``ray``); ConfigError otherwise."""
    if name == "local":
        if address:
            raise ConfigError("--ray-address is only for --engine ray")
        return LocalEngine(workers)
    if name == "ray":
        return RayEngine(workers, address)
    raise ConfigError(f"--engine {name!r}: must be one of {', '.join(ENGINES)}")
