"""How many torch threads a training gets: the cores no other crowdlens training holds.

Two trainings that each take every core oversubscribe the CPU, and OpenMP's spinning workers
then slow both down far more than 2× (measured: a 67 s flow training took 9 min beside a policy
training, each with 2 threads). So a training without an explicit thread count leases cores:
it counts this process's usable cores (``os.sched_getaffinity``), subtracts the threads leased
by other live crowdlens processes (small JSON files under the temp directory, one per process,
ignored once their process is gone) and takes the rest, at least one. The count is recorded
in every checkpoint's manifest; pass ``threads`` to pin it (results depend on it, see README).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from crowdlens.provenance import pid_alive

logger = logging.getLogger(__name__)

LEASE_DIR_NAME = f"crowdlens-cores-{os.getuid()}"


def usable_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _lease_dir() -> Path:
    return Path(tempfile.gettempdir()) / LEASE_DIR_NAME


def leased_elsewhere(lease_dir: Path | None = None) -> int:
    """Threads held by other live crowdlens processes (stale leases are removed)."""
    root = lease_dir or _lease_dir()
    total = 0
    for path in root.glob("*.json"):
        try:
            lease = json.loads(path.read_text())
            pid, threads = int(lease["pid"]), int(lease["threads"])
            written = path.stat().st_mtime
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if pid == os.getpid():
            continue
        if pid_alive(pid, written):
            total += threads
        else:
            path.unlink(missing_ok=True)
    return total


def free_threads(lease_dir: Path | None = None) -> int:
    """Usable cores minus the threads other crowdlens trainings hold, at least 1."""
    return max(1, usable_cores() - leased_elsewhere(lease_dir))


@contextlib.contextmanager
def thread_lease(threads: int | None, lease_dir: Path | None = None) -> Iterator[int]:
    """Run the block with ``threads`` torch threads (None: ``free_threads()``), leased to this process.

    Yields the thread count in use; restores torch's previous count and drops the lease after.
    A ``threads`` above the free cores is kept, with a warning.
    """
    root = lease_dir or _lease_dir()
    free = free_threads(root)
    count = threads if threads is not None else free
    if count > free:
        # Pinned by the caller: kept (results depend on it), but said, as it costs far more than 2x.
        logger.warning(
            "%d torch threads on %d free cores oversubscribe them and slow the training down; leave out --threads to take the free cores",
            count,
            free,
        )
    lease = root / f"{os.getpid()}.json"
    try:
        root.mkdir(parents=True, exist_ok=True)
        lease.write_text(json.dumps({"pid": os.getpid(), "threads": count}))
    except OSError:
        lease = None  # type: ignore[assignment]  # an unwritable temp dir only loses the coordination
    import torch  # here, not at the top: evaluate imports this module for rule-based methods too

    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield count
    finally:
        torch.set_num_threads(previous)
        if lease is not None:
            lease.unlink(missing_ok=True)


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(threads)`` (None: leave it), then restore."""
    if threads is None:
        yield
        return
    import torch  # here, not at the top: evaluate imports this module for rule-based methods too

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
