"""The Dask backend of `calibration.executors.local`: a LocalCluster ("local") or a scheduler address.

Imported only when --dask is given, so calibration works without the `dask` extra. The context reaches each
worker once, through a worker plugin: the scheduler hands it to every worker that joins, a restarted one too.
Each task names its key; a worker lost mid-task has its tasks recomputed by the scheduler elsewhere.
"""

from __future__ import annotations

import hashlib
import pickle
from collections.abc import Iterator, Sequence
from typing import Any

from distributed import Client, LocalCluster, WorkerPlugin, as_completed

from calibration.executors.base import Setup, Task

RETRIES = 3  # per task, for a task that raised on a worker (a lost worker is the scheduler's to recompute)
_CONTEXTS: dict[str, Any] = {}  # token -> context, on each worker


class ContextPlugin(WorkerPlugin):
    """Installs a job's context on a worker (and runs its setup) when the worker starts or joins."""

    def __init__(self, token: str, setup: Setup, context: Any) -> None:
        self.token, self.setup_function, self.context = token, setup, context

    def setup(self, worker: Any) -> None:
        self.setup_function(self.context)
        _CONTEXTS[self.token] = self.context


def _dask_call(task: Task, token: str, key: Any) -> Any:
    if token not in _CONTEXTS:
        raise RuntimeError(f"context {token} not installed on this worker yet")  # retried
    return task(_CONTEXTS[token], key)


class DaskExecutor:
    """Tasks on a Dask cluster: `address` is "local" (a LocalCluster of `workers` processes) or tcp://host:port."""

    def __init__(self, address: str, workers: int = 2) -> None:
        self.cluster: LocalCluster | None = None
        if address == "local":
            self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                        dashboard_address=None)
            self.client = Client(self.cluster)
            self.description = f"dask local ({workers} workers)"
        else:
            self.client = Client(address)
            self.description = f"dask {address}"

    def unordered(self, setup: Setup, task: Task, context: Any, keys: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        token = hashlib.sha256(pickle.dumps((task, context))).hexdigest()[:16]
        name = f"stewart-context-{token}"
        self.client.register_plugin(ContextPlugin(token, setup, context), name=name)
        try:
            futures = {self.client.submit(_dask_call, task, token, key, key=f"stewart-{token}-{i}", retries=RETRIES,
                                          pure=False): i for i, key in enumerate(keys)}
            for future in as_completed(list(futures)):
                yield futures[future], future.result()
                future.release()
        finally:
            self.client.unregister_worker_plugin(name)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
