"""A checkpoint's file and JSON description, found and read without torch.

``crowdlens.train.checkpoint`` reads whole checkpoints (tensors included, with torch). A driver
that only needs a fact of the description before any work, such as the training episodes' seeds
a sweep checks its test seeds against, reads the safetensors header alone here: a sweep driver
that imported torch only for that would pay its import (1.3–2.9 s on the 2-core machine of
benchmarks/README.md) before the first cell.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from safetensors import SafetensorError, safe_open

from crowdlens.errors import CrowdlensError

METADATA_KEY = "crowdlens/checkpoint"
"""The safetensors metadata key whose value is the checkpoint's JSON description."""


def checkpoint_file(path: str | Path, kind: str | None) -> Path:
    """The ``.safetensors`` file ``path`` names: itself, or ``<kind>.safetensors`` in a training run directory.

    Raises:
        CrowdlensError: a directory without that file (or ``kind`` None), or nothing at ``path``.
    """
    file = Path(path)
    if file.is_dir():
        candidate = file / f"{kind}.safetensors" if kind else None
        if candidate is None or not candidate.is_file():
            raise CrowdlensError(f"{file} is a directory, not a checkpoint; pass the .safetensors file")
        file = candidate
    if not file.is_file():
        raise CrowdlensError(f"no checkpoint at {file}")
    return file


def read_description(path: str | Path, kind: str | None) -> tuple[Path, dict[str, Any]] | None:
    """The file and JSON description of the checkpoint at ``path`` (see :func:`checkpoint_file`), or None if unreadable.

    Nothing is validated beyond "a JSON object": a caller that needs a valid checkpoint reads it
    with ``crowdlens.train.checkpoint.read_checkpoint``, whose errors say what is wrong.
    """
    try:
        file = checkpoint_file(path, kind)
        with safe_open(str(file), framework="numpy") as handle:
            description = json.loads((handle.metadata() or {})[METADATA_KEY])
    except (CrowdlensError, SafetensorError, OSError, KeyError, ValueError):
        return None
    return (file, description) if isinstance(description, dict) else None
