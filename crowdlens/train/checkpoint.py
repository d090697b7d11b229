"""Checkpoint files: safetensors weights whose metadata holds a JSON description; resumable state.

A checkpoint (kind ``policy`` / ``ensemble`` / ``flow`` / ``ldm``) is a single ``.safetensors``
file; its metadata key ``crowdlens/checkpoint`` holds sorted-key JSON: the schema version, the
kind, the crowdlens and torch versions and the description of ``crowdlens.train.artifacts``
(config, model dimensions, datasets, parents, statistics), from which the loaders there rebuild
the model. Nothing is ever unpickled. The identity of a checkpoint is the sha256 of its file.

Resumable training state is a directory of ``state.safetensors`` (module weights + JSON with
the step and the metrics so far) and ``optimizer-<step>.pt`` (the optimizer's state dict, read
back with ``torch.load(weights_only=True)``). The state file is written last and names its
optimizer file, so an interrupted save leaves the previous state intact.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import pickle
import re
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save
from torch import Tensor, nn

from crowdlens import __version__
from crowdlens.errors import CrowdlensError
from crowdlens.provenance import atomic_write_bytes, file_sha256
from crowdlens.train.header import METADATA_KEY, checkpoint_file

logger = logging.getLogger(__name__)

CHECKPOINT_SCHEMA_VERSION = 2
"""Bumped whenever the tensor names or the JSON layout change; other versions are refused.
Version 2: the typed ``CheckpointMeta`` layout (``crowdlens.train.artifacts``)."""
CHECKPOINT_KINDS: tuple[str, ...] = ("policy", "ensemble", "flow", "ldm")
STATE_FILE = "state.safetensors"


@dataclass(frozen=True, slots=True)
class Checkpoint:
    """A checkpoint read from disk.

    Attributes:
        path: the file.
        kind: ``policy``, ``ensemble``, ``flow`` or ``ldm``.
        meta: the JSON description (see the module docstring).
        sha256: hex sha256 of the file (the checkpoint's identity).
        tensors: name → tensor.
    """

    path: Path
    kind: str
    meta: dict[str, Any]
    sha256: str
    tensors: dict[str, Tensor] = field(repr=False)


def module_tensors(module: nn.Module, prefix: str = "") -> dict[str, Tensor]:
    """The module's state dict as contiguous, unshared tensors, names prefixed with ``prefix``."""
    return {prefix + name: value.detach().clone().contiguous() for name, value in module.state_dict().items()}


def load_module_tensors(module: nn.Module, tensors: Mapping[str, Tensor], prefix: str = "") -> None:
    """Load the tensors under ``prefix`` into ``module`` (every key must match).

    Raises:
        CrowdlensError: missing or unexpected tensors (the file does not fit the rebuilt model).
    """
    state = {name[len(prefix) :]: value for name, value in tensors.items() if name.startswith(prefix)}
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as error:
        first = str(error).strip().splitlines()[0]
        raise CrowdlensError(f"checkpoint weights do not fit the model its config describes: {first}") from error


def save_checkpoint(path: str | Path, *, kind: str, tensors: Mapping[str, Tensor], meta: Mapping[str, Any]) -> str:
    """Write a checkpoint atomically and return its sha256.

    Args:
        path: destination ``.safetensors`` file.
        kind: one of ``CHECKPOINT_KINDS``.
        tensors: the weights.
        meta: kind-specific JSON fields (config, model dims, parents, stats …).
    """
    if kind not in CHECKPOINT_KINDS:
        raise ValueError(f"unknown checkpoint kind {kind!r}")
    header = {
        **meta,
        "schema_version": CHECKPOINT_SCHEMA_VERSION,
        "kind": kind,
        "crowdlens_version": __version__,
        "torch_version": torch.__version__,
    }
    text = json.dumps(header, sort_keys=True)
    # Serialized in memory and written with Python's I/O, so a failed write (a full disk) is an
    # OSError naming the file, not a SafetensorError.
    atomic_write_bytes(path, save(dict(tensors), metadata={METADATA_KEY: text}))
    return file_sha256(path)


def check_kind(path: str | Path, *, expected: str, found: object) -> None:
    """Refuse a checkpoint of another kind (a flow given as ``--ldm``)."""
    if found != expected:
        raise CrowdlensError(f"{path}: expected a checkpoint of kind {expected}, found kind {found}")


def read_checkpoint(path: str | Path, *, kind: str | None = None) -> Checkpoint:
    """Read and validate a checkpoint.

    Args:
        path: a ``.safetensors`` checkpoint, or a training run directory holding ``<kind>.safetensors``.
        kind: the expected kind, or None for any.

    Raises:
        CrowdlensError: no such file, not a crowdlens checkpoint, another schema version, or
            another kind.
    """
    file = checkpoint_file(path, kind)
    try:
        with safe_open(str(file), framework="pt") as handle:
            metadata = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError) as error:
        raise CrowdlensError(f"{file} is not a crowdlens checkpoint (not a readable safetensors file)") from error
    if METADATA_KEY not in metadata:
        raise CrowdlensError(f"{file} is a safetensors file but not a crowdlens checkpoint (no {METADATA_KEY} key)")
    try:
        meta = json.loads(metadata[METADATA_KEY])
    except json.JSONDecodeError as error:
        raise CrowdlensError(f"{file}: the crowdlens metadata is not valid JSON") from error
    if not isinstance(meta, dict):
        raise CrowdlensError(f"{file}: the crowdlens metadata is not a JSON object")
    version = meta.get("schema_version")
    if version != CHECKPOINT_SCHEMA_VERSION:
        raise CrowdlensError(
            f"{file} has checkpoint schema version {version}; this crowdlens reads version "
            f"{CHECKPOINT_SCHEMA_VERSION}: retrain it with this version"
        )
    found = meta.get("kind")
    if kind is not None:
        check_kind(file, expected=kind, found=found)
    if meta.get("crowdlens_version") != __version__:
        logger.warning("%s was written by crowdlens %s (this is %s)", file, meta.get("crowdlens_version"), __version__)
    bad = [name for name, tensor in tensors.items() if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all())]
    if bad:
        raise CrowdlensError(f"{file} holds non-finite weights ({bad[0]}); the training diverged: retrain it")
    return Checkpoint(path=file, kind=str(found), meta=meta, sha256=file_sha256(file), tensors=tensors)


