"""Ray as the backend of :func:`crowdlens.experiments.tasks.run_tasks`: one Ray task per task.

The driver loop stays in ``run_tasks`` (dependencies, the core budget, progress, failures); this
module only starts the tasks. Each Ray task declares ``num_cpus`` = the task's CPU count, runs the
task's job in a Ray worker process and writes the job's output to the run's path itself: the
driver receives nothing but success or the job's exception. On a cluster that path must be on a
filesystem mounted at the same place on every node (see :class:`crowdlens.config.Backend`); the
driver checks that each finished task's output is visible to it.

``ray`` is an optional extra (``crowdlens[ray]``), imported only when this backend is chosen.
"""

from __future__ import annotations

import concurrent.futures
import logging
import os
import signal
import threading
import time
import warnings
from pathlib import Path
from typing import Any

from crowdlens.errors import CrowdlensError
from crowdlens.experiments.tasks import TASKS_PER_WORKER, CoreBinder, Job, Task
from crowdlens.train.resources import usable_cores

logger = logging.getLogger(__name__)

OUTPUT_VISIBLE_WAIT_S = 30.0
"""Seconds the driver waits for a finished task's output to appear (an NFS client caches
directory listings for a few seconds), before it concludes the filesystem is not shared."""

OBJECT_STORE_BYTES = 256 * 2**20
"""Object store of a Ray instance started for a run: tasks pass only small job descriptions
and return nothing, so a small store spares the memory Ray would reserve (30 % of RAM)."""

WORKER_NICENESS = 0
"""Niceness of the worker processes of a Ray instance started for a run. Ray's default, 15,
yields the tasks (the run's whole work) to any other process of the machine: beside another job
on the 2-core VM a 2-cell sweep took 199 s instead of 30 s, and Ray's own agents preempt the
tasks. A running cluster keeps its own setting (``ray start`` reads ``RAY_worker_niceness``)."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise CrowdlensError("the ray backend needs Ray, which is not installed: pip install 'crowdlens[ray]'") from None
    return ray


def _run_job(job: Job, cwd: str) -> None:
    """Ray's entry point in a worker: run ``job`` from the driver's working directory.

    The driver's working directory is entered when this node has it (a shared filesystem at the
    same path), so relative paths of the run mean what they mean on the driver.
    """
    if os.path.isdir(cwd):
        os.chdir(cwd)
    job()


def _this_machine_only(ray: Any, address: str | None) -> bool:
    """Whether the cluster is one node and that node is this driver's (a local instance, a one-machine ``ray start``)."""
    if address is not None and address.startswith("ray://"):
        return False  # a Ray client: the driver is not on a node of the cluster
    nodes = [node for node in ray.nodes() if node.get("Alive")]
    return len(nodes) == 1 and nodes[0].get("NodeID") == ray.get_runtime_context().get_node_id()


