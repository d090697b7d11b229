"""CQL: the loss by hand, learning a known best action, the conservative term, resume, ensembles."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from fakes import synthetic_transitions

from crowdlens.config import CQLConfig
from crowdlens.data.transitions import TransitionArrays
from crowdlens.errors import CrowdlensError
from crowdlens.train.artifacts import load_ensemble, load_policy
from crowdlens.train.checkpoint import METADATA_KEY, read_checkpoint
from crowdlens.train.cql import cql_loss, train_ensemble, train_policy
from crowdlens.train.features import dataset_q_values, transition_tensors
from crowdlens.train.loop import RESUME_DIR

TINY = CQLConfig(
    n_steps=60,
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
GOOD, BAD = 5, 40
QUIET = {"progress": False, "threads": 1}


def bandit(n: int, seed: int) -> TransitionArrays:
    """One-step episodes: action GOOD earns 1, action BAD earns 0; every other action is absent."""
    rng = np.random.default_rng(seed)
    robot = np.zeros((n, 9), dtype=np.float32)
    robot[:, :2] = rng.uniform(-3, 3, (n, 2))
    robot[:, 4], robot[:, 7] = 0.3, 1.0
    # Goals straight along +x: the goal frame is the world frame, so action indices coincide.
    robot[:, 5] = robot[:, 0] + rng.uniform(1, 3, n)
    robot[:, 6] = robot[:, 1]
    humans = np.concatenate([rng.uniform(-3, 3, (n, 2, 4)), np.full((n, 2, 1), 0.3)], axis=-1).astype(np.float32)
    action = np.where(np.arange(n) % 2 == 0, GOOD, BAD).astype(np.int64)
    return TransitionArrays(
        robot=robot,
        humans=humans,
        human_mask=np.ones((n, 2), bool),
        action=action,
        reward=(action == GOOD).astype(np.float32),
        next_robot=robot.copy(),
        next_humans=humans.copy(),
        next_human_mask=np.ones((n, 2), bool),
        terminal=np.ones(n, bool),
        timeout=np.zeros(n, bool),
        episode=np.arange(n, dtype=np.int64),
        step=np.zeros(n, dtype=np.int64),
        dt=0.25,
    )


def test_cql_loss_by_hand() -> None:
    q = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], requires_grad=True)
    action = torch.tensor([2, 0])
    target = torch.tensor([3.5, 2.0])
    terms = cql_loss(q, action, target, alpha=0.5, huber_delta=1.0)
    lse = torch.logsumexp(q.detach(), dim=1)
    gap = float(((lse - torch.tensor([3.0, 0.0])).mean()))
    td = (0.5 * 0.5**2 + (2.0 - 0.5)) / 2  # Huber: quadratic below 1, linear above
    assert float(terms.td_loss.detach()) == pytest.approx(td)
    assert float(terms.gap.detach()) == pytest.approx(gap)
    assert float(terms.loss.detach()) == pytest.approx(td + 0.5 * gap)
    terms.loss.backward()
    assert q.grad is not None
    # The conservative gradient lowers every non-data action.
    assert torch.all(q.grad[0, :2] > 0) and torch.all(q.grad[1, 1:] > 0)


@pytest.mark.parametrize("encoder", ["sarl", "gcn"])
def test_greedy_policy_picks_the_known_best_action(tmp_path: Path, encoder: str) -> None:
    data = bandit(256, seed=0)
    cfg = dataclasses.replace(TINY, n_steps=300, lr=3e-3, batch_size=64, checkpoint_every=100)
    result = train_policy(data, cfg, encoder=encoder, seed=0, out_dir=tmp_path, dataset_hashes={}, **QUIET)
    net = load_policy(result.checkpoint).net
    tensors = transition_tensors(data, cfg.gamma)
    q = dataset_q_values(net, tensors.obs, tensors.mask)
    assert (q.argmax(dim=1) == GOOD).float().mean() > 0.95
    assert float(q[:, GOOD].mean()) == pytest.approx(1.0, abs=0.15)


def test_conservative_term_lowers_absent_actions(tmp_path: Path) -> None:
    data = bandit(256, seed=1)
    tensors = transition_tensors(data, 0.9)
    absent = torch.ones(81, dtype=torch.bool)
    absent[[GOOD, BAD]] = False
    means = {}
    for alpha in (0.0, 0.1):
        cfg = dataclasses.replace(TINY, alpha=alpha, n_steps=300, lr=3e-3, batch_size=64, checkpoint_every=100)
        result = train_policy(data, cfg, encoder="sarl", seed=0, out_dir=tmp_path / f"a{alpha}", dataset_hashes={}, **QUIET)
        q = dataset_q_values(load_policy(result.checkpoint).net, tensors.obs, tensors.mask)
        means[alpha] = float(q[:, absent].mean())
    assert means[0.1] < means[0.0] - 0.1


class Interrupt(Exception):
    pass


class InterruptAt:
    """A sink that raises when the run reaches ``step`` (simulates Ctrl-C)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        if step >= self.step:
            raise Interrupt

    def close(self) -> None:
        return None


