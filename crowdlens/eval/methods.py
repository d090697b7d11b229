"""The evaluated methods, typed: each declares its parameters, the checkpoints it needs, its controller.

=============  ===================  ==================================================================
method         checkpoints          parameters (defaults on the dataclass)
=============  ===================  ==================================================================
``cql``        policy               —
``cql-ldm``    policy, ldm          ``k`` (δ = m + kσ, paper Table I: −0.5) or an absolute
                                    ``delta`` (``crowdlens calibrate``), ``fallback`` gains
``cql-ldm-     policy, ldm          as ``cql-ldm``: the best-Q action with G(h, a) < δ, the
filter``                            fallback only when no action qualifies
``cql-esm``    ensemble             —
``cql-esm-ne`` ensemble             ``novelty_quantile`` or an absolute ``novelty_threshold``,
                                    ``fallback`` gains
``force``      —                    ``social_force`` gains
``orca``       —                    ``safety_space``
=============  ===================  ==================================================================

A spec is a frozen dataclass: its fields are the method's parameters and enter every manifest,
``METHODS`` maps names to specs, and ``load_models`` reads exactly the checkpoints a spec needs.
The CLI, sweeps, the pipeline and the report all go through these specs.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from crowdlens.config import SimConfig, SocialForceParams, from_dict, to_dict
from crowdlens.errors import CrowdlensError

if TYPE_CHECKING:
    from crowdlens.sim.policies import RobotPolicy
    from crowdlens.sim.rollout import Controller
    from crowdlens.train.artifacts import LoadedEnsemble, LoadedLDM, LoadedPolicy
    from crowdlens.train.checkpoint import Checkpoint

# The specs are plain data: importing this module stays light (the CLI reads the defaults for its
# help); the controllers, policies and loaders behind them are imported where they are built.

Role = Literal["policy", "ldm", "ensemble"]
ROLES: tuple[Role, ...] = typing.get_args(Role)


@dataclass(frozen=True, slots=True)
class CheckpointPaths:
    """The checkpoint files given for a run (None where not given)."""

    policy: Path | None = None
    ldm: Path | None = None
    ensemble: Path | None = None

    def files(self) -> list[tuple[str, Path]]:
        """(kind, path) of each checkpoint given."""
        given = {"policy": self.policy, "ldm": self.ldm, "ensemble": self.ensemble}
        return [(kind, path) for kind, path in given.items() if path is not None]


@dataclass(frozen=True, slots=True)
class Models:
    """The loaded models of a method (None where it needs none)."""

    policy: LoadedPolicy | None = None
    ldm: LoadedLDM | None = None
    ensemble: LoadedEnsemble | None = None

    @property
    def checkpoints(self) -> list[Checkpoint]:
        """Every loaded checkpoint (their test-seed overlap and hashes go in the manifest)."""
        loaded = (self.policy, self.ldm, self.ensemble)
        return [m.checkpoint for m in loaded if m is not None]

    @property
    def encoder(self) -> str | None:
        """The policies' encoder (``sarl``, ``gcn``); None for rule-based methods."""
        if self.policy is not None:
            return self.policy.encoder
        return None if self.ensemble is None else self.ensemble.encoder


@dataclass(frozen=True, slots=True)
class Thresholds:
    """A method's detector settings as its tables record them (None where it has none)."""

    k: float | None = None
    """δ = m + kσ coefficient."""
    delta: float | None = None
    """The LDM threshold δ (nats)."""
    novelty_threshold: float | None = None
    """The absolute novelty threshold."""


