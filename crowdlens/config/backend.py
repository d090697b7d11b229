"""Where the tasks of ``sweep``, ``reproduce`` and ``train ensemble`` run: this machine's processes or Ray.

The backend only decides where tasks execute; no result depends on it (every task fixes its own
thread count, reads its inputs from disk and writes its own output).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

BackendKind = Literal["local", "ray"]
BACKEND_KINDS: tuple[str, ...] = typing.get_args(BackendKind)

SWEEP_LOCAL_WORKERS = 1
"""``sweep``'s cores on the local backend without ``--workers``: its cells one by one in its own process."""


@dataclass(frozen=True, slots=True)
class Backend:
    """The task backend of one run.

    A Ray cluster needs the run's files on a filesystem mounted at the same path on every node
    (NFS or the like): each task reads its inputs and writes its output (recordings of hundreds
    of MiB, checkpoints) there itself instead of shipping them through the driver, and a rerun
    skips a task because its output exists, which only works when every node sees one tree.
    """

    kind: BackendKind = "local"
    """``local``: worker processes on this machine; ``ray``: one Ray task per task."""
    address: str | None = None
    """Ray only. None: start a Ray instance on this machine for the run and stop it at the end;
    ``auto``: join the cluster this machine belongs to (``ray start``); ``ray://host:port``: the
    cluster's Ray client server."""
    workers: int | None = None
    """Cores kept busy at a time (a task occupies the CPUs it declares). None: the command's own
    default on ``local`` (``sweep``: :data:`SWEEP_LOCAL_WORKERS`, ``reproduce``: every usable core); on ``ray``, every usable
    core for the instance it starts, the cluster's CPUs when it connects."""

    def __post_init__(self) -> None:
        if self.kind not in BACKEND_KINDS:
            raise ValueError(f"unknown backend {self.kind!r}; choose one of {', '.join(BACKEND_KINDS)}")
        if self.address is not None and self.kind != "ray":
            raise ValueError("an address needs the ray backend (--backend ray)")
        if self.workers is not None and self.workers < 1:
            raise ValueError("workers must be at least 1")
