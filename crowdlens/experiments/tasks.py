"""Run a graph of resumable tasks on worker processes: the shell of ``reproduce``, ``quickstart`` and sweeps.

A :class:`Task` is done when its output exists, runs after the tasks it depends on, and
declares how many cores it occupies. :func:`run_tasks` starts each task whose dependencies are
done as soon as enough cores are free, in worker processes (``spawn``) that are replaced after
a few tasks. Separate processes let two single-threaded trainings or evaluations use both
cores (when the tasks fill every core, each runs bound to cores of its own), and bound what a
long run accumulates (allocators keep what a task freed; a worker is replaced after
``TASKS_PER_WORKER`` tasks). The same driver loop can send the tasks to Ray instead
(``crowdlens.experiments.ray_backend``): one Ray task per task, on a Ray instance started for
the run or on a cluster.

Results do not depend on the number of workers or the order tasks run in: every task reads
only its inputs from disk and writes its own output atomically, with a thread count fixed by
its definition, not by what else runs.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import logging
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from crowdlens.config import BackendKind
from crowdlens.errors import CrowdlensError
from crowdlens.train.resources import usable_cores

logger = logging.getLogger(__name__)

TASKS_PER_WORKER = 32
"""A worker process is replaced after this many tasks (bounds what a process accumulates). Each new
worker pays its imports (torch, nflows, Rerun, Polars, numba: 3.7 s of CPU), so 8 tasks per
worker cost a reproduce's 347 tasks ≈ 160 s; 45 evaluation cells in one process peaked at 845 MB [MEAS]."""


class Job(Protocol):
    """The work of a task: a picklable callable (a frozen dataclass of a top-level class)."""

    def __call__(self) -> Any: ...


@dataclass(frozen=True, slots=True)
class Task:
    """One resumable step of a graph.

    Attributes:
        name: unique name (``train sarl policy``, ``evaluate <cell>``).
        output: the file or directory whose existence marks the task done.
        command: the equivalent ``crowdlens`` command (recorded in ``reproduce.json``).
        job: what runs.
        deps: names of the tasks that must be done first.
        cpus: cores the task occupies while it runs (its torch thread count).
    """

    name: str
    output: Path
    command: str
    job: Job
    deps: tuple[str, ...] = ()
    cpus: int = 1

    def done(self) -> bool:
        return self.output.exists()


@dataclass(frozen=True, slots=True)
class TaskEvent:
    """Progress of a run: a task started, finished or was found done."""

    task: Task
    kind: str
    """``skipped`` (its output existed), ``started`` or ``finished``."""
    finished: int
    """Tasks done so far (skipped ones included)."""
    total: int
    seconds: float = 0.0
    """Wall time of a finished task."""


@dataclass
class _Run:
    tasks: dict[str, Task]
    order: list[str]
    done: set[str] = field(default_factory=set)
    running: dict[concurrent.futures.Future[Any], tuple[str, float]] = field(default_factory=dict)


def _check(tasks: Sequence[Task]) -> dict[str, Task]:
    by_name: dict[str, Task] = {}
    for task in tasks:
        if task.name in by_name:
            raise ValueError(f"two tasks are named {task.name!r}")
        by_name[task.name] = task
    for task in tasks:
        missing = [d for d in task.deps if d not in by_name]
        if missing:
            raise ValueError(f"task {task.name!r} depends on unknown tasks {missing}")
    return by_name


def _execute(job: Job) -> Any:
    """Run a job in a worker process (the module-level entry point ``spawn`` can pickle)."""
    return job()


@dataclass(frozen=True, slots=True)
class OnCores:
    """A job run with the calling thread (and the threads it starts) bound to ``cores``.

    When the tasks fill every core, a task's helper threads (Rerun's encoder and file sink, which
    each recording waits for) otherwise get woken on the core of another task's busy process and
    wait out its time slice: an episode recording took 12.1–14.0 ms beside a busy process against
    7.0–7.6 ms beside an idle core, and 6.4–7.1 ms with both bound to a core each (issue 12,
    benchmarks/HISTORY.md). Binding changes where a task runs, never what it computes.
    """

    job: Job
    cores: tuple[int, ...]

    def __call__(self) -> Any:
        before = os.sched_getaffinity(0)
        try:
            os.sched_setaffinity(0, self.cores)  # pid 0: this thread only, on Linux
        except OSError:  # the cores were taken from this process since the run started: run unbound
            return self.job()
        try:
            return self.job()
        finally:
            os.sched_setaffinity(0, before)