class MethodSpec:
    """Base of the method specs: their name, the checkpoints they need, their controller."""

    name: ClassVar[str]
    needs: ClassVar[tuple[Role, ...]] = ()
    relative_cost: ClassVar[float] = 1.0
    """Evaluation time per episode relative to ``cql``'s, for ordering a sweep's cells only
    (longest first); measured with the shipped models on 4-8 human circle crossing, 2-core VM."""
    alternatives: ClassVar[tuple[tuple[str, str], ...]] = ()
    """Pairs of parameters that set the same thing two ways (``k`` or an absolute ``delta``): a caller gives one."""

    def controller(self, models: Models, sim: SimConfig, *, keep_latents: bool = False) -> Controller:
        """The batched controller of the method over its loaded models."""
        raise NotImplementedError

    def thresholds(self, models: Models) -> Thresholds:
        """The detector settings the controller ends up with."""
        del models
        return Thresholds()

    def to_dict(self) -> dict[str, Any]:
        """``{"name": ..., <parameters>}`` (the manifest's and the sweep's record of the method)."""
        return {"name": self.name, **to_dict(self)}

    @property
    def label(self) -> str:
        """A short unique text of the method and its parameters that differ from the defaults."""
        changed = [
            f"{f.name}={getattr(self, f.name)}"
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
            if getattr(self, f.name) != getattr(type(self)(), f.name)
        ]
        return self.name + (f"({', '.join(changed)})" if changed else "")


def _rule_policy(name: str, sim: SimConfig, **params: Any) -> RobotPolicy:
    from crowdlens.sim.policies import make_policy

    return make_policy(name, sim, **params)


@dataclass(frozen=True, kw_only=True, slots=True)
class CQL(MethodSpec):
    """Greedy on the CQL Q-network (the paper's Att-CQL / GCN-CQL)."""

    name: ClassVar[str] = "cql"
    needs: ClassVar[tuple[Role, ...]] = ("policy",)

    def controller(self, models: Models, sim: SimConfig, *, keep_latents: bool = False) -> Controller:
        from crowdlens.eval.controllers import LearnedController

        assert models.policy is not None
        return LearnedController(policies=[models.policy.net], keep_latents=keep_latents)


@dataclass(frozen=True, kw_only=True, slots=True)
class CQLLDM(MethodSpec):
    """CQL with the LDM risk detector (eq. 9): the fallback acts when G(h, π(s)) ≥ δ = m + kσ."""

    name: ClassVar[str] = "cql-ldm"
    needs: ClassVar[tuple[Role, ...]] = ("policy", "ldm")
    alternatives: ClassVar[tuple[tuple[str, str], ...]] = (("k", "delta"),)
    k: float = -0.5
    """δ = m + kσ with m, σ the mean and std of E over the flow's training pairs [P Table I: −0.5]."""
    delta: float | None = None
    """An absolute δ (nats) instead of m + kσ, e.g. the one ``crowdlens calibrate`` chose."""
    fallback: SocialForceParams = field(default_factory=SocialForceParams)
    """Gains of the social-force fallback."""

    def __post_init__(self) -> None:
        # A NaN threshold makes every comparison with δ false: the gate would silently never act.
        if not math.isfinite(self.k):
            raise ValueError(f"k must be a finite number, got {self.k}")
        if self.delta is not None and not math.isfinite(self.delta):
            raise ValueError(f"delta must be a finite number, got {self.delta}")

    def threshold(self, ldm: LoadedLDM) -> float:
        """δ in nats: the absolute ``delta`` if given, else m + kσ of the LDM's statistics."""
        return self.delta if self.delta is not None else ldm.stats.threshold(self.k)

    def thresholds(self, models: Models) -> Thresholds:
        assert models.ldm is not None
        return Thresholds(k=None if self.delta is not None else self.k, delta=self.threshold(models.ldm))

    def controller(self, models: Models, sim: SimConfig, *, keep_latents: bool = False) -> Controller:
        from crowdlens.eval.controllers import LDMGate, LearnedController

        assert models.policy is not None and models.ldm is not None
        gate = LDMGate(network=models.ldm.net, delta=self.threshold(models.ldm))
        return LearnedController(
            policies=[models.policy.net],
            fallback=_rule_policy("force", sim, social_force=self.fallback),
            gate=gate,
            keep_latents=keep_latents,
        )


