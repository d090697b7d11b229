"""One contract over every method spec: it builds its controller from small checkpoints, evaluates
four episodes, and its manifest names every parameter (defaults included) it ran with."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import polars as pl
import pytest
from fakes import synthetic_transitions, train_tiny_models

from crowdlens.config import EvalConfig, SimConfig, to_dict
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import METHODS, CheckpointPaths, method_from_dict, method_spec
from crowdlens.experiments.evaluate import evaluate

EVAL = EvalConfig(sim=SimConfig(n_humans=3), episodes=4, record="none", ct_samples=1)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> CheckpointPaths:
    tiny = train_tiny_models(
        tmp_path_factory.mktemp("models"), synthetic_transitions(8, n_humans=3, max_steps=20, seed=1), ensemble_seed=10
    )
    return CheckpointPaths(policy=tiny.policy, ldm=tiny.ldm, ensemble=tiny.ensemble)


def _paths_for(name: str, models: CheckpointPaths) -> CheckpointPaths:
    needs = METHODS[name].needs
    return CheckpointPaths(**{role: getattr(models, role) if role in needs else None for role in ("policy", "ldm", "ensemble")})


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_method_evaluates_and_records_its_parameters(name: str, models: CheckpointPaths, tmp_path: Path) -> None:
    spec = method_spec(name)
    outcome = evaluate(spec, EVAL, _paths_for(name, models), tmp_path / name)
    episodes = pl.read_parquet(outcome.out_dir / "episodes.parquet")
    assert episodes.height == 4 and set(episodes["method"]) == {name}
    manifest = json.loads((outcome.out_dir / "manifest.json").read_text())
    recorded = manifest["config"]["method"]
    # every parameter, defaults included (nested gains too), under its own name
    assert recorded == spec.to_dict()
    assert set(recorded) == {"name"} | {f.name for f in dataclasses.fields(spec)}  # type: ignore[arg-type]
    assert method_from_dict(recorded) == spec
    assert manifest["config"]["eval"] == to_dict(EVAL)
    assert set(manifest["inputs"]) == {getattr(models, role).name for role in spec.needs}
    if "ldm" in spec.needs:
        assert manifest["delta"] is not None and manifest["k"] == spec.k  # type: ignore[attr-defined]
    if name == "cql-esm-ne":
        assert manifest["novelty_threshold"] is not None


@pytest.mark.parametrize("name", sorted(METHODS))
def test_a_method_refuses_checkpoints_it_does_not_use_and_needs_its_own(name: str, models: CheckpointPaths, tmp_path: Path) -> None:
    spec = method_spec(name)
    unused = [role for role in ("policy", "ldm", "ensemble") if role not in spec.needs]
    for role in unused:
        paths = dataclasses.replace(_paths_for(name, models), **{role: getattr(models, role)})
        with pytest.raises(CrowdlensError, match=f"takes no --{role}"):
            evaluate(spec, EVAL, paths, tmp_path / f"{name}-{role}")
    for role in spec.needs:
        paths = dataclasses.replace(_paths_for(name, models), **{role: None})
        with pytest.raises(CrowdlensError, match=f"needs --{role}"):
            evaluate(spec, EVAL, paths, tmp_path / f"{name}-no-{role}")
    assert not any(tmp_path.iterdir())


def test_parameters_belong_to_their_method() -> None:
    assert method_spec("cql-ldm", {"k": -1.0}).k == -1.0  # type: ignore[attr-defined]
    with pytest.raises(CrowdlensError, match="method cql takes no --k"):
        method_spec("cql", {"k": -1.0}, option_names={"k": "--k"})
    with pytest.raises(CrowdlensError, match="unknown method"):
        method_spec("sarl")