class RayExecutor:
    """Start tasks as Ray tasks, on a Ray instance started here or on a running cluster.

    Args:
        address: None starts a local instance with ``workers`` CPUs (stopped at the end); ``auto``
            or ``ray://host:port`` connects to a cluster (disconnected at the end). A process
            already connected to Ray (a test, a notebook) keeps its connection and it is used as is.
        workers: cores the driver keeps busy; None: every usable core (local instance) or the
            cluster's CPUs.
        short_tasks: the tasks take seconds; a Ray worker then serves the whole run instead of
            being replaced after ``TASKS_PER_WORKER`` tasks (its start-up costs seconds).
    """

    def __init__(self, *, address: str | None, workers: int | None, short_tasks: bool = False) -> None:
        self.address = address
        self.workers = workers
        self.short_tasks = short_tasks
        self.cores = 0
        self._ray: Any = None
        self._remote: Any = None
        self._owned = False
        self._refs: dict[concurrent.futures.Future[Any], Any] = {}
        self._binder = CoreBinder(0)

    def __enter__(self) -> RayExecutor:
        ray = self._ray = _import_ray()
        if not ray.is_initialized():
            self._connect(ray)
            self._owned = True
        try:
            cluster_cpus = int(ray.cluster_resources().get("CPU", 0))
            if cluster_cpus < 1:
                raise CrowdlensError(f"the Ray cluster at {self.address or 'this machine'} has no CPU; start workers with `ray start`")
            self.cores = self.workers or cluster_cpus
            if _this_machine_only(ray, self.address):
                # Every task runs on this machine: bound to cores as the local backend's are.
                self._binder = CoreBinder(self.cores)
            # max_calls: a Ray worker is replaced after as many tasks as a local worker process is
            # (bounds what a long run accumulates; 0: never). Retries stay Ray's default: a task whose
            # node died runs again elsewhere, which is safe because every task writes atomically.
            self._remote = ray.remote(max_calls=0 if self.short_tasks else TASKS_PER_WORKER)(_run_job)
        except BaseException:
            self._close()
            raise
        return self

    def _connect(self, ray: Any) -> None:
        quiet: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
        # ray.init replaces the driver's SIGTERM handler with sys.exit; the caller's handler (the
        # CLI's "interrupted; rerun to continue") must stay in charge.
        main = threading.current_thread() is threading.main_thread()
        previous = signal.getsignal(signal.SIGTERM) if main else None
        try:
            if self.address is None:
                # address="local": a new instance even if RAY_ADDRESS or a `ray start` on this host exists.
                ray.init(
                    address="local",
                    num_cpus=self.workers or usable_cores(),
                    include_dashboard=False,
                    object_store_memory=OBJECT_STORE_BYTES,
                    _system_config={"worker_niceness": WORKER_NICENESS},
                    **quiet,
                )
            else:
                with warnings.catch_warnings():
                    # Ray Client's advice on an unreachable ray:// head; the error below says the same in one line.
                    warnings.filterwarnings("ignore", message="Ray Client connection timed out", category=UserWarning)
                    ray.init(address=self.address, **quiet)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise CrowdlensError(
                f"cannot connect to Ray at {self.address or 'a new local instance'} ({first}); "
                "start a cluster with `ray start --head` or check --address"
            ) from None
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is not None:
            # An interrupt or a driver error: stop what still runs, so nothing writes after the driver quit.
            for future, ref in self._refs.items():
                if not future.done():
                    self._ray.cancel(ref, force=True)
        self._close()

    def _close(self) -> None:
        if self._owned and self._ray is not None:
            self._ray.shutdown()
            self._owned = False

    def submit(self, task: Task, cpus: int) -> concurrent.futures.Future[Any]:
        def launch(job: Job) -> concurrent.futures.Future[Any]:
            ref = self._remote.options(num_cpus=cpus, name=task.name).remote(job, os.getcwd())
            future: concurrent.futures.Future[Any] = ref.future()
            self._refs[future] = ref
            return future

        return self._binder.start(task.job, cpus, launch)

    def error(self, future: concurrent.futures.Future[Any]) -> BaseException | None:
        self._refs.pop(future, None)
        error = future.exception()
        if error is None:
            return None
        # A job's exception comes back wrapped in RayTaskError; its cause is the job's own
        # (a CrowdlensError keeps its one-line message).
        cause = getattr(error, "cause", None)
        return cause if isinstance(error, self._ray.exceptions.RayTaskError) and isinstance(cause, BaseException) else error

    def finished(self, task: Task) -> None:
        """Refuse a task whose output the driver cannot see (the cluster's filesystem is not shared)."""
        deadline = time.monotonic() + OUTPUT_VISIBLE_WAIT_S
        while not task.done():
            if time.monotonic() > deadline:
                raise CrowdlensError(
                    f"task {task.name!r} finished on another node but {Path(task.output).absolute()} is not visible here; "
                    "a Ray cluster needs the run's directory on a filesystem mounted at the same path on every node"
                )
            time.sleep(0.5)