@dataclass(frozen=True, kw_only=True, slots=True)
class CQLLDMFilter(CQLLDM):
    """CQL with the LDM action filter: the best-Q action among those with G(h, a) < δ; the
    fallback acts only when no action qualifies (not in the paper; [LDM2]'s run-time use)."""

    name: ClassVar[str] = "cql-ldm-filter"

    def controller(self, models: Models, sim: SimConfig, *, keep_latents: bool = False) -> Controller:
        from crowdlens.eval.controllers import LDMFilter, LearnedController

        assert models.policy is not None and models.ldm is not None
        return LearnedController(
            policies=[models.policy.net],
            fallback=_rule_policy("force", sim, social_force=self.fallback),
            gate=LDMFilter(network=models.ldm.net, delta=self.threshold(models.ldm)),
            keep_latents=keep_latents,
        )


@dataclass(frozen=True, kw_only=True, slots=True)
class CQLESM(MethodSpec):
    """The ensemble's mean-advantage action, no detector (the paper's Att-CQL-ESM)."""

    name: ClassVar[str] = "cql-esm"
    relative_cost: ClassVar[float] = 1.7
    needs: ClassVar[tuple[Role, ...]] = ("ensemble",)

    def controller(self, models: Models, sim: SimConfig, *, keep_latents: bool = False) -> Controller:
        from crowdlens.eval.controllers import LearnedController

        assert models.ensemble is not None
        return LearnedController(policies=list(models.ensemble.members), keep_latents=keep_latents)


@dataclass(frozen=True, kw_only=True, slots=True)
class CQLESMNE(MethodSpec):
    """The ensemble with the novelty gate (ESM-NE): the fallback acts when the novelty reaches the threshold."""

    name: ClassVar[str] = "cql-esm-ne"
    relative_cost: ClassVar[float] = 1.7
    needs: ClassVar[tuple[Role, ...]] = ("ensemble",)
    alternatives: ClassVar[tuple[tuple[str, str], ...]] = (("novelty_quantile", "novelty_threshold"),)
    novelty_quantile: float = 0.9
    """The threshold as a quantile of the ensemble's novelty over its training states
    (ThriftyDAgger's calibration; the checkpoint stores the quantiles). Not tuned."""
    novelty_threshold: float | None = None
    """An absolute threshold instead of the quantile (the paper sweeps [0, 0.61])."""
    fallback: SocialForceParams = field(default_factory=SocialForceParams)
    """Gains of the social-force fallback."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.novelty_quantile <= 1.0:
            raise ValueError("novelty_quantile must be in [0, 1]")
        if self.novelty_threshold is not None and not (math.isfinite(self.novelty_threshold) and self.novelty_threshold >= 0):
            raise ValueError(f"the novelty threshold must be a finite number ≥ 0, got {self.novelty_threshold}")

    def threshold(self, ensemble: LoadedEnsemble) -> float:
        """The absolute novelty threshold."""
        if self.novelty_threshold is not None:
            return self.novelty_threshold
        return ensemble.novelty_threshold(self.novelty_quantile)

    def thresholds(self, models: Models) -> Thresholds:
        assert models.ensemble is not None
        return Thresholds(novelty_threshold=self.threshold(models.ensemble))

    def controller(self, models: Models, sim: SimConfig, *, keep_latents: bool = False) -> Controller:
        from crowdlens.eval.controllers import LearnedController, NoveltyGate

        assert models.ensemble is not None
        return LearnedController(
            policies=list(models.ensemble.members),
            fallback=_rule_policy("force", sim, social_force=self.fallback),
            gate=NoveltyGate(threshold=self.threshold(models.ensemble)),
            keep_latents=keep_latents,
        )


@dataclass(frozen=True, kw_only=True, slots=True)
class Force(MethodSpec):
    """The cautious social-force policy alone (§IV.E; the paper's Force-based row)."""

    name: ClassVar[str] = "force"
    relative_cost: ClassVar[float] = 0.45
    social_force: SocialForceParams = field(default_factory=SocialForceParams)
    """Gains of the social-force policy."""

    def controller(self, models: Models, sim: SimConfig, *, keep_latents: bool = False) -> Controller:
        from crowdlens.eval.rules import RuleController

        return RuleController(_rule_policy("force", sim, social_force=self.social_force))


@dataclass(frozen=True, kw_only=True, slots=True)
class Orca(MethodSpec):
    """The ORCA expert as the robot (an upper reference: it assumes reciprocating humans)."""

    name: ClassVar[str] = "orca"
    relative_cost: ClassVar[float] = 0.35
    safety_space: float = 0.0
    """Extra clearance (m) the robot keeps; the demonstrations use 0.1 (``GenerateConfig``)."""

    def controller(self, models: Models, sim: SimConfig, *, keep_latents: bool = False) -> Controller:
        from crowdlens.eval.rules import RuleController

        return RuleController(_rule_policy("orca", sim, safety_space=self.safety_space))


METHODS: dict[str, type[MethodSpec]] = {cls.name: cls for cls in (CQL, CQLLDM, CQLLDMFilter, CQLESM, CQLESMNE, Force, Orca)}
"""Every method by name."""
LEARNED: frozenset[str] = frozenset(name for name, cls in METHODS.items() if cls.needs)


def method_class(name: str) -> type[MethodSpec]:
    """The spec class of a method name.

    Raises:
        CrowdlensError: an unknown name.
    """
    try:
        return METHODS[name]
    except KeyError:
        raise CrowdlensError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}") from None