# --------------------------------------------------------------------------- resumable state


def run_fingerprint(**parts: Any) -> str:
    """sha256 (16 hex) of the sorted-key JSON of whatever identifies a training run."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True, slots=True)
class ResumeState:
    """The training state at a checkpoint step.

    Attributes:
        step: gradient steps completed.
        tensors: module weights (prefixed by module name).
        optimizer: the optimizer's state dict.
        rows: metric rows (step, name, value) logged so far.
        extra: loop-specific JSON (e.g. early-stopping counters).
    """

    step: int
    tensors: dict[str, Tensor]
    optimizer: dict[str, Any]
    rows: list[tuple[int, str, float]]
    extra: dict[str, Any]


OPTIMIZER_FILE = re.compile(r"optimizer-\d+\.pt")
"""The only names a resume header may give its optimizer file."""


def save_resume_state(
    directory: str | Path,
    *,
    fingerprint: str,
    step: int,
    tensors: Mapping[str, Tensor],
    optimizer: Mapping[str, Any],
    rows: list[tuple[int, str, float]],
    extra: Mapping[str, Any] | None = None,
) -> None:
    """Write the resumable state of a run at ``step`` (atomically replacing the previous one)."""
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    optimizer_name = f"optimizer-{step}.pt"
    buffer = io.BytesIO()  # as in save_checkpoint: torch.save's own write errors are RuntimeErrors
    torch.save(dict(optimizer), buffer)
    atomic_write_bytes(root / optimizer_name, buffer.getvalue())
    header = {
        "fingerprint": fingerprint,
        "step": step,
        "optimizer_file": optimizer_name,
        "rows": rows,
        "extra": dict(extra or {}),
        "schema_version": CHECKPOINT_SCHEMA_VERSION,
    }
    atomic_write_bytes(root / STATE_FILE, save(dict(tensors), metadata={METADATA_KEY: json.dumps(header, sort_keys=True)}))
    for old in root.glob("optimizer-*.pt"):
        if old.name != optimizer_name:
            old.unlink(missing_ok=True)


def load_resume_state(directory: str | Path, *, fingerprint: str) -> ResumeState | None:
    """The saved state of this run, or None when there is none.

    Raises:
        CrowdlensError: the state belongs to another run (config, seed, data or parents differ)
            or is unreadable.
    """
    root = Path(directory)
    state_file = root / STATE_FILE
    if not state_file.is_file():
        return None
    unreadable = f"the resume state in {root} is unreadable; delete it or run without --resume"
    try:
        with safe_open(str(state_file), framework="pt") as handle:
            header = json.loads((handle.metadata() or {})[METADATA_KEY])
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, KeyError, ValueError, RuntimeError) as error:
        raise CrowdlensError(unreadable) from error
    if not isinstance(header, dict):
        raise CrowdlensError(unreadable)
    if header.get("fingerprint") != fingerprint or header.get("schema_version") != CHECKPOINT_SCHEMA_VERSION:
        raise CrowdlensError(
            f"the resume state in {root} belongs to another run (config, seed, data or parents differ); delete it or run without --resume"
        )
    # The header names a file of this directory only: never a path (absolute or ../) read from a file.
    optimizer_file = header.get("optimizer_file")
    if not isinstance(optimizer_file, str) or OPTIMIZER_FILE.fullmatch(optimizer_file) is None:
        raise CrowdlensError(f"the resume state in {root} names an optimizer file outside it; delete it or run without --resume")
    try:
        optimizer = torch.load(root / optimizer_file, weights_only=True)
    except (OSError, ValueError, RuntimeError, pickle.UnpicklingError) as error:  # weights_only refuses any pickled object
        raise CrowdlensError(unreadable) from error
    rows = [(int(s), str(n), float(v)) for s, n, v in header["rows"]]
    return ResumeState(step=int(header["step"]), tensors=tensors, optimizer=optimizer, rows=rows, extra=header["extra"])


def clear_resume_state(directory: str | Path) -> None:
    """Remove a run's resume directory (after the final checkpoint is written)."""
    shutil.rmtree(directory, ignore_errors=True)
