"""Where tasks run (scheduling.py): serial and on a local Dask cluster, with failures and dead workers."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from railsight.errors import ParameterError
from railsight.scheduling import Scheduler, TaskFailure, current_scheduler, map_tasks, use_scheduler


def test_parse_the_command_line_choices() -> None:
    assert Scheduler.parse("serial") == Scheduler("serial")
    assert Scheduler.parse("local", 3) == Scheduler("local", workers=3)
    assert Scheduler.parse("tcp://10.0.0.5:8786") == Scheduler("remote", address="tcp://10.0.0.5:8786")
    with pytest.raises(ParameterError, match="unknown"):
        Scheduler.parse("threads")
    with pytest.raises(ParameterError, match="--workers"):
        Scheduler.parse("serial", 4)
    with pytest.raises(ParameterError, match="at least 1"):
        Scheduler.parse("local", 0)


def test_the_choice_is_a_context_not_a_setting() -> None:
    assert current_scheduler().kind == "local"
    with use_scheduler(Scheduler("serial")):
        assert current_scheduler().kind == "serial"
    assert current_scheduler().kind == "local"


def _square_or_fail(x: int) -> int:
    if x == 3:
        raise ValueError("three is bad data")
    return x * x


def test_serial_runs_in_order_and_reports_a_failing_task() -> None:
    seen: list[int] = []
    results = map_tasks(_square_or_fail, [1, 2, 3, 4], on_result=lambda i, r: seen.append(i), scheduler=Scheduler("serial"))
    assert results[:2] == [1, 4] and results[3] == 16
    assert isinstance(results[2], TaskFailure) and "three is bad data" in results[2].error
    assert seen == [0, 1, 2, 3]


def _die_once(args: tuple[str, int]) -> tuple[int, int]:
    """Kill the worker process the first time item 1 runs (as the OOM killer would)."""
    marker, x = args
    if x == 1 and not Path(marker).exists():
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return x * 10, os.getpid()


def test_a_worker_that_dies_has_its_task_retried_on_a_local_cluster(tmp_path: Path) -> None:
    marker = str(tmp_path / "died")
    results = map_tasks(_die_once, [(marker, i) for i in range(4)], scheduler=Scheduler("local", workers=2))
    assert [r[0] for r in results] == [0, 10, 20, 30]  # every task completed, in item order
    killed = int(Path(marker).read_text())
    assert results[1][1] != killed  # the retried task ran in another process
    assert killed != os.getpid()  # tasks ran in worker processes, not here


def test_a_failing_task_on_a_local_cluster_does_not_stop_the_others() -> None:
    results = map_tasks(_square_or_fail, [2, 3, 5], scheduler=Scheduler("local", workers=2))
    assert results[0] == 4 and results[2] == 25
    assert isinstance(results[1], TaskFailure) and "ValueError" in results[1].error


def test_an_existing_cluster_is_reached_by_its_address() -> None:
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        scheduler = Scheduler.parse(cluster.scheduler_address)
        assert scheduler.kind == "remote" and scheduler.address.startswith("tcp://")
        results = map_tasks(_square_or_fail, [4, 3, 6], scheduler=scheduler)
    assert results[0] == 16 and results[2] == 36 and isinstance(results[1], TaskFailure)
