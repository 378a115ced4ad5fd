"""Map a pure task over keys: in this process, on a local process pool, or on a Dask cluster.

`base` holds the executor protocol and `run_map`; `local` the serial and process-pool executors;
`dask_cluster` the Dask one, which only `make_executor` imports, and only for --dask.
"""

from calibration.executors.base import Done, Executor, Setup, Task, overhead_per_task, run_map
from calibration.executors.factory import make_executor
from calibration.executors.local import ProcessExecutor, SerialExecutor

__all__ = [
    "Done", "Executor", "ProcessExecutor", "SerialExecutor", "Setup", "Task", "make_executor",
    "overhead_per_task", "run_map",
]
