"""House rules that keep the architecture honest: import direction, no global RNGs, no prints."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "crowdlens"
LAYERS = ["config", "sim", "data", "models", "train", "eval", "viz", "protocol", "report", "experiments"]
BASE = {"config", "errors", "seeding", "provenance", "locks", "rrd"}
# What each subpackage may import from crowdlens (imports flow one way:
# cli → experiments → report → protocol / viz → eval → train → models / data → sim → config).
ALLOWED = {
    "config": {"config", "errors"},
    "sim": {"sim"} | BASE,
    "data": {"data", "sim", "gym"} | BASE,  # gym: the Gymnasium adapter over sim, the env a Minari export names
    "models": {"models", "sim"} | BASE,  # sim.observe / sim.actions only: the input layout (checked below)
    "train": {"train", "models", "data", "sim"} | BASE,
    "eval": {"eval", "train", "models", "data", "sim"} | BASE,
    "viz": {"viz", "eval", "train", "models", "data", "sim"} | BASE,
    "protocol": {"protocol", "eval"} | BASE,
    "report": {"report", "protocol", "viz", "eval"} | BASE,
    "experiments": {"experiments", "report", "protocol", "viz", "eval", "train", "models", "data", "sim"} | BASE,
}
MODELS_MAY_USE = {"crowdlens.sim.observe", "crowdlens.sim.actions"}
EVAL_MAY_USE_FROM_TRAIN = {"crowdlens.train.artifacts", "crowdlens.train.checkpoint"}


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
                if name.startswith("crowdlens.sim"):
                    assert name in MODELS_MAY_USE, f"{path} imports {name}"
            if layer == "eval" and name.startswith("crowdlens.train"):
                # evaluation loads models through the loaders, never through a trainer
                assert name in EVAL_MAY_USE_FROM_TRAIN, f"{path} imports {name}"
            if layer == "config":
                assert name.split(".")[0] not in {"torch", "numpy", "numba", "polars"}, f"{path} imports {name}"


def test_only_cli_imports_typer():
    for path in PACKAGE.rglob("*.py"):
        if path.name == "cli.py" and path.parent == PACKAGE:
            continue
        assert "typer" not in {n.split(".")[0] for n in _imports(path)}, path


def test_cli_options_only_override():
    # Every default has one home (crowdlens.config): an option left out is None and leaves the
    # config's value; a flag is off unless given.
    import typer

    from crowdlens.cli import app

    def options(command, path):
        for name, sub in getattr(command, "commands", {}).items():
            yield from options(sub, [*path, name])
        for param in command.params:
            yield " ".join(path), param

    restated = [
        f"{where} --{param.name}={param.default!r}"
        for where, param in options(typer.main.get_command(app), [])
        if param.default not in (None, False, ()) and not getattr(param, "is_flag", False)
    ]
    assert restated == []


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


def test_state_columns_are_read_by_name():
    """Robot / human state columns go through ``crowdlens.sim.observe``'s accessors, not raw indices."""
    raw = re.compile(r"(robot|humans)\[[^\]]*(:|\.\.\.), *\d")
    for path in PACKAGE.rglob("*.py"):
        if path.name == "observe.py":
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            assert not raw.search(line), f"{path.relative_to(PACKAGE)}:{number}: {line.strip()}"


def test_the_package_holds_no_test_fakes():
    for path in PACKAGE.rglob("*.py"):
        assert "synthetic_transitions" not in path.read_text(), path


def test_a_rule_based_sweep_never_imports_torch(tmp_path):
    # torch costs ~2 s per process: a sweep of rule-based cells, and each of its workers, does without it
    code = (
        "import sys\n"
        "from crowdlens.config import EvalConfig\n"
        "from crowdlens.eval.methods import CheckpointPaths, method_spec\n"
        "from crowdlens.experiments.sweep import grid, run_sweep\n"
        "from crowdlens.experiments.calibrate import read_calibration\n"
        "methods = [method_spec('force'), method_spec('orca')]\n"
        "cells = grid(EvalConfig(episodes=2, record='none'), methods=methods, scenarios=['circle'], humans=[2])\n"
        f"run_sweep(cells, CheckpointPaths(), {str(tmp_path / 'grid')!r})\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "grid" / "orca_circle2" / "episodes.parquet").is_file()


def test_a_train_command_refuses_a_missing_dataset_before_importing_torch(tmp_path):
    # torch costs seconds to import; a mistyped --dataset is told in a fraction of that
    argv = ["crowdlens", "train", "policy", "--dataset", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "out")]
    code = (
        "import sys\n"
        "from crowdlens import cli\n"
        f"sys.argv = {argv!r}\n"
        "try:\n"
        "    cli.main()\n"
        "except SystemExit as exit:\n"
        "    assert exit.code == 2, exit.code\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "missing.mcap: no such file" in proc.stderr
    assert not (tmp_path / "out").exists()