def test_resume_equals_uninterrupted(tmp_path: Path) -> None:
    data = synthetic_transitions(10, max_steps=20, seed=3)
    full = train_policy(data, TINY, encoder="sarl", seed=4, out_dir=tmp_path / "full", dataset_hashes={"d": "x"}, **QUIET)
    with pytest.raises(Interrupt):
        train_policy(
            data, TINY, encoder="sarl", seed=4, out_dir=tmp_path / "cut", dataset_hashes={"d": "x"}, **QUIET, sinks=[InterruptAt(50)]
        )
    assert (tmp_path / "cut" / RESUME_DIR / "state.safetensors").is_file()
    resumed = train_policy(data, TINY, encoder="sarl", seed=4, out_dir=tmp_path / "cut", dataset_hashes={"d": "x"}, **QUIET, resume=True)
    a, b = read_checkpoint(full.checkpoint), read_checkpoint(resumed.checkpoint)
    assert a.tensors.keys() == b.tensors.keys()
    assert all(torch.equal(a.tensors[k], b.tensors[k]) for k in a.tensors)
    assert pl.read_parquet(full.metrics_path).equals(pl.read_parquet(resumed.metrics_path))
    assert not (tmp_path / "cut" / RESUME_DIR).exists()
    assert resumed.recording_path.stat().st_size > 0


def test_resume_refuses_state_of_another_run(tmp_path: Path) -> None:

    data = synthetic_transitions(10, max_steps=20, seed=3)
    with pytest.raises(Interrupt):
        train_policy(data, TINY, encoder="sarl", seed=4, out_dir=tmp_path, dataset_hashes={}, **QUIET, sinks=[InterruptAt(30)])
    with pytest.raises(CrowdlensError, match="another run"):
        train_policy(
            data, dataclasses.replace(TINY, alpha=1.0), encoder="sarl", seed=4, out_dir=tmp_path, dataset_hashes={}, **QUIET, resume=True
        )


# The planted pickle is meant to reach torch's weights_only unpickler, which warns about its protocol before refusing it.
@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
def test_resume_never_follows_a_path_or_unpickles(tmp_path: Path) -> None:
    import json
    import pickle

    from safetensors import safe_open
    from safetensors.torch import save_file

    data = synthetic_transitions(10, max_steps=20, seed=3)
    with pytest.raises(Interrupt):
        train_policy(data, TINY, encoder="sarl", seed=4, out_dir=tmp_path, dataset_hashes={}, **QUIET, sinks=[InterruptAt(50)])
    state = tmp_path / RESUME_DIR / "state.safetensors"
    with safe_open(str(state), framework="pt") as handle:
        meta = dict(handle.metadata())
        tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    header = json.loads(meta[METADATA_KEY])
    outside = tmp_path / "elsewhere.pt"
    torch.save({}, outside)
    for name in (str(outside), "../elsewhere.pt"):
        save_file(tensors, str(state), metadata={**meta, METADATA_KEY: json.dumps({**header, "optimizer_file": name})})
        with pytest.raises(CrowdlensError, match="outside"):
            train_policy(data, TINY, encoder="sarl", seed=4, out_dir=tmp_path, dataset_hashes={}, **QUIET, resume=True)
    save_file(tensors, str(state), metadata={**meta, METADATA_KEY: "[1]"})  # JSON, but no header
    with pytest.raises(CrowdlensError, match="unreadable"):
        train_policy(data, TINY, encoder="sarl", seed=4, out_dir=tmp_path, dataset_hashes={}, **QUIET, resume=True)
    # A pickle planted as the optimizer file is refused by weights_only, as a one-line error.
    save_file(tensors, str(state), metadata=meta)
    (tmp_path / RESUME_DIR / header["optimizer_file"]).write_bytes(pickle.dumps(Interrupt()))
    with pytest.raises(CrowdlensError, match="unreadable"):
        train_policy(data, TINY, encoder="sarl", seed=4, out_dir=tmp_path, dataset_hashes={}, **QUIET, resume=True)


