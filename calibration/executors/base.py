"""One way to map a pure task over keys: in this process, on a local process pool, or on a Dask cluster.

A job is `setup(context)` (once per worker process) and `task(context, key) -> result`, both module-level
functions. Every backend calls the same functions on the same keys, and `Executor.map` returns the results
in key order, whatever order they finished in, so sums over them are identical on every backend.
A lost worker costs only its unfinished keys: the process pool is rebuilt and they are resubmitted;
Dask's scheduler recomputes them on the remaining or restarted workers (tasks also get `retries`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

Setup = Callable[[Any], None]
Task = Callable[[Any, Any], Any]
Done = Callable[[Any, Any], None]  # (key, result), called in completion order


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


def _no_setup(context: Any) -> None:
    pass


def _echo(context: Any, key: Any) -> Any:
    return key


def overhead_per_task(executor: Executor, tasks: int = 200) -> float:
    """The backend's own cost per task (s): `tasks` empty tasks mapped, start-up of the map included."""
    start = time.perf_counter()
    run_map(executor, _no_setup, _echo, None, list(range(tasks)))
    return (time.perf_counter() - start) / tasks
