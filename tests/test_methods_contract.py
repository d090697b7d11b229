"""One contract over every method spec: it builds its controller from small checkpoints, evaluates
four episodes, and its manifest names every parameter (defaults included) it ran with."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import polars as pl
import pytest
from fakes import synthetic_transitions

from crowdlens.config import CQLConfig, EvalConfig, FlowConfig, LDMConfig, SimConfig, to_dict
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import METHODS, CheckpointPaths, method_from_dict, method_spec
from crowdlens.experiments.evaluate import evaluate
from crowdlens.train.cql import train_ensemble, train_policy
from crowdlens.train.flow import train_flow
from crowdlens.train.ldm import train_ldm

CQL = CQLConfig(
    n_steps=20, batch_size=16, log_every=10, checkpoint_every=20, target_update_interval=10, head_dims=(16,),
    sarl_mlp1_dims=(16, 8), sarl_mlp2_dims=(8, 4), sarl_attention_dims=(8,),
)  # fmt: skip
FLOW = FlowConfig(num_layers=1, hidden_features=8, context_dim=2, batch_size=32, max_steps=10, eval_every=10)
LDM = LDMConfig(hidden_dims=(8,), batch_size=16, warm_start_steps=10, n_steps=10, log_every=10, checkpoint_every=20)
EVAL = EvalConfig(sim=SimConfig(n_humans=3), episodes=4, record="none", ct_samples=1)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> CheckpointPaths:
    root = tmp_path_factory.mktemp("models")
    data = synthetic_transitions(8, n_humans=3, max_steps=20, seed=1)
    kw = {"dataset_hashes": {"d": "0" * 64}, "progress": False, "threads": 1}
    policy = train_policy(data, CQL, encoder="sarl", seed=0, out_dir=root / "policy", **kw)
    ensemble = train_ensemble(data, CQL, encoder="sarl", seed=10, members=2, out_dir=root / "ensemble", **kw)
    flow = train_flow(policy.checkpoint, data, FLOW, seed=0, out_dir=root / "flow", **kw)
    ldm = train_ldm(policy.checkpoint, flow.checkpoint, data, LDM, seed=0, out_dir=root / "ldm", **kw)
    return CheckpointPaths(policy=policy.checkpoint, ldm=ldm.checkpoint, ensemble=ensemble.checkpoint)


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
