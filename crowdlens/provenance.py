"""Provenance of artifacts: who made a file, from what, with which config; atomic writes.

Every artifact (MCAP, checkpoint, parquet, rrd) carries a manifest built here: the
crowdlens version, the config and its hash, the seed, and the sha256 of its inputs.
Timestamps never enter data that tests compare.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from crowdlens import __version__

if TYPE_CHECKING:
    import polars as pl


def file_sha256(path: str | os.PathLike[str], chunk_size: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk_size):
            digest.update(block)
    return digest.hexdigest()


def bytes_sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def build_manifest(
    *,
    kind: str,
    config: Mapping[str, Any],
    config_hash: str,
    seed: int | None,
    inputs: Mapping[str, str] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The provenance record of an artifact.

    Args:
        kind: what the artifact is (``dataset``, ``policy``, ``flow``, ``ldm``, ``eval``...).
        config: the resolved config as a plain dict.
        config_hash: its hash (``crowdlens.config.config_hash``).
        seed: the root seed, if any.
        inputs: name → sha256 of every input file (datasets, parent checkpoints).
        extra: further kind-specific fields.
    """
    import numpy as np

    manifest: dict[str, Any] = {
        "kind": kind,
        "crowdlens_version": __version__,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "config": dict(config),
        "config_hash": config_hash,
        "seed": seed,
        "inputs": dict(inputs or {}),
    }
    if extra:
        manifest.update(extra)
    return manifest


_STAGING = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[^.]+\.(?:part|old)$")
"""A staging name ``.<final name>.<owner pid>.<random>.part`` (or ``.old`` for a replaced report)."""


def staging_prefix(final_name: str) -> str:
    """The prefix of this process's temporary names for ``final_name`` (see :func:`remove_stale_staging`)."""
    return f".{final_name}.{os.getpid()}."


PID_REUSE_SLACK_S = 60.0
"""How much later than a file's time its pid's process may have started and still be its writer.

A start time read from /proc is good to about a second; the slack is wider so that a step of the
wall clock (NTP) does not make a live writer look like a newcomer.
"""


def process_start_unix_s(pid: int) -> float | None:
    """When process ``pid`` started (unix seconds), from /proc; None where /proc cannot tell (not Linux, gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        boot = next(int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines() if line.startswith("btime "))
        # Fields after the parenthesised command name start at field 3; the start time (in clock
        # ticks after boot) is field 22.
        ticks = int(stat[stat.rindex(")") + 2 :].split()[19])
    except (OSError, StopIteration, ValueError, IndexError):
        return None
    return boot + ticks / os.sysconf("SC_CLK_TCK")


def pid_alive(pid: int, written_unix_s: float | None = None) -> bool:
    """Whether the process ``pid`` of this host that wrote a file at ``written_unix_s`` still runs.

    Without ``written_unix_s``: whether any process ``pid`` exists. With it, a process that started
    more than :data:`PID_REUSE_SLACK_S` after the file was written only reuses the writer's pid
    (after a reboot or a container restart, pids start again from 1; this process's own among
    them): the writer is gone.
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    if written_unix_s is None:
        return True
    started = process_start_unix_s(pid)
    return started is None or started <= written_unix_s + PID_REUSE_SLACK_S


def remove_stale_staging(directory: str | os.PathLike[str], final_name: str | None = None) -> list[Path]:
    """Delete the temporary files and directories that dead processes left in ``directory``.

    Only names made by :func:`staging_prefix` (for ``final_name``, or any) whose owner is no
    longer running (:func:`pid_alive`, given the file's modification time) are removed: a run
    still writing beside this one keeps its staging. Returns what was removed.
    """
    root = Path(directory)
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    # Every staging name starts with this; testing it first keeps a large directory (a run's
    # recordings, one atomic write each) from costing a regex and a Path per entry per write.
    prefix = "." if final_name is None else f".{final_name}."
    with os.scandir(root) as entries:
        names = [entry.name for entry in entries if entry.name.startswith(prefix)]
    for name in names:
        match = _STAGING.match(name)
        if match is None or (final_name is not None and match.group("name") != final_name):
            continue
        path = root / name
        try:
            written = path.lstat().st_mtime
        except OSError:  # its writer renamed or removed it meanwhile
            continue
        if pid_alive(int(match.group("pid")), written):
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed.append(path)
    return removed


