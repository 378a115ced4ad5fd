"""One way to map a pure task over keys: in this process, on a local process pool, or on a Dask cluster.

A job is `setup(context)` (once per worker process) and `task(context, key) -> result`, both module-level
functions. Every backend calls the same functions on the same keys, and `Executor.map` returns the results
in key order, whatever order they finished in, so sums over them are identical on every backend.
A lost worker costs only its unfinished keys: the process pool is rebuilt and they are resubmitted;
Dask's scheduler recomputes them on the remaining or restarted workers (tasks also get `retries`).
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from calibration.errors import CalibrationError

Setup = Callable[[Any], None]
Task = Callable[[Any, Any], Any]
Done = Callable[[Any, Any], None]  # (key, result), called in completion order
POOL_RESTARTS = 3  # a process pool that breaks this often more is a bug, not a lost worker

_STATE: dict[str, Any] = {}  # this worker process's context, installed once by `_install`


class Executor(Protocol):
    """Runs `task` over `keys`; yields (index, result) as they finish."""

    description: str

    def unordered(self, setup: Setup, task: Task, context: Any, keys: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """(index into keys, result) in completion order."""
        ...

    def close(self) -> None:
        """Release workers, clusters and connections."""
        ...


def run_map(executor: Executor, setup: Setup, task: Task, context: Any, keys: Sequence[Any],
            done: Done | None = None) -> list[Any]:
    """The results of `task(context, key)` for every key, in key order; `done(key, result)` as each finishes."""
    results: dict[int, Any] = {}
    for index, result in executor.unordered(setup, task, context, keys):
        if index in results:
            continue  # a recomputed duplicate: the first one counts
        results[index] = result
        if done is not None:
            done(keys[index], result)
    return [results[i] for i in range(len(keys))]


class SerialExecutor:
    """Every task in this process, in key order."""

    description = "jobs 1"

    def unordered(self, setup: Setup, task: Task, context: Any, keys: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        setup(context)
        for index, key in enumerate(keys):
            yield index, task(context, key)

    def close(self) -> None:
        pass


def _install(setup: Setup, context: Any) -> None:
    _STATE["context"] = context
    setup(context)


def _call(task: Task, key: Any) -> Any:
    return task(_STATE["context"], key)


class ProcessExecutor:
    """A local pool of `jobs` spawned processes; a pool broken by a dead worker is rebuilt for what is left."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs
        self.description = f"jobs {jobs}"

    def unordered(self, setup: Setup, task: Task, context: Any, keys: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        pending = set(range(len(keys)))
        for _ in range(POOL_RESTARTS + 1):
            # spawn, not fork: numpy's BLAS uses GNU OpenMP, which aborts a forked child
            with ProcessPoolExecutor(max_workers=self.jobs, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_install, initargs=(setup, context)) as pool:
                futures = {pool.submit(_call, task, keys[i]): i for i in sorted(pending)}
                try:
                    while futures:
                        finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                        for future in finished:
                            index = futures.pop(future)
                            result = future.result()
                            pending.discard(index)
                            yield index, result
                except BrokenProcessPool:
                    continue  # a worker died: resubmit the keys it and the others had not finished
            return
        raise CalibrationError(f"the process pool broke {POOL_RESTARTS + 1} times. Fix: check the workers' memory "
                               "and logs, or run with --jobs 1")

    def close(self) -> None:
        pass  # each map owns its pool


def _no_setup(context: Any) -> None:
    pass


def _echo(context: Any, key: Any) -> Any:
    return key


def overhead_per_task(executor: Executor, tasks: int = 200) -> float:
    """The backend's own cost per task (s): `tasks` empty tasks mapped, start-up of the map included."""
    start = time.perf_counter()
    run_map(executor, _no_setup, _echo, None, list(range(tasks)))
    return (time.perf_counter() - start) / tasks


def make_executor(jobs: int = 1, dask: str | None = None) -> Executor:
    """The executor for --jobs N or --dask ADDRESS|local (local: a LocalCluster of `jobs` workers, default 2)."""
    if dask is not None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise CalibrationError("--dask needs Dask, which is not installed. "
                                   'Fix: pip install "stewart-hil[dask]" (or pip install ".[dask]" in the '
                                   "source tree), or use --jobs N") from None
        from calibration.executors.dask_cluster import DaskExecutor

        return DaskExecutor(dask, workers=jobs if jobs > 1 else 2)
    if jobs < 1:
        raise CalibrationError(f"--jobs must be at least 1, got {jobs}")
    return SerialExecutor() if jobs == 1 else ProcessExecutor(jobs)
