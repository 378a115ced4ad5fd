"""`make_executor`: the executor for --jobs N or --dask ADDRESS|local. The Dask backend is imported only here,
and only when asked for, so calibration works without the `dask` extra."""

from __future__ import annotations

from calibration.errors import CalibrationError
from calibration.executors.base import Executor
from calibration.executors.local import ProcessExecutor, SerialExecutor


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