def test_ensemble_members_are_the_policies_of_their_seeds(tmp_path: Path) -> None:
    data = synthetic_transitions(10, max_steps=20, seed=5)
    cfg = dataclasses.replace(TINY, n_steps=20)
    result = train_ensemble(data, cfg, encoder="sarl", seed=7, members=2, out_dir=tmp_path / "ens", dataset_hashes={}, **QUIET)
    single = train_policy(data, cfg, encoder="sarl", seed=8, out_dir=tmp_path / "single", dataset_hashes={}, **QUIET)
    ensemble = load_ensemble(result.checkpoint)
    assert ensemble.seeds == (7, 8)
    tensors = transition_tensors(data, cfg.gamma)
    q0, q1 = (dataset_q_values(m, tensors.obs, tensors.mask) for m in ensemble.members)
    assert not torch.equal(q0, q1)
    torch.testing.assert_close(q1, dataset_q_values(load_policy(single.checkpoint).net, tensors.obs, tensors.mask))
    # The stored novelty quantiles rise from the minimum to the maximum over the training states.
    quantiles = ensemble.meta.novelty_quantiles
    assert len(quantiles) == 101 and list(quantiles) == sorted(quantiles)
    assert ensemble.novelty_threshold(0.5) == pytest.approx(quantiles[50])
    # A rerun is deterministic: the same file.
    again = train_ensemble(data, cfg, encoder="sarl", seed=7, members=2, out_dir=tmp_path / "again", dataset_hashes={}, **QUIET)
    assert again.sha256 == result.sha256


def test_an_ensemble_takes_a_trained_policy_as_member_0_and_trains_the_rest(tmp_path: Path) -> None:
    data = synthetic_transitions(10, max_steps=20, seed=5)
    cfg = dataclasses.replace(TINY, n_steps=20)
    hashes = {"d.mcap": "ab" * 32}
    policy = train_policy(data, cfg, encoder="sarl", seed=3, out_dir=tmp_path / "policy", dataset_hashes=hashes, **QUIET)
    kw = {"encoder": "sarl", "members": 3, "dataset_hashes": hashes, **QUIET}
    reused = train_ensemble(data, cfg, seed=7, out_dir=tmp_path / "reused", first_member=policy.checkpoint, **kw)
    fresh = train_ensemble(data, cfg, seed=7, out_dir=tmp_path / "fresh", **{**kw, "members": 2})
    ensemble = load_ensemble(reused.checkpoint)
    assert ensemble.seeds == (3, 7, 8)
    # Member 0 is the policy's weights as they are; members 1, 2 are what an ensemble of seeds 7, 8 trains.
    ours, theirs, alone = (read_checkpoint(r.checkpoint).tensors for r in (reused, fresh, policy))
    for name, tensor in alone.items():
        assert torch.equal(ours[name.replace("q.", "member0.", 1)], tensor)
    for k in (0, 1):
        for name, tensor in theirs.items():
            if name.startswith(f"member{k}."):
                assert torch.equal(ours[name.replace(f"member{k}.", f"member{k + 1}.", 1)], tensor)
    assert ensemble.meta.parents["member0"].sha256 == policy.sha256
    # A policy trained otherwise is refused in one line: other hyperparameters, data or encoder.
    with pytest.raises(CrowdlensError, match="other hyperparameters than this ensemble"):
        train_ensemble(data, dataclasses.replace(cfg, alpha=0.5), seed=7, out_dir=tmp_path / "a", first_member=policy.checkpoint, **kw)
    with pytest.raises(CrowdlensError, match="other datasets than this ensemble"):
        train_ensemble(data, cfg, seed=7, out_dir=tmp_path / "b", first_member=policy.checkpoint, **{**kw, "dataset_hashes": {}})
    with pytest.raises(CrowdlensError, match="other encoder than this ensemble .a sarl policy"):
        train_ensemble(data, cfg, seed=7, out_dir=tmp_path / "c", first_member=policy.checkpoint, **{**kw, "encoder": "gcn"})


def test_ensemble_members_on_two_threads_equal_the_serial_ones(tmp_path: Path) -> None:
    data = synthetic_transitions(8, max_steps=20, seed=6)
    cfg = dataclasses.replace(TINY, n_steps=30)
    one = train_ensemble(
        data, cfg, encoder="sarl", seed=2, members=3, out_dir=tmp_path / "one", dataset_hashes={}, progress=False, threads=1
    )
    two = train_ensemble(
        data, cfg, encoder="sarl", seed=2, members=3, out_dir=tmp_path / "two", dataset_hashes={}, progress=False, threads=2
    )
    a, b = read_checkpoint(one.checkpoint).tensors, read_checkpoint(two.checkpoint).tensors
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert pl.read_parquet(one.metrics_path).equals(pl.read_parquet(two.metrics_path))


def test_ensemble_resume_equals_uninterrupted(tmp_path: Path) -> None:
    data = synthetic_transitions(8, max_steps=20, seed=6)
    full = train_ensemble(data, TINY, encoder="gcn", seed=2, members=2, out_dir=tmp_path / "full", dataset_hashes={}, **QUIET)
    with pytest.raises(Interrupt):
        train_ensemble(
            data, TINY, encoder="gcn", seed=2, members=2, out_dir=tmp_path / "cut", dataset_hashes={}, **QUIET, sinks=[InterruptAt(50)]
        )
    resumed = train_ensemble(
        data, TINY, encoder="gcn", seed=2, members=2, out_dir=tmp_path / "cut", dataset_hashes={}, resume=True, **QUIET
    )
    a, b = read_checkpoint(full.checkpoint).tensors, read_checkpoint(resumed.checkpoint).tensors
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