@contextlib.contextmanager
def atomic_path(final_path: str | os.PathLike[str], *, private_directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``final_path``; rename it into place only on success.

    An interrupted or failed write leaves no file at ``final_path`` (and removes the
    temporary), so a file that exists under its final name is always complete. What a killed
    earlier writer of the file left is removed first, unless ``private_directory`` says the
    directory is this process's own staging (no other writer can have left anything there).
    """
    final = Path(final_path)
    final.parent.mkdir(parents=True, exist_ok=True)
    if not private_directory:
        remove_stale_staging(final.parent, final.name)
    fd, tmp_name = tempfile.mkstemp(prefix=staging_prefix(final.name), suffix=".part", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if tmp.exists():  # mkstemp creates 0600; give the file the permissions a plain open() would
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, final)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename is None:  # a failed write() names no file (a full disk): name the one that was not written
            raise OSError(exc.errno, exc.strerror, str(final)) from exc
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def staged_directory(final_path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a new temporary directory beside ``final_path`` to fill; the block moves it into place itself.

    If the block fails the directory is removed. A write that fails inside it (a full disk) is
    re-raised as an ``OSError`` naming the file's path under ``final_path`` (the name the user
    gave, not the temporary directory's), or ``final_path`` itself when the error names no file.
    """
    final = Path(final_path)
    final.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=staging_prefix(final.name), suffix=".part", dir=final.parent))
    os.chmod(staging, 0o777 & ~_umask())  # mkdtemp makes it 0700: give it the permissions a plain mkdir would
    try:
        yield staging
    except OSError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        if exc.filename is None:
            raise OSError(exc.errno, exc.strerror, str(final)) from exc
        # A file descriptor's error (os.stat(fd)) names its number, not a path: raised as it is.
        failed = Path(os.fsdecode(exc.filename)) if isinstance(exc.filename, str | bytes | os.PathLike) else None
        if failed is not None and failed.is_relative_to(staging):
            raise OSError(exc.errno, exc.strerror, str(final / failed.relative_to(staging))) from exc
        raise
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


def atomic_write_bytes(final_path: str | os.PathLike[str], data: bytes, *, private_directory: bool = False) -> None:
    """Write ``data`` to ``final_path`` atomically (``private_directory``: see :func:`atomic_path`).

    Serializing to bytes first and writing them here makes a failed write (a full disk) an
    ``OSError`` naming the file; the libraries' own writers raise their own errors instead
    (Polars a ComputeError, safetensors a SafetensorError, torch a RuntimeError).
    """
    with atomic_path(final_path, private_directory=private_directory) as tmp:
        tmp.write_bytes(data)


def write_parquet_bytes(frame: pl.DataFrame, final_path: str | os.PathLike[str], **options: Any) -> None:
    """``frame.write_parquet(final_path, **options)``, atomically and through :func:`atomic_write_bytes`."""
    buffer = io.BytesIO()
    frame.write_parquet(buffer, **options)
    atomic_write_bytes(final_path, buffer.getvalue())


_LIBRARIES = ("numpy", "torch", "polars", "rerun-sdk", "mcap", "nflows", "typer")


def environment_facts() -> dict[str, Any]:
    """Where a run was made: the code's git commit (and whether its tracked files were edited),
    the CPU, torch's thread count and the versions of Python and the libraries results depend on.

    Results are bit-reproducible only for the same seed, thread count and CPU; these facts are
    what a reader needs to tell whether a rerun should match. The commit is None outside a git
    checkout (an installed wheel).
    """
    from importlib import metadata

    import torch

    source = Path(__file__).resolve().parent.parent
    commit = _git(source, "rev-parse", "HEAD")
    status = _git(source, "status", "--porcelain", "--untracked-files=no") if commit else None
    versions: dict[str, str | None] = {"python": sys.version.split()[0], "crowdlens": __version__}
    for name in _LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "git_commit": commit,
        "git_dirty": None if status is None else bool(status),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "versions": versions,
    }


def _git(directory: Path, *args: str) -> str | None:
    """``git <args>`` in ``directory``; None when git or the repository is missing."""
    import subprocess

    try:
        done = subprocess.run(["git", "-C", str(directory), *args], capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def _cpu_model() -> str:
    import platform

    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
