"""Every backend gives the same tables: --jobs 1, a Dask LocalCluster, one that loses a worker mid-study;
a process pool resubmits a dead worker's keys; without Dask, --dask is one line naming the extra."""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from calibration.errors import CalibrationError
from calibration.executors import ProcessExecutor, make_executor, run_map
from calibration.study.runner import StudyResult, run_study
from calibration.study.study_file import table_csv
from hil.cli import main
from kinematics import Geometry, default_geometry_path, load_geometry

pytestmark = pytest.mark.slow  # a cluster's start-up and a few trials: seconds each
SMALL: dict[str, Any] = dict(trials=4, seed=5, parameter_sets=("II",), noise_variances=(0.01,), pose_sets=(1,),
                             validation_poses=20)


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(default_geometry_path())


@pytest.fixture(scope="module")
def serial(geometry: Geometry) -> StudyResult:
    return run_study(geometry, jobs=1, **SMALL)


@pytest.fixture()
def cluster() -> Iterator[Any]:
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as local:
        yield local


def tables(result: StudyResult) -> tuple[str, str]:
    return result.markdown(), table_csv(result)


def test_dask_local_gives_the_tables_of_jobs_1(geometry: Geometry, serial: StudyResult, cluster: Any) -> None:
    executor = make_executor(2, cluster.scheduler_address)
    try:
        seen: list[Any] = []
        result = run_study(geometry, executor=executor, done=lambda key, _: seen.append(key), **SMALL)
    finally:
        executor.close()
    assert tables(result) == tables(serial)
    assert sorted(seen) == [("II", t) for t in range(4)] and result.settings["backend"].startswith("dask tcp://")


def test_a_worker_killed_mid_study_changes_nothing(geometry: Geometry, serial: StudyResult, cluster: Any) -> None:
    executor = make_executor(2, cluster.scheduler_address)
    client = executor.client  # type: ignore[attr-defined]
    before = set(client.run(os.getpid).values())
    killed: list[int] = []

    def kill_one(key: Any, outcome: Any) -> None:
        if not killed:  # after the first trial, SIGKILL a worker that still has trials to run
            pid = sorted(before)[0]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    try:
        result = run_study(geometry, executor=executor, done=kill_one, **SMALL)
        client.wait_for_workers(2, timeout=60)
        after = set(client.run(os.getpid).values())
    finally:
        executor.close()
    assert killed and killed[0] not in after  # the nanny started a new worker in its place
    assert tables(result) == tables(serial)


def _square_or_die(marker: str, key: int) -> int:
    if key == 2 and not os.path.exists(marker):
        Path(marker).write_text("died once", encoding="utf-8")
        os.kill(os.getpid(), signal.SIGKILL)
    return key * key


def _nothing(context: Any) -> None:
    pass


def test_a_process_pool_resubmits_the_keys_of_a_dead_worker(tmp_path: Path) -> None:
    results = run_map(ProcessExecutor(2), _nothing, _square_or_die, str(tmp_path / "marker"), list(range(6)))
    assert results == [0, 1, 4, 9, 16, 25] and (tmp_path / "marker").exists()


def test_without_dask_the_option_names_the_extra(monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(CalibrationError, match=r"\.\[dask\]"):
        make_executor(2, "local")
    assert main(["study", "--dask", "local", "--trials", "1", "--sets", "I", "--noise", "0.01", "--pose-sets", "1",
                 "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --dask needs Dask") and '".[dask]"' in err[0]


def test_stewart_study_dask_local_writes_the_tables_of_jobs_1(tmp_path: Path) -> None:
    common = ["study", "--trials", "2", "--seed", "6", "--sets", "I", "--noise", "0.001", "--pose-sets", "1",
              "--validation", "20", "--no-progress"]
    assert main([*common, "--jobs", "1", "--markdown", str(tmp_path / "serial.md")]) == 0
    assert main([*common, "--dask", "local", "--jobs", "2", "--markdown", str(tmp_path / "dask.md")]) == 0

    def tables(name: str) -> str:
        text = (tmp_path / name).read_text(encoding="utf-8")
        return text[: text.index("2 trials per row")]  # the summary line names the backend and the time

    assert tables("serial.md") == tables("dask.md") and "dask local (2 workers)" in (tmp_path / "dask.md").read_text()