def method_spec(name: str, params: Mapping[str, Any] | None = None, *, option_names: Mapping[str, str] | None = None) -> MethodSpec:
    """The spec of ``name`` with ``params`` (None values keep the defaults).

    Args:
        name: a method name.
        params: field name → value.
        option_names: field name → how the caller spells it (``k`` → ``--k``), for messages.

    Raises:
        CrowdlensError: an unknown method, a parameter the method does not have, both parameters of
            one of its ``alternatives``, or a value it refuses.
    """
    cls = method_class(name)
    given = {key: value for key, value in (params or {}).items() if value is not None}
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    spell = option_names or {}
    for key in given:
        if key not in fields:
            takes = ", ".join(spell.get(f, f) for f in sorted(fields)) or "no parameters"
            raise CrowdlensError(f"method {name} takes no {spell.get(key, key)} (it takes: {takes})")
    for first, second in cls.alternatives:
        if first in given and second in given:
            raise CrowdlensError(f"method {name}: give {spell.get(first, first)} or {spell.get(second, second)}, not both")
    try:
        return cls(**given)
    except (TypeError, ValueError) as exc:
        raise CrowdlensError(f"method {name}: {exc}") from None


def method_from_dict(data: Mapping[str, Any]) -> MethodSpec:
    """Rebuild a spec from ``MethodSpec.to_dict`` output (strict)."""
    rest = {key: value for key, value in data.items() if key != "name"}
    return from_dict(method_class(str(data["name"])), rest)


def load_models(spec: MethodSpec, paths: CheckpointPaths) -> Models:
    """Read exactly the checkpoints ``spec`` needs.

    Raises:
        CrowdlensError: a needed checkpoint is missing, one the method does not use is given, or
            a checkpoint does not fit (another kind; an LDM built on another policy).
    """
    for role in ROLES:
        given = getattr(paths, role) is not None
        if given and role not in spec.needs:
            uses = ", ".join(f"--{r}" for r in spec.needs) or "no checkpoints"
            raise CrowdlensError(f"method {spec.name} takes no --{role} (it uses {uses})")
        if not given and role in spec.needs:
            raise CrowdlensError(f"method {spec.name} needs --{role}")
    if not spec.needs:
        # A rule-based method: the model code is not even imported (nflows alone imports
        # matplotlib, ~1.5 s in every fresh worker process of a sweep).
        return Models(policy=None, ldm=None, ensemble=None)
    from crowdlens.train.artifacts import load_ensemble, load_ldm, load_policy

    policy = load_policy(paths.policy) if paths.policy is not None else None
    ldm = None
    if paths.ldm is not None:
        assert policy is not None
        ldm = load_ldm(paths.ldm, policy=policy.checkpoint)
    ensemble = load_ensemble(paths.ensemble) if paths.ensemble is not None else None
    return Models(policy=policy, ldm=ldm, ensemble=ensemble)
