"""The policy → flow → LDM pipeline on a tiny dataset: artifacts, checkpoint round trips, refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path

import polars as pl
import pytest
import torch
from fakes import synthetic_transitions
from safetensors.torch import save_file

from crowdlens.config import CQLConfig, FlowConfig, LDMConfig
from crowdlens.data.transitions import TransitionArrays
from crowdlens.errors import CrowdlensError
from crowdlens.train.artifacts import load_flow, load_ldm, load_policy
from crowdlens.train.checkpoint import METADATA_KEY, read_checkpoint, save_checkpoint
from crowdlens.train.cql import train_policy
from crowdlens.train.features import dataset_latents, dataset_q_values, episode_split, transition_tensors
from crowdlens.train.flow import dataset_energies, train_flow
from crowdlens.train.ldm import train_ldm
from crowdlens.train.loop import TrainResult

CQL = CQLConfig(
    n_steps=40,
    batch_size=32,
    log_every=10,
    checkpoint_every=20,
    target_update_interval=10,
    head_dims=(16,),
    sarl_mlp1_dims=(16, 8),
    sarl_mlp2_dims=(8, 4),
    sarl_attention_dims=(8,),
    gcn_embed_dims=(8, 8),
)
FLOW = FlowConfig(num_layers=2, hidden_features=16, context_dim=4, batch_size=64, max_steps=30, eval_every=10, patience=2)
LDM = LDMConfig(hidden_dims=(16,), batch_size=64, warm_start_steps=20, n_steps=40, log_every=10, checkpoint_every=20)
HASHES = {"tiny.mcap": "ab" * 32}
QUIET = {"progress": False, "threads": 1}


@pytest.fixture(scope="module")
def data() -> TransitionArrays:
    return synthetic_transitions(16, max_steps=20, seed=11)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, data: TransitionArrays) -> dict[str, object]:
    root = tmp_path_factory.mktemp("pipeline")
    policy = train_policy(data, CQL, encoder="sarl", seed=0, out_dir=root / "policy", dataset_hashes=HASHES, **QUIET)
    other = train_policy(data, CQL, encoder="gcn", seed=1, out_dir=root / "other", dataset_hashes=HASHES, **QUIET)
    flow = train_flow(policy.checkpoint, data, FLOW, seed=0, out_dir=root / "flow", dataset_hashes=HASHES, **QUIET)
    other_flow = train_flow(other.checkpoint, data, FLOW, seed=0, out_dir=root / "other_flow", dataset_hashes=HASHES, **QUIET)
    ldm = train_ldm(policy.checkpoint, flow.checkpoint, data, LDM, seed=0, out_dir=root / "ldm", dataset_hashes=HASHES, **QUIET)
    return {"root": root, "policy": policy, "other": other, "flow": flow, "other_flow": other_flow, "ldm": ldm}


def test_artifacts_and_metrics(run: dict[str, object]) -> None:
    policy = run["policy"]
    assert isinstance(policy, TrainResult)
    frame = pl.read_parquet(policy.metrics_path)
    assert frame.columns == ["step", "name", "value"]
    names = set(frame["name"])
    for name in ("train/cql/td_loss", "train/cql/cql_term", "train/cql/q_data", "train/cql/logsumexp", "train/cql/gap"):
        assert name in names
    assert frame["step"].max() == CQL.n_steps
    manifest = json.loads(pl.read_parquet_metadata(policy.metrics_path)["crowdlens/manifest"])
    assert manifest["kind"] == "policy" and manifest["inputs"] == HASHES
    assert policy.recording_path.read_bytes()[:4] == b"RRF2"
    meta = read_checkpoint(policy.checkpoint).meta
    assert meta["kind"] == "policy" and meta["model"]["latent_dim"] == 6 + 4 and meta["datasets"] == HASHES
    assert meta["dataset_episode_seeds"] == [[0, 16]]  # synthetic episodes are numbered 0…15
    ldm = run["ldm"]
    shares = {key: v for key, v in ldm.final_metrics.items() if key.startswith("final/ldm/fallback_share_k")}
    assert set(shares) == {f"final/ldm/fallback_share_k{k:+g}" for k in (-1.5, -0.5, 0.0, 0.5)}
    assert all(0.0 <= v <= 1.0 for v in shares.values())
    ldm_names = set(pl.read_parquet(ldm.metrics_path)["name"])
    assert {"train/ldm/td_error", "final/ldm/fallback_share_k-0.5"} <= ldm_names
    for result in (policy, run["flow"], ldm):
        summary = result.summary()
        assert summary["wall_time_s"] >= 0 and "checkpoint" in summary


def test_policy_round_trip_gives_identical_outputs(run: dict[str, object], data: TransitionArrays) -> None:
    policy = run["policy"]
    assert isinstance(policy, TrainResult)
    net = load_policy(policy.checkpoint).net
    tensors = transition_tensors(data, CQL.gamma)
    q = dataset_q_values(net, tensors.obs, tensors.mask)
    q_data = q.gather(1, tensors.action.unsqueeze(1)).squeeze(1)
    assert float(q_data.mean()) == policy.final_metrics["final/q_data"]
    again = dataset_q_values(load_policy(policy.checkpoint.parent).net, tensors.obs, tensors.mask)  # the run dir
    assert torch.equal(q, again)


def test_flow_round_trip_and_split(run: dict[str, object], data: TransitionArrays) -> None:
    policy, flow = run["policy"], run["flow"]
    assert isinstance(policy, TrainResult) and isinstance(flow, TrainResult)
    loaded = load_flow(flow.checkpoint, policy=policy.checkpoint)
    tensors = transition_tensors(data, CQL.gamma)
    latents = dataset_latents(load_policy(policy.checkpoint).net, tensors.obs, tensors.mask)
    energies = dataset_energies(loaded.flow, latents, tensors.action)
    train_mask, held_mask = episode_split(tensors.episode, FLOW.heldout_fraction, seed=0)
    assert float(energies[train_mask].double().mean()) == pytest.approx(loaded.stats.m, rel=1e-6)
    assert list(loaded.meta.heldout_episodes) == sorted(set(tensors.episode[held_mask].tolist()))
    torch.testing.assert_close(loaded.flow.latent_mean, latents[train_mask].mean(dim=0))
    assert math.isfinite(flow.final_metrics["final/flow/heldout_nll"])
    assert loaded.meta.best_step is not None and 0 < loaded.meta.best_step <= flow.steps <= FLOW.max_steps


def test_ldm_round_trip(run: dict[str, object]) -> None:
    ldm, policy, flow = run["ldm"], run["policy"], run["flow"]
    loaded = load_ldm(ldm.checkpoint, policy=policy.checkpoint, flow=flow.checkpoint)
    stats = flow.meta.energy
    assert stats is not None and loaded.stats == stats
    assert loaded.stats.threshold(-0.5) == pytest.approx(stats.m - 0.5 * stats.sigma)
    lo, hi = loaded.label_clip
    assert lo < stats.e_min and hi > stats.e_max


def test_mismatched_parents_are_refused(run: dict[str, object], data: TransitionArrays) -> None:
    policy, other, flow, other_flow = run["policy"], run["other"], run["flow"], run["other_flow"]
    with pytest.raises(CrowdlensError, match="was built on policy"):
        load_flow(flow.checkpoint, policy=other.checkpoint)
    with pytest.raises(CrowdlensError, match="was built on policy"):
        load_ldm(run["ldm"].checkpoint, policy=other.checkpoint)
    with pytest.raises(CrowdlensError, match="was built on flow"):
        load_ldm(run["ldm"].checkpoint, policy=policy.checkpoint, flow=other_flow.checkpoint)
    with pytest.raises(CrowdlensError, match="was built on policy"):
        train_ldm(policy.checkpoint, other_flow.checkpoint, data, LDM, seed=0, out_dir=run["root"] / "bad", dataset_hashes={}, **QUIET)


def test_wrong_kind_schema_and_non_checkpoints_are_refused(run: dict[str, object], tmp_path: Path) -> None:
    policy = run["policy"]
    with pytest.raises(CrowdlensError, match="expected a checkpoint of kind flow, found kind policy"):
        load_flow(policy.checkpoint, policy=policy.checkpoint)
    ckpt = read_checkpoint(policy.checkpoint)
    meta = dict(ckpt.meta, schema_version=999)
    future = tmp_path / "future.safetensors"
    save_file(ckpt.tensors, str(future), metadata={METADATA_KEY: json.dumps(meta)})
    with pytest.raises(CrowdlensError, match="schema version 999"):
        load_policy(future)
    text = tmp_path / "notes.safetensors"
    text.write_text("not a checkpoint")
    with pytest.raises(CrowdlensError, match="not a crowdlens checkpoint"):
        load_policy(text)
    bare = tmp_path / "bare.safetensors"
    save_file({"x": torch.zeros(2)}, str(bare))
    with pytest.raises(CrowdlensError, match="not a crowdlens checkpoint"):
        load_policy(bare)
    with pytest.raises(CrowdlensError, match="is a directory"):
        read_checkpoint(tmp_path)
    with pytest.raises(CrowdlensError, match="no checkpoint"):
        load_policy(tmp_path / "missing.safetensors")
    # A well-formed checkpoint whose weights do not fit its config.
    wrong = tmp_path / "wrong.safetensors"
    save_checkpoint(
        wrong,
        kind="policy",
        tensors={"q.bogus": torch.zeros(1)},
        meta={k: v for k, v in ckpt.meta.items() if k not in ("schema_version", "kind")},
    )
    with pytest.raises(CrowdlensError, match="do not fit"):
        load_policy(wrong)
    # A checkpoint whose weights hold a NaN (a diverged training) is refused, not evaluated.
    poisoned = tmp_path / "nan.safetensors"
    tensors = dict(ckpt.tensors)
    first = next(name for name, tensor in tensors.items() if tensor.is_floating_point())
    tensors[first] = tensors[first].clone().fill_(float("nan"))
    save_file(tensors, str(poisoned), metadata={METADATA_KEY: json.dumps(ckpt.meta)})
    with pytest.raises(CrowdlensError, match="non-finite weights"):
        load_policy(poisoned)
    # Absurd sizes in an edited JSON are refused before any allocation (was: trying to allocate TBs).
    ldm = read_checkpoint(run["ldm"].checkpoint)
    huge = tmp_path / "huge.safetensors"
    config = dict(ldm.meta["config"], hidden_dims=[10_000_000, 10_000_000])
    save_file(ldm.tensors, str(huge), metadata={METADATA_KEY: json.dumps(dict(ldm.meta, config=config))})
    with pytest.raises(CrowdlensError, match="cannot be rebuilt.*widths"):
        load_ldm(huge, policy=policy.checkpoint)


class Stop(Exception):
    pass


class StopAt:
    """A sink that interrupts the run when it reaches ``step``."""

    def __init__(self, step: int) -> None:
        self.step = step

    def write(self, step: int, metrics: object) -> None:
        if step >= self.step:
            raise Stop

    def close(self) -> None:
        return None


def test_flow_resume_equals_uninterrupted(run: dict[str, object], data: TransitionArrays) -> None:
    policy, root = run["policy"], run["root"]
    cfg = FlowConfig(num_layers=2, hidden_features=16, context_dim=4, batch_size=64, max_steps=40, eval_every=10, patience=100)
    kwargs = {"seed": 5, "dataset_hashes": HASHES, **QUIET}
    with pytest.raises(Stop):
        train_flow(policy.checkpoint, data, cfg, out_dir=root / "flow_cut", sinks=[StopAt(30)], **kwargs)
    resumed = train_flow(policy.checkpoint, data, cfg, out_dir=root / "flow_cut", resume=True, **kwargs)
    full = train_flow(policy.checkpoint, data, cfg, out_dir=root / "flow_full", **kwargs)
    a, b = read_checkpoint(full.checkpoint).tensors, read_checkpoint(resumed.checkpoint).tensors
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert pl.read_parquet(full.metrics_path).equals(pl.read_parquet(resumed.metrics_path))
    assert resumed.meta.energy == full.meta.energy


def test_ldm_resume_equals_uninterrupted(run: dict[str, object], data: TransitionArrays) -> None:
    policy, flow, root = run["policy"], run["flow"], run["root"]
    kwargs = {"seed": 3, "dataset_hashes": HASHES, **QUIET}
    with pytest.raises(Stop):
        train_ldm(policy.checkpoint, flow.checkpoint, data, LDM, out_dir=root / "ldm_cut", sinks=[StopAt(50)], **kwargs)
    resumed = train_ldm(policy.checkpoint, flow.checkpoint, data, LDM, out_dir=root / "ldm_cut", resume=True, **kwargs)
    full = train_ldm(policy.checkpoint, flow.checkpoint, data, LDM, out_dir=root / "ldm_full", **kwargs)
    a, b = read_checkpoint(full.checkpoint).tensors, read_checkpoint(resumed.checkpoint).tensors
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert pl.read_parquet(full.metrics_path).equals(pl.read_parquet(resumed.metrics_path))