class CoreBinder:
    """Hands each started task cores of its own when the tasks fill every core this process may use.

    With fewer workers than cores, or without affinity (not Linux), tasks run unbound: the
    kernel's balancing then has idle cores to use.
    """

    def __init__(self, workers: int) -> None:
        cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_setaffinity") else []
        self._free = cores if cores and workers == len(cores) else []
        self._held: dict[concurrent.futures.Future[Any], tuple[int, ...]] = {}

    def start(self, job: Job, cpus: int, launch: Callable[[Job], concurrent.futures.Future[Any]]) -> concurrent.futures.Future[Any]:
        """``launch(job)``, the job bound to ``cpus`` free cores that its future holds until it is done."""
        for future in [f for f in self._held if f.done()]:
            self._free.extend(self._held.pop(future))
        if len(self._free) < max(cpus, 1):
            return launch(job)
        self._free.sort()
        cores, self._free = tuple(self._free[:cpus]), self._free[cpus:]
        future = launch(OnCores(job, cores))
        self._held[future] = cores
        return future


def _exit_without_teardown() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _start_worker() -> None:
    """Initializer of a local worker process: skip the interpreter's teardown when it exits.

    A worker has nothing left to write when its tasks returned (each task writes and closes its
    output itself), but freeing torch, numba and Rerun state at exit takes about a second per
    process, which the pool's shutdown (the end of every sweep) and a worker's replacement wait
    for. Library atexit handlers registered after this one (by imports in the tasks) still run.
    """
    atexit.register(_exit_without_teardown)


class Executor(Protocol):
    """Where :func:`run_tasks` sends the tasks it starts: this machine's worker processes or Ray."""

    cores: int
    """Cores the driver loop fills (a task occupies ``min(task.cpus, cores)``)."""

    def submit(self, task: Task, cpus: int) -> concurrent.futures.Future[Any]:
        """Start ``task`` on ``cpus`` cores; the future ends with the job's result or exception."""
        ...

    def error(self, future: concurrent.futures.Future[Any]) -> BaseException | None:
        """The exception the task's job raised (unwrapped from the backend's own error), or None."""
        ...

    def finished(self, task: Task) -> None:
        """Called on the driver when ``task`` ended without error (may check its output)."""
        ...


def _in_thread(job: Job) -> concurrent.futures.Future[Any]:
    """Run ``job`` in a new daemon thread of this process; an interrupted driver exits without waiting for it."""
    future: concurrent.futures.Future[Any] = concurrent.futures.Future()

    def run() -> None:
        if not future.set_running_or_notify_cancel():
            return
        try:
            future.set_result(job())
        except BaseException as exc:
            future.set_exception(exc)

    threading.Thread(target=run, name="crowdlens-driver-task", daemon=True).start()
    return future


class _ProcessExecutor:
    """Worker processes (``spawn``) on this machine, replaced after ``TASKS_PER_WORKER`` tasks.

    With ``short_tasks`` (a sweep's cells, seconds each) a fresh worker's start — the imports of
    torch, Rerun, Polars and numba, and numba's first calls, seconds before its first task — is
    a large share of the work. This process, which has paid them, is then one of the ``workers``
    (one task at a time, in a thread, beside ``workers − 1`` processes), and the worker processes
    are kept for the whole run. Long graphs (``reproduce``) run every task in a worker process
    replaced after a few tasks, so no process accumulates what its tasks freed.
    """

    def __init__(self, workers: int, *, short_tasks: bool = False) -> None:
        self.cores = workers
        self._binder = CoreBinder(workers)
        self._driver_slot = short_tasks
        self._in_driver: concurrent.futures.Future[Any] | None = None
        processes = workers - 1 if short_tasks else workers
        context = multiprocessing.get_context("spawn")
        self._pool = (
            concurrent.futures.ProcessPoolExecutor(
                max_workers=processes,
                mp_context=context,
                max_tasks_per_child=None if short_tasks else TASKS_PER_WORKER,
                initializer=_start_worker,
            )
            if processes > 0
            else None
        )

    def __enter__(self) -> _ProcessExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown()

    def submit(self, task: Task, cpus: int) -> concurrent.futures.Future[Any]:
        if self._driver_slot and (self._in_driver is None or self._in_driver.done()):
            self._in_driver = self._binder.start(task.job, cpus, _in_thread)
            return self._in_driver
        pool = self._pool
        assert pool is not None, "more tasks submitted than the driver loop's budget allows"
        return self._binder.start(task.job, cpus, lambda job: pool.submit(_execute, job))

    def error(self, future: concurrent.futures.Future[Any]) -> BaseException | None:
        return future.exception()

    def finished(self, task: Task) -> None:
        pass


