"""Trained models as files: the typed checkpoint description and the loaders evaluation uses.

A checkpoint is one ``.safetensors`` file (``crowdlens.train.checkpoint``) whose JSON header is a
:class:`CheckpointMeta`: the kind, the resolved training config, the model's dimensions, the
datasets (sha256 and episode seeds), the parents (a flow names its policy, an LDM its policy
and flow, by sha256), the seed(s), the step count, the final metrics, the run manifest and the
statistics a model needs at run time (E's mean m and std σ for δ = m + kσ, the LDM's label
clip, the ensemble's novelty quantiles). Loaders rebuild each model from that description and
refuse a file that does not fit: another kind, another schema version, a flow or LDM built on
another policy. Nothing is ever unpickled.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from crowdlens.config import CQLConfig, FlowConfig, LDMConfig, config_hash, from_dict
from crowdlens.errors import CrowdlensError
from crowdlens.models.build import build_flow, build_ldm, build_q_network
from crowdlens.models.flow import LatentFlow
from crowdlens.models.ldm import LDMNetwork
from crowdlens.models.q_network import QNetwork
from crowdlens.train.checkpoint import Checkpoint, check_kind, load_module_tensors, read_checkpoint

MAX_DIM = 4096
"""Largest network width a checkpoint may declare (refused above: a corrupt or hostile file)."""


# --------------------------------------------------------------------------- statistics


@dataclass(frozen=True, slots=True)
class EnergyStats:
    """Statistics of E = −log p(h, a) over the flow's training pairs (nats).

    Attributes:
        m: mean of E (the paper's m).
        sigma: std of E (the paper's σ).
        e_min: smallest E.
        e_max: largest E.
    """

    m: float
    sigma: float
    e_min: float
    e_max: float

    def threshold(self, k: float) -> float:
        """δ = m + kσ (nats), the paper's LDM threshold (§V.B); the one place it is computed."""
        return self.m + k * self.sigma

    @staticmethod
    def of(energies: Tensor) -> EnergyStats:
        """The statistics of a (M,) tensor of energies."""
        values = energies.to(torch.float64)
        return EnergyStats(
            m=float(values.mean()),
            sigma=float(values.std(correction=0)),
            e_min=float(values.min()),
            e_max=float(values.max()),
        )


# --------------------------------------------------------------------------- the description


@dataclass(frozen=True, kw_only=True, slots=True)
class ModelDims:
    """Sizes a loader needs to rebuild the network before loading its weights."""

    n_actions: int
    latent_dim: int
    encoder: str | None = None
    """The policy's encoder (``sarl``, ``gcn``); flows and LDMs name their policy's."""
    self_dim: int | None = None
    """Policies only: robot features per ego row."""
    human_dim: int | None = None
    """Policies only: human features per ego row."""


@dataclass(frozen=True, kw_only=True, slots=True)
class Parent:
    """How a checkpoint names a checkpoint it was built on."""

    kind: str
    sha256: str
    file: str


@dataclass(frozen=True, kw_only=True, slots=True)
class Member:
    """One policy of an ensemble checkpoint (weights under the prefix ``member<k>.``)."""

    seed: int
    final_metrics: Mapping[str, float]


@dataclass(frozen=True, kw_only=True, slots=True)
class CheckpointMeta:
    """The JSON description of a checkpoint (schema ``crowdlens.train.checkpoint.CHECKPOINT_SCHEMA_VERSION``).

    Attributes:
        kind: ``policy``, ``ensemble``, ``flow`` or ``ldm``.
        config: the resolved training config (``CQLConfig`` / ``FlowConfig`` / ``LDMConfig`` as a dict).
        config_hash: its hash.
        model: the network's dimensions.
        seed: the training seed (an ensemble: its first member's).
        steps: gradient steps run.
        datasets: dataset file name → sha256.
        dataset_episode_seeds: the training episodes' seeds as merged half-open ranges, so an
            evaluation can refuse test seeds the model was trained on.
        dataset_environments: dataset file name → the simulator config (``SimConfig`` as a dict)
            its episodes were generated in, so an evaluation can say when it runs elsewhere;
            empty in checkpoints written before crowdlens recorded it.
        parents: role (``policy``, ``flow``) → the parent checkpoint.
        final_metrics: diagnostics at the end of training.
        manifest: the run's provenance (``crowdlens.provenance.build_manifest``).
        energy: flows and LDMs: m, σ and range of E over the flow's training pairs.
        label_clip: LDMs: (E_lo, E_hi) applied to the labels.
        heldout_episodes: flows: the episode ids held out for the NLL.
        best_step: flows: the step of the kept (best held-out) state.
        members: ensembles: the members, in weight-prefix order.
        novelty_quantiles: ensembles: novelty quantiles q = 0, 0.01, …, 1 over the training
            states (ESM-NE thresholds given as a quantile read them).
    """

    kind: str
    config: Mapping[str, Any]
    config_hash: str
    model: ModelDims
    seed: int
    steps: int
    datasets: Mapping[str, str]
    dataset_episode_seeds: tuple[tuple[int, int], ...]
    dataset_environments: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    parents: Mapping[str, Parent] = field(default_factory=dict)
    final_metrics: Mapping[str, float] = field(default_factory=dict)
    manifest: Mapping[str, Any] = field(default_factory=dict)
    energy: EnergyStats | None = None
    label_clip: tuple[float, float] | None = None
    heldout_episodes: tuple[int, ...] = ()
    best_step: int | None = None
    members: tuple[Member, ...] = ()
    novelty_quantiles: tuple[float, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The description as JSON-ready values (``crowdlens.train.checkpoint.save_checkpoint`` adds the versions)."""
        return dataclasses.asdict(self)

    @staticmethod
    def from_json(data: Mapping[str, Any], path: Path) -> CheckpointMeta:
        """Parse and check a checkpoint's JSON header.

        Raises:
            CrowdlensError: a missing or malformed field, or a size outside sane limits.
        """
        try:
            model = ModelDims(**data["model"])
            for name in ("n_actions", "latent_dim", "self_dim", "human_dim"):
                value = getattr(model, name)
                if value is not None and not (isinstance(value, int) and 1 <= value <= MAX_DIM):
                    raise ValueError(f"model.{name} = {value!r} is outside [1, {MAX_DIM}]")
            energy = EnergyStats(**data["energy"]) if data.get("energy") is not None else None
            if energy is not None and not all(math.isfinite(v) for v in dataclasses.astuple(energy)):
                raise ValueError("non-finite energy statistics")
            clip = data.get("label_clip")
            return CheckpointMeta(
                kind=str(data["kind"]),
                config=dict(data["config"]),
                config_hash=str(data["config_hash"]),
                model=model,
                seed=int(data["seed"]),
                steps=int(data["steps"]),
                datasets={str(k): str(v) for k, v in data["datasets"].items()},
                dataset_episode_seeds=tuple((int(a), int(b)) for a, b in data["dataset_episode_seeds"]),
                dataset_environments={str(k): dict(v) for k, v in data.get("dataset_environments", {}).items()},
                parents={str(role): Parent(**p) for role, p in data.get("parents", {}).items()},
                final_metrics={str(k): float(v) for k, v in data.get("final_metrics", {}).items()},
                manifest=dict(data.get("manifest", {})),
                energy=energy,
                label_clip=None if clip is None else (float(clip[0]), float(clip[1])),
                heldout_episodes=tuple(int(e) for e in data.get("heldout_episodes", ())),
                best_step=None if data.get("best_step") is None else int(data["best_step"]),
                members=tuple(Member(seed=int(m["seed"]), final_metrics=dict(m["final_metrics"])) for m in data.get("members", ())),
                novelty_quantiles=tuple(float(q) for q in data.get("novelty_quantiles", ())),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise CrowdlensError(f"{path}: the checkpoint description is malformed ({error}); retrain it") from None


def parent_of(ckpt: Checkpoint) -> Parent:
    """How a child checkpoint names ``ckpt``."""
    return Parent(kind=ckpt.kind, sha256=ckpt.sha256, file=ckpt.path.name)


def describe(ckpt: Checkpoint) -> CheckpointMeta:
    """The typed description of a checkpoint read from disk."""
    return CheckpointMeta.from_json(ckpt.meta, ckpt.path)


def trained_otherwise(meta: CheckpointMeta, cfg: Any, *, encoder: str, datasets: Mapping[str, str]) -> str | None:
    """What a checkpoint's training did otherwise than ``cfg`` on ``datasets`` with ``encoder``:
    ``hyperparameters``, ``encoder`` or ``datasets``; None if nothing."""
    if meta.config_hash != config_hash(cfg):
        return "hyperparameters"
    if meta.model.encoder != encoder:
        return "encoder"
    if dict(meta.datasets) != dict(datasets):
        return "datasets"
    return None


def require_parent(child: Checkpoint, role: str, parent: Checkpoint) -> None:
    """Refuse ``child`` unless it was built on exactly ``parent`` (its ``role`` parent).

    Raises:
        CrowdlensError: the recorded parent's sha256 differs from the given file's.
    """
    recorded = describe(child).parents.get(role)
    if recorded is None:
        raise CrowdlensError(f"{child.path} records no {role} parent")
    if recorded.sha256 != parent.sha256:
        raise CrowdlensError(
            f"{child.path} was built on {role} {recorded.file} (sha256 {recorded.sha256[:12]}), "
            f"not on {parent.path} (sha256 {parent.sha256[:12]}): retrain it or pass its own {role}"
        )


def _config(cls: type[Any], meta: CheckpointMeta, path: Path) -> Any:
    try:
        return from_dict(cls, meta.config)
    except (KeyError, TypeError, ValueError) as error:
        raise CrowdlensError(f"{path}: the checkpoint's config cannot be rebuilt ({error}); retrain it") from None


def _as_checkpoint(source: str | Path | Checkpoint, kind: str) -> Checkpoint:
    return source if isinstance(source, Checkpoint) else read_checkpoint(source, kind=kind)


# --------------------------------------------------------------------------- loaders


@dataclass(frozen=True, slots=True)
class LoadedPolicy:
    """A policy rebuilt from its checkpoint (in eval mode)."""

    net: QNetwork
    encoder: str
    config: CQLConfig
    meta: CheckpointMeta
    checkpoint: Checkpoint


@dataclass(frozen=True, slots=True)
class LoadedEnsemble:
    """An ensemble rebuilt from its checkpoint (members in eval mode, in seed order)."""

    members: tuple[QNetwork, ...]
    seeds: tuple[int, ...]
    encoder: str
    config: CQLConfig
    meta: CheckpointMeta
    checkpoint: Checkpoint

    def novelty_threshold(self, quantile: float) -> float:
        """The novelty at ``quantile`` of the training states (interpolated between the stored 0.01 steps).

        Raises:
            CrowdlensError: the quantile is outside [0, 1] or the checkpoint stores no quantiles.
        """
        if not 0.0 <= quantile <= 1.0:
            raise CrowdlensError(f"novelty quantile {quantile} is outside [0, 1]")
        values = self.meta.novelty_quantiles
        if not values:
            raise CrowdlensError(f"{self.checkpoint.path} stores no novelty quantiles; retrain the ensemble")
        grid = np.arange(len(values)) / (len(values) - 1)
        return float(np.interp(quantile, grid, values))


@dataclass(frozen=True, slots=True)
class LoadedFlow:
    """A flow rebuilt from its checkpoint (eval mode), with its energy statistics."""

    flow: LatentFlow
    config: FlowConfig
    stats: EnergyStats
    meta: CheckpointMeta
    checkpoint: Checkpoint


@dataclass(frozen=True, slots=True)
class LoadedLDM:
    """An LDM rebuilt from its checkpoint (eval mode), with the threshold statistics."""

    net: LDMNetwork
    config: LDMConfig
    stats: EnergyStats
    label_clip: tuple[float, float]
    meta: CheckpointMeta
    checkpoint: Checkpoint


def _q_network(ckpt: Checkpoint, meta: CheckpointMeta, cfg: CQLConfig, prefix: str) -> QNetwork:
    dims = meta.model
    if dims.encoder is None or dims.self_dim is None or dims.human_dim is None:
        raise CrowdlensError(f"{ckpt.path}: the checkpoint does not describe a policy network; retrain it")
    net = build_q_network(dims.encoder, cfg, self_dim=dims.self_dim, human_dim=dims.human_dim, n_actions=dims.n_actions)
    load_module_tensors(net, ckpt.tensors, prefix)
    return net.eval()


def policy_from_checkpoint(ckpt: Checkpoint) -> LoadedPolicy:
    """Rebuild the policy of an already read ``policy`` checkpoint."""
    check_kind(ckpt.path, expected="policy", found=ckpt.kind)
    meta = describe(ckpt)
    cfg = _config(CQLConfig, meta, ckpt.path)
    net = _q_network(ckpt, meta, cfg, "q.")
    assert meta.model.encoder is not None
    return LoadedPolicy(net=net, encoder=meta.model.encoder, config=cfg, meta=meta, checkpoint=ckpt)


def load_policy(path: str | Path | Checkpoint) -> LoadedPolicy:
    """Read a ``policy`` checkpoint (file or run directory) and rebuild its network."""
    return policy_from_checkpoint(_as_checkpoint(path, "policy"))


def load_ensemble(path: str | Path | Checkpoint) -> LoadedEnsemble:
    """Read an ``ensemble`` checkpoint (file or run directory) and rebuild its members."""
    ckpt = _as_checkpoint(path, "ensemble")
    meta = describe(ckpt)
    cfg = _config(CQLConfig, meta, ckpt.path)
    if not meta.members:
        raise CrowdlensError(f"{ckpt.path}: the ensemble lists no members; retrain it")
    members = tuple(_q_network(ckpt, meta, cfg, f"member{k}.") for k in range(len(meta.members)))
    assert meta.model.encoder is not None
    return LoadedEnsemble(
        members=members,
        seeds=tuple(m.seed for m in meta.members),
        encoder=meta.model.encoder,
        config=cfg,
        meta=meta,
        checkpoint=ckpt,
    )


def load_flow(path: str | Path | Checkpoint, *, policy: str | Path | Checkpoint) -> LoadedFlow:
    """Read a ``flow`` checkpoint and rebuild it; refuse it unless built on ``policy``.

    Raises:
        CrowdlensError: not a flow checkpoint, or another policy was its parent.
    """
    ckpt = _as_checkpoint(path, "flow")
    require_parent(ckpt, "policy", _as_checkpoint(policy, "policy"))
    meta = describe(ckpt)
    cfg = _config(FlowConfig, meta, ckpt.path)
    if meta.energy is None:
        raise CrowdlensError(f"{ckpt.path}: the flow stores no energy statistics; retrain it")
    flow = build_flow(meta.model.latent_dim, cfg, meta.model.n_actions)
    load_module_tensors(flow, ckpt.tensors, "flow.")
    return LoadedFlow(flow=flow.eval(), config=cfg, stats=meta.energy, meta=meta, checkpoint=ckpt)


def load_ldm(path: str | Path | Checkpoint, *, policy: str | Path | Checkpoint, flow: str | Path | Checkpoint | None = None) -> LoadedLDM:
    """Read an ``ldm`` checkpoint and rebuild it; refuse it unless built on ``policy`` (and ``flow``).

    Raises:
        CrowdlensError: not an LDM checkpoint, or built on another policy or flow.
    """
    ckpt = _as_checkpoint(path, "ldm")
    require_parent(ckpt, "policy", _as_checkpoint(policy, "policy"))
    if flow is not None:
        require_parent(ckpt, "flow", _as_checkpoint(flow, "flow"))
    meta = describe(ckpt)
    cfg = _config(LDMConfig, meta, ckpt.path)
    if meta.energy is None or meta.label_clip is None:
        raise CrowdlensError(f"{ckpt.path}: the LDM stores no threshold statistics; retrain it")
    net = build_ldm(meta.model.latent_dim, cfg, meta.model.n_actions)
    load_module_tensors(net, ckpt.tensors, "ldm.")
    return LoadedLDM(net=net.eval(), config=cfg, stats=meta.energy, label_clip=meta.label_clip, meta=meta, checkpoint=ckpt)
