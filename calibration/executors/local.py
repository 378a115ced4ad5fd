"""The executors of this machine: every task in this process, or on a pool of spawned processes."""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from calibration.errors import CalibrationError
from calibration.executors.base import Setup, Task

POOL_RESTARTS = 3  # a process pool that breaks this often more is a bug, not a lost worker

_STATE: dict[str, Any] = {}  # this worker process's context, installed once by `_install`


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
