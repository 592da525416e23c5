"""Where independent pieces of work run: in this process, or on a Dask cluster.

``railsight run PROJECT --scheduler serial | local [--workers N] | tcp://HOST:8786``
chooses a :class:`Scheduler`; the stages that have independent work (the
``chunks`` stage: one task per chunk) hand it to :func:`map_tasks`, which
runs it

``serial``
    one task after the other in this process (no Dask; the reference run);
``local``
    on a Dask ``LocalCluster`` of worker processes on this machine (the
    default; one worker per ``threads_per_task`` CPU cores unless
    ``--workers`` says otherwise);
``tcp://HOST:PORT``
    on an existing Dask cluster (``dask scheduler`` + ``dask worker`` on
    each machine).  Every worker must have railsight installed and see the
    project folder at the same path (a shared file system).

A task's result must not depend on where it ran: tasks take their thread
counts from the project settings, never from the scheduler.  A worker that
dies while running a task (killed, out of memory) is replaced and its task
is retried on another worker by Dask itself (up to
``distributed.scheduler.allowed-failures`` times, 3 by default); a task that
fails for a reason in the data returns that as its result rather than
raising, so the other tasks complete.

The choice travels as a context variable (:func:`use_scheduler`), not as a
setting: where work runs does not change its results, so it must not make
a finished stage look stale.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

from railsight.errors import ParameterError, ProcessingError

__all__ = ["Scheduler", "TaskFailure", "current_scheduler", "map_tasks", "use_scheduler"]

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

SchedulerKind = Literal["serial", "local", "remote"]


@dataclass(frozen=True)
class Scheduler:
    """Where tasks run.

    Attributes
    ----------
    kind
        ``serial``, ``local`` (a LocalCluster) or ``remote`` (a running Dask scheduler).
    workers
        Worker processes of a LocalCluster (None: one per ``threads_per_task`` cores).
    address
        Address of a remote Dask scheduler (``tcp://HOST:PORT``).
    """

    kind: SchedulerKind = "local"
    workers: int | None = None
    address: str | None = None

    @classmethod
    def parse(cls, text: str, workers: int | None = None) -> Scheduler:
        """From ``--scheduler`` and ``--workers``.

        Raises
        ------
        ParameterError
            An unknown scheduler, or ``--workers`` where it has no meaning.
        """
        text = text.strip()
        if workers is not None and workers < 1:
            raise ParameterError(f"--workers {workers}: must be at least 1")
        if text == "serial":
            if workers not in (None, 1):
                raise ParameterError("--workers applies to --scheduler local only", hint="drop --workers, or use --scheduler local")
            return cls("serial")
        if text == "local":
            return cls("local", workers=workers)
        if "://" in text:
            if workers is not None:
                raise ParameterError("--workers applies to --scheduler local only", hint="a remote cluster has the workers it was started with")
            return cls("remote", address=text)
        raise ParameterError(
            f"--scheduler {text!r}: unknown", hint="give serial, local, or the address of a Dask scheduler such as tcp://HOST:8786"
        )

    def describe(self) -> str:
        """A short description for logs and summaries."""
        if self.kind == "local":
            return f"local ({self.workers} workers)" if self.workers else "local"
        return self.address or self.kind


#: The scheduler of a run that sets none (frozen: one instance can be every context's default).
_LOCAL = Scheduler("local")
_CURRENT: contextvars.ContextVar[Scheduler] = contextvars.ContextVar("railsight_scheduler", default=_LOCAL)


def current_scheduler() -> Scheduler:
    """The scheduler chosen by the innermost :func:`use_scheduler` (default: ``local``)."""
    return _CURRENT.get()


@contextlib.contextmanager
def use_scheduler(scheduler: Scheduler) -> Iterator[Scheduler]:
    """Run the block with ``scheduler`` as the current one."""
    token = _CURRENT.set(scheduler)
    try:
        yield scheduler
    finally:
        _CURRENT.reset(token)


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised (a bug, or a worker that died too often): its error, for the summary."""

    error: str


def _local_workers(scheduler: Scheduler, threads_per_task: int, tasks: int) -> int:
    if scheduler.workers:
        return scheduler.workers
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(tasks, cores // max(1, threads_per_task)))


@contextlib.contextmanager
def _client(scheduler: Scheduler, threads_per_task: int, tasks: int) -> Iterator[Any]:
    from distributed import Client, LocalCluster

    if scheduler.kind == "remote":
        try:
            client = Client(scheduler.address, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise ProcessingError(
                f"--scheduler {scheduler.address}: cannot reach the Dask scheduler ({exc.__class__.__name__})",
                hint="start it with 'dask scheduler' and its workers with 'dask worker ADDRESS', or use --scheduler local",
            ) from None
        with client:
            yield client
        return
    workers = _local_workers(scheduler, threads_per_task, tasks)
    log.info("starting a local Dask cluster: %d worker process(es), %d thread(s) each", workers, threads_per_task)
    # Processes, not threads: SfM holds the GIL in places, and a crashing task
    # takes only its own worker down.  No dashboard (it needs bokeh, and a port).
    with LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.ERROR,
        # A worker whose client vanished (railsight was killed) stops instead of lingering.
        death_timeout="30s",
    ) as cluster, Client(cluster) as client:
        yield client


def map_tasks(
    func: Callable[[T], R],
    items: Sequence[T],
    threads_per_task: int = 1,
    on_result: Callable[[int, R | TaskFailure], None] | None = None,
    scheduler: Scheduler | None = None,
) -> list[R | TaskFailure]:
    """Run ``func`` on every item with the current scheduler; results in item order.

    Parameters
    ----------
    func
        A module-level function (it is pickled to the workers).
    items
        Its arguments (picklable).
    threads_per_task
        CPU threads one task uses; sizes a LocalCluster.
    on_result
        Called in this process as each task finishes, with the item's index
        and its result (or :class:`TaskFailure`), e.g. to report progress.
    scheduler
        Overrides :func:`current_scheduler`.

    Returns
    -------
    list
        Per item the task's result, or a :class:`TaskFailure` for a task that
        raised (serial: an exception that is not a ``RailsightError``;
        Dask: any error, including a worker that died more often than Dask
        allows).
    """
    scheduler = scheduler or current_scheduler()
    results: list[Any] = [None] * len(items)
    if not items:
        return results
    if scheduler.kind == "serial":
        for i, item in enumerate(items):
            try:
                results[i] = func(item)
            except Exception as exc:  # as on a cluster: reported, the others go on
                log.debug("task %d failed", i, exc_info=True)
                results[i] = TaskFailure(f"{exc.__class__.__name__}: {exc}")
            if on_result:
                on_result(i, results[i])
        return results
    from distributed import as_completed

    with _client(scheduler, threads_per_task, len(items)) as client:
        # pure=False: a rerun after a crash must run again, not fetch a cached result (Dask gives each a fresh key).
        futures = [client.submit(func, item, pure=False) for item in items]
        index = {f.key: i for i, f in enumerate(futures)}
        for future in as_completed(futures):
            i = index[future.key]
            try:
                results[i] = future.result()
            except Exception as exc:  # a bug in the task, or KilledWorker: reported, the others go on
                results[i] = TaskFailure(f"{exc.__class__.__name__}: {exc}")
            if on_result:
                on_result(i, results[i])
    return results
