"""House rules that keep the architecture honest: import direction, no global RNGs, no prints."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "crowdlens"
LAYERS = ["sim", "data", "models", "train", "eval", "viz", "experiments"]
# What each subpackage may import from crowdlens (imports flow one way:
# cli → experiments → viz → eval → train → models/data → sim).
ALLOWED = {
    "sim": {"sim", "config", "seeding", "provenance"},
    "data": {"data", "sim", "config", "seeding", "provenance"},
    "models": {"models", "config", "provenance"},
    "train": {"train", "models", "data", "sim", "config", "seeding", "provenance"},
    "eval": {"eval", "train", "models", "data", "sim", "config", "seeding", "provenance"},
    "viz": {"viz", "eval", "train", "models", "data", "sim", "config", "seeding", "provenance"},
    "experiments": {"experiments", "viz", "eval", "train", "models", "data", "sim", "config", "seeding", "provenance"},
}


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.append(node.module)
    return names


def _modules(layer: str) -> list[Path]:
    return sorted((PACKAGE / layer).rglob("*.py"))


@pytest.mark.parametrize("layer", LAYERS)
def test_import_direction(layer):
    for path in _modules(layer):
        for name in _imports(path):
            if name.startswith("crowdlens."):
                part = name.split(".")[1]
                assert part in ALLOWED[layer], f"{path.relative_to(PACKAGE)} imports {name}"
            if layer == "sim":
                assert name.split(".")[0] not in {"torch", "rerun", "nflows", "polars", "mcap"}, f"{path} imports {name}"
            if layer == "models":
                assert name.split(".")[0] not in {"rerun", "mcap"}, f"{path} imports {name}"


def test_only_cli_imports_typer():
    for path in PACKAGE.rglob("*.py"):
        if path.name == "cli.py" and path.parent == PACKAGE:
            continue
        assert "typer" not in {n.split(".")[0] for n in _imports(path)}, path


def test_no_global_random_state_and_no_print():
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute):
                # np.random.<fn> other than the Generator / SeedSequence constructors
                if getattr(node.value.value, "id", None) in {"np", "numpy"} and node.value.attr == "random":
                    assert node.attr in {"default_rng", "Generator", "SeedSequence", "PCG64"}, f"{path}: np.random.{node.attr}"
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "print":
                pytest.fail(f"print() in {path}")
