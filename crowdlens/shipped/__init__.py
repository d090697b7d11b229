"""The models that ship with crowdlens: a fresh install evaluates every method without training.

The directory holds the reproduction's training-seed-0 SARL policy, its ensemble, its LDM and
the calibration files of the gated methods, with ``manifest.json`` naming each file's role,
sha256, size, the dataset it was trained on and the command that made it
(``python -m crowdlens.shipped.build`` assembles it from a run directory). ``evaluate`` and
``sweep`` use them when no checkpoint is given; ``crowdlens models`` lists them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from crowdlens.errors import CrowdlensError

MANIFEST = "manifest.json"
MAX_SHIPPED_BYTES = 10 * 2**20
"""The package's budget for shipped models (10 MiB)."""


@dataclass(frozen=True, slots=True)
class ShippedFile:
    """One shipped file.

    Attributes:
        name: file name in the shipped directory.
        role: ``policy``, ``ldm``, ``ensemble`` or ``calibration``.
        sha256: its hash.
        bytes: its size.
        command: the ``crowdlens`` command that made it.
        method: the calibrated method (calibration files only).
    """

    name: str
    role: str
    sha256: str
    bytes: int
    command: str
    method: str | None = None

    @property
    def path(self) -> Path:
        return shipped_dir() / self.name


@dataclass(frozen=True, slots=True)
class ShippedModels:
    """The manifest: the files and the dataset they were trained on."""

    files: tuple[ShippedFile, ...]
    dataset: dict[str, Any]
    """The dataset's file name, sha256 and the command that generated it."""
    crowdlens_version: str

    def path(self, role: str) -> Path | None:
        """The shipped checkpoint of a role (None if none ships)."""
        return next((f.path for f in self.files if f.role == role), None)

    def calibration(self, method: str) -> Path | None:
        """The shipped calibration file of a method (None if none ships)."""
        return next((f.path for f in self.files if f.role == "calibration" and f.method == method), None)


def shipped_dir() -> Path:
    """The directory of the shipped files inside the installed package."""
    return Path(str(resources.files(__name__)))


def shipped_models() -> ShippedModels:
    """Read the shipped manifest.

    Raises:
        CrowdlensError: the installation has no shipped models (or a damaged manifest).
    """
    path = shipped_dir() / MANIFEST
    try:
        data = json.loads(path.read_text())
        files = tuple(ShippedFile(**entry) for entry in data["files"])
        return ShippedModels(files=files, dataset=dict(data["dataset"]), crowdlens_version=str(data["crowdlens_version"]))
    except FileNotFoundError:
        raise CrowdlensError("this installation ships no models; pass the checkpoints (--policy, --ldm, --ensemble)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CrowdlensError(f"the shipped manifest {path} is damaged ({exc}); reinstall crowdlens") from None


def shipped_dataset_environments() -> dict[str, dict[str, Any]]:
    """sha256 of the shipped models' dataset → its simulator config (``SimConfig`` as a dict), when the
    manifest records it; empty for an installation without shipped models.

    Checkpoints written before crowdlens recorded their training environment name their dataset
    only by hash: for this one dataset the environment is still known.
    """
    try:
        dataset = shipped_models().dataset
    except CrowdlensError:
        return {}
    sim = dataset.get("sim")
    return {str(dataset["sha256"]): dict(sim)} if isinstance(sim, dict) and "sha256" in dataset else {}
