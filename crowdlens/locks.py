"""One writer per output: a lock file with the owner's pid and host.

``crowdlens sweep``, ``train`` and ``reproduce`` / ``quickstart`` take :func:`owned_directory` on
their ``--out`` for the whole run; the commands whose output is one file or one directory renamed
into place at the end (``generate``, ``calibrate``, ``render``, the d3rlpy export, ``evaluate``,
``detectors``, ``report``) take :func:`owned_path`, so the check of what is at the path and the
rename into place happen with no other crowdlens run between them. A second run on the same output
is refused with one line naming the owner; a lock whose owner died on this host (a crash, a
SIGKILL, a reboot: a process that started after the lock only reuses its pid) is taken over. A
lock of another host cannot be checked from here: it is refused, and the message says which file
to remove once that run is known to be gone.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from crowdlens.errors import CrowdlensError
from crowdlens.provenance import pid_alive

logger = logging.getLogger(__name__)

LOCK_NAME = ".crowdlens-lock"
"""The lock of an output directory, inside it."""


def path_lock(path: str | os.PathLike[str]) -> Path:
    """The lock of an output renamed into place: ``.<name>.crowdlens-lock`` beside it."""
    final = Path(path)
    return final.parent / f".{final.name}{LOCK_NAME}"


def _owner() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(), "started_unix_s": round(time.time(), 1)}


def _read(lock: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(lock.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _try_create(lock: Path, owner: dict[str, Any]) -> bool:
    try:
        fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as handle:
        json.dump(owner, handle)
    return True


@contextlib.contextmanager
def _held(lock: Path, target: Path) -> Iterator[None]:
    """Hold ``lock`` for this process until the block ends; ``target`` names what it guards in messages."""
    owner = _owner()
    for _ in range(3):  # a stale lock is removed, then creation retried
        if _try_create(lock, owner):
            break
        held = _read(lock)
        if held is None:
            time.sleep(0.05)  # a writer between create and dump
            held = _read(lock)
        if held is None:
            raise CrowdlensError(f"{target} has an unreadable lock {lock}; remove it if no crowdlens run uses {target}")
        pid, host, written = held.get("pid"), held.get("host"), held.get("started_unix_s")
        written = float(written) if isinstance(written, int | float) else None
        if host == owner["host"] and isinstance(pid, int) and not pid_alive(pid, written):
            logger.warning("taking over %s: its owner (pid %s) is gone", lock, pid)
            lock.unlink(missing_ok=True)
            continue
        where = f"pid {pid} on {host}" if host != owner["host"] else f"pid {pid}"
        hint = f"; remove {lock} if that run is gone" if host != owner["host"] else ""
        raise CrowdlensError(f"{target} is in use by another crowdlens run ({where}); wait for it or choose another --out{hint}")
    else:
        raise CrowdlensError(f"could not take {lock}; another run keeps replacing it")
    try:
        yield
    finally:
        if (_read(lock) or {}).get("pid") == owner["pid"]:
            lock.unlink(missing_ok=True)


def _made_directories(directory: Path) -> list[Path]:
    """Create ``directory`` and its missing parents; return the ones this call made, deepest first."""
    missing = [p for p in (directory, *directory.parents) if not p.exists()]
    directory.mkdir(parents=True, exist_ok=True)
    return missing


def _remove_if_empty(directories: list[Path]) -> None:
    for directory in directories:  # deepest first; one that is not empty stays, and so do its parents
        try:
            directory.rmdir()
        except OSError:
            return


@contextlib.contextmanager
def owned_directory(directory: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold ``directory`` (created) for this process until the block ends.

    A directory this call created and the block left empty is removed again, so a run that
    stops on a user error before writing anything leaves no trace.

    Raises:
        CrowdlensError: the path is a file, or another live run holds it (or a run of another
            host, or an unreadable lock).
    """
    root = Path(directory)
    if root.exists() and not root.is_dir():
        raise CrowdlensError(f"{root} exists and is not a directory; choose another --out")
    made = _made_directories(root)
    try:
        with _held(root / LOCK_NAME, root):
            yield root
    finally:
        _remove_if_empty(made)


@contextlib.contextmanager
def owned_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold the output ``path`` (a file, or a directory renamed into place) until the block ends; its parent is created.

    Check what is at ``path`` and write it inside the block: no other crowdlens run can then
    replace it between the check and the rename. Directories this call created and the block left
    empty are removed again.

    Raises:
        CrowdlensError: another live run holds ``path`` (or a run of another host, or an
            unreadable lock).
    """
    final = Path(path)
    made = _made_directories(final.parent)
    try:
        with _held(path_lock(final), final):
            yield final
    finally:
        _remove_if_empty(made)