def _executor(
    backend: BackendKind, address: str | None, workers: int | None, short_tasks: bool
) -> contextlib.AbstractContextManager[Executor]:
    if backend == "ray":
        # Imported here: Ray is an optional extra and the local backend must not need it.
        from crowdlens.experiments.ray_backend import RayExecutor

        return RayExecutor(address=address, workers=workers, short_tasks=short_tasks)
    if address is not None:
        raise CrowdlensError("--address needs the ray backend: add --backend ray")
    return _ProcessExecutor(workers or usable_cores(), short_tasks=short_tasks)


def run_tasks(
    tasks: Sequence[Task],
    *,
    workers: int | None,
    on_event: Callable[[TaskEvent], None] | None = None,
    in_process: bool = False,
    short_tasks: bool = False,
    backend: BackendKind = "local",
    address: str | None = None,
) -> dict[str, float]:
    """Run every task not done yet, respecting dependencies and a budget of ``workers`` cores.

    The driver loop is the same on every backend: a task starts once its dependencies are done
    and its cores fit in the budget, earlier tasks first; progress events come from this process.

    Args:
        tasks: the graph, in a preferred order (earlier tasks start first when ready).
        workers: cores to fill; a task needing more than ``workers`` cores runs alone. None: every
            usable core locally; on Ray, see :class:`~crowdlens.config.Backend`.
        on_event: progress callback.
        in_process: run the tasks one by one in this process (no workers; local backend only).
        short_tasks: the tasks take seconds (a sweep's cells): workers are not replaced, and locally
            this process runs tasks too, beside ``workers − 1`` worker processes (``_ProcessExecutor``).
        backend: ``local`` (worker processes of this machine) or ``ray`` (one Ray task per task).
        address: Ray only: None starts a Ray instance for the run, ``auto`` or ``ray://host:port``
            connects to a running cluster.

    Returns:
        Wall seconds of every task that ran, by name.

    Raises:
        CrowdlensError: a task failed with a user error (the others already running finish first),
            or Ray is not installed or its cluster not reachable.
        ValueError: duplicate names or unknown dependencies.
    """
    by_name = _check(tasks)
    run = _Run(tasks=by_name, order=[t.name for t in tasks])
    total = len(tasks)
    seconds: dict[str, float] = {}

    def emit(task: Task, kind: str, wall: float = 0.0) -> None:
        if on_event is not None:
            on_event(TaskEvent(task=task, kind=kind, finished=len(run.done), total=total, seconds=wall))

    for task in tasks:
        if task.done():
            run.done.add(task.name)
            emit(task, "skipped")
    pending = [name for name in run.order if name not in run.done]

    def ready(name: str) -> bool:
        return all(dep in run.done for dep in by_name[name].deps)

    if backend == "local" and (in_process or (workers is not None and workers <= 0)):
        while pending:
            name = next((n for n in pending if ready(n)), None)
            if name is None:
                raise ValueError(f"tasks {pending} wait for each other")
            task = by_name[name]
            emit(task, "started")
            start = time.perf_counter()
            task.job()
            seconds[name] = time.perf_counter() - start
            run.done.add(name)
            pending.remove(name)
            emit(task, "finished", seconds[name])
        return seconds
    if not pending:
        return seconds  # nothing to run: no worker, no Ray instance

    failure: BaseException | None = None
    with _executor(backend, address, workers, short_tasks) as pool:
        budget = pool.cores
        while pending or run.running:
            busy = sum(min(by_name[name].cpus, budget) for name, _ in run.running.values())
            for name in list(pending):
                if failure is not None:
                    break
                task = by_name[name]
                cpus = min(task.cpus, budget)
                if ready(name) and busy + cpus <= budget:
                    run.running[pool.submit(task, cpus)] = (name, time.perf_counter())
                    busy += cpus
                    pending.remove(name)
                    emit(task, "started")
            if not run.running:
                if failure is not None:
                    break
                raise ValueError(f"tasks {pending} wait for each other")
            finished, _ = concurrent.futures.wait(run.running, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in finished:
                name, start = run.running.pop(future)
                error = pool.error(future)
                if error is None:
                    try:
                        pool.finished(by_name[name])
                    except CrowdlensError as exc:
                        error = exc
                if error is not None:
                    failure = failure or error
                    logger.error("task %s failed: %s", name, error)
                    continue
                seconds[name] = time.perf_counter() - start
                run.done.add(name)
                emit(by_name[name], "finished", seconds[name])
            if failure is not None:
                pending.clear()  # let the running tasks end, start nothing new
    if failure is not None:
        if isinstance(failure, CrowdlensError):
            raise failure
        raise RuntimeError(f"a task failed: {failure!r}") from failure
    return seconds
