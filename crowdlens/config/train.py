"""Frozen training configs: the one source of defaults for CQL, the flow, the LDM and the training runs.

Each field's docstring gives its unit and the source of its default:
[P] the paper (§IV–V), [CN] CrowdNav / RGL configs, [D3] d3rlpy, [LDM2] the LDM authors' code,
[ALG] ``shared/reference/algorithms.md`` recommendations, [MEAS] our timing measurements on the
2-core CPU (the whole paper training set must fit in a few minutes, see ``benchmarks/train.py``).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

from crowdlens.config.core import check_seeds

EncoderKind = Literal["sarl", "gcn"]
ENCODER_KINDS: tuple[str, ...] = typing.get_args(EncoderKind)
LDMBackup = Literal["min", "data"]
LDMEnergy = Literal["joint", "conditional"]


MAX_WIDTH = 4096
"""Largest layer width (units, features, bins) a config may ask for: a checkpoint whose JSON was
edited to absurd sizes is refused before any memory is allocated for it."""
MAX_DEPTH = 32
"""Largest number of layers or blocks."""


def _check_sizes(widths: dict[str, tuple[int, ...] | int], depths: dict[str, int]) -> None:
    for name, value in widths.items():
        values = value if isinstance(value, tuple) else (value,)
        if len(values) > MAX_DEPTH or any(not 1 <= v <= MAX_WIDTH for v in values):
            raise ValueError(f"{name} = {value!r}: widths must be in [1, {MAX_WIDTH}], at most {MAX_DEPTH} layers")
    for name, depth in depths.items():
        if not 1 <= depth <= MAX_DEPTH:
            raise ValueError(f"{name} = {depth!r} must be in [1, {MAX_DEPTH}]")


def _check_cadence(log_every: int, checkpoint_every: int) -> None:
    if log_every < 1 or checkpoint_every < 1:
        raise ValueError("log_every and checkpoint_every must be at least 1")
    # Resume restarts at a checkpoint; metrics are averaged over log intervals, so a
    # checkpoint must close an interval for a resumed run to log exactly what an
    # uninterrupted one logs.
    if checkpoint_every % log_every:
        raise ValueError("checkpoint_every must be a multiple of log_every")


@dataclass(frozen=True, kw_only=True, slots=True)
class CQLConfig:
    """Discrete CQL(H) on the 81-action DQN (paper §IV.C, eq. 6; Kumar et al. 2020).

    loss = alpha · mean_s[logsumexp_a Q(s, a) − Q(s, a_data)] + Huber(Q(s, a_data) − y),
    y = r + γ^(dt·v_pref) · Q_targ(s', argmax_a' Q(s', a')) · (1 − terminal)  (Double DQN).
    """

    alpha: float = 0.3
    """Weight of the conservative term; the paper's is 0.1 [P §IV.F] (``--set alpha=0.1``). The
    reward scale fixes its effective strength: at 0.1, Q on the data's actions reached 1.77, above
    the largest return (1). Chosen on calibration seeds (reports/calibration/cql_grid.md: SARL,
    training seeds 10–12, 500 calibration episodes from 200000): SR 0.845 ± 0.023 / CR 0.152 at
    0.3 against 0.724 ± 0.089 / 0.255 at 0.1, 0.783 / 0.216 at 1.0, 0.777 / 0.220 at 0.3 with
    20,000 steps [MEAS]."""
    gamma: float = 0.9
    """Discount per second of travel at v_pref: the step discount is gamma^(dt·v_pref) [P eq. 1, CN]."""
    lr: float = 3e-4
    """Adam learning rate; the top of [ALG]'s 5e-5…3e-4 range, because the step budget is small [MEAS]."""
    adam_eps: float = 1e-8
    """Adam epsilon [D3 default]."""
    batch_size: int = 256
    """Transitions per gradient step [ALG 128–256]."""
    n_steps: int = 10_000
    """Gradient steps: ≈ 100 epochs of a 25k-transition dataset; ≈ 130 s for SARL and ≈ 80 s
    for the GCN on 2 idle cores [MEAS]."""
    target_update_interval: int = 200
    """Gradient steps between hard copies of the online net into the target net. Each copy is one
    fitted-Q iteration, so the budget has to hold many more copies than the ≈ 40-step episodes are
    long: 50 copies here (d3rlpy's 8000 is meant for millions of steps) [MEAS]."""
    huber_delta: float = 1.0
    """Threshold of the smooth-L1 TD loss [D3]."""
    grad_clip_norm: float = 10.0
    """Global gradient-norm clip [ALG]."""
    head_dims: tuple[int, ...] = (150, 100, 100)
    """Hidden sizes of the Q head, CrowdNav's mlp3 [CN]."""
    sarl_mlp1_dims: tuple[int, ...] = (150, 100)
    """SARL mlp1 [CN policy.config]."""
    sarl_mlp2_dims: tuple[int, ...] = (100, 50)
    """SARL mlp2 [CN]."""
    sarl_attention_dims: tuple[int, ...] = (100, 100)
    """SARL attention MLP hidden sizes (then a scalar score) [CN]."""
    gcn_embed_dims: tuple[int, ...] = (64, 32)
    """RGL w_r / w_h sizes; the last one is the node width X = latent_dim [CN: RGL gcn config]."""
    gcn_layers: int = 2
    """Graph-convolution layers [CN: RGL num_layer]."""
    gcn_randn_init: bool = False
    """Draw W_a, W_l from RGL's unscaled randn instead of the scaled default: randn trained less
    stably in our 10k-step runs (rising TD loss and gradient norm; see ``GCNEncoder``) [MEAS]."""
    log_every: int = 100
    """Gradient steps per logged metrics row (metrics are averaged over the interval)."""
    checkpoint_every: int = 2_000
    """Gradient steps between resumable checkpoints (multiple of ``log_every``)."""

    def __post_init__(self) -> None:
        if self.alpha < 0:
            raise ValueError("alpha must be non-negative")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError("gamma must be in (0, 1]")
        if self.lr <= 0 or self.batch_size < 1 or self.n_steps < 1 or self.target_update_interval < 1:
            raise ValueError("lr, batch_size, n_steps and target_update_interval must be positive")
        _check_sizes(
            {"head_dims": self.head_dims, "sarl_attention_dims": self.sarl_attention_dims, "gcn_embed_dims": self.gcn_embed_dims},
            {"gcn_layers": self.gcn_layers},
        )
        _check_cadence(self.log_every, self.checkpoint_every)


@dataclass(frozen=True, kw_only=True, slots=True)
class FlowConfig:
    """Conditional NSF p(h | a) on the frozen policy latent, z-scored (paper §IV.D, ref. [23])."""

    num_layers: int = 3
    """Spline layers, separated by reverse permutations [ALG 3–5; the low end for time, MEAS]."""
    hidden_features: int = 128
    """MADE width per layer [ALG]."""
    num_blocks: int = 2
    """Residual blocks per MADE [nflows default]."""
    num_bins: int = 8
    """Rational-quadratic spline bins K [ALG]."""
    tail_bound: float = 5.0
    """Spline interval [−B, B] on the z-scored latent; linear (identity) tails outside [ALG]."""
    context_dim: int = 16
    """Size of the learned action embedding (one-hot 81 → 16) [ALG]."""
    lr: float = 1e-3
    """Initial Adam learning rate; cosine-decayed to ``lr_final`` over ``max_steps`` [ALG]."""
    lr_final: float = 1e-4
    """Final learning rate [ALG]."""
    batch_size: int = 512
    """Pairs per step [ALG]."""
    max_steps: int = 700
    """Step budget: ≈ 16 epochs of 22k training pairs. The spline evaluation and the MADE output
    layer (D·(3K − 1) outputs), not the hidden width, dominate the cost (≈ 100 ms per 512-pair
    step for D = 56 on 2 cores): ≈ 75–100 s for a SARL latent, ≈ 45–60 s for a GCN latent
    [ALG: 20–50 epochs; MEAS]."""
    eval_every: int = 100
    """Steps between held-out NLL evaluations (and metric rows)."""
    patience: int = 4
    """Stop after this many evaluations without a held-out improvement; the best state is kept."""
    heldout_fraction: float = 0.1
    """Share of episodes held out for the NLL (episode-level split, at least one episode)."""
    grad_clip_norm: float = 5.0
    """Global gradient-norm clip [ALG]."""
    min_std: float = 1e-3
    """Floor of the standardization std (latent units). Some latent features are constant over
    the data (the robot's radius, v_pref and heading in SARL's h; dead units in the GCN's), and
    an unfloored z-score would divide by zero."""
    jitter: float = 0.01
    """Std of Gaussian noise added to the standardized training latents, so the flow cannot
    collapse onto constant features (its NLL would diverge there) [MEAS]."""

    def __post_init__(self) -> None:
        if self.min_std <= 0 or self.jitter < 0:
            raise ValueError("min_std must be positive and jitter non-negative")
        if self.num_layers < 1 or self.hidden_features < 1 or self.num_bins < 2:
            raise ValueError("num_layers, hidden_features must be positive and num_bins at least 2")
        _check_sizes(
            {"hidden_features": self.hidden_features, "num_bins": self.num_bins, "context_dim": self.context_dim},
            {"num_layers": self.num_layers, "num_blocks": self.num_blocks},
        )
        if self.tail_bound <= 0 or self.lr <= 0 or self.lr_final <= 0:
            raise ValueError("tail_bound, lr and lr_final must be positive")
        if not 0.0 < self.heldout_fraction < 1.0:
            raise ValueError("heldout_fraction must be in (0, 1)")
        if self.max_steps < 1 or self.eval_every < 1 or self.patience < 1 or self.batch_size < 1:
            raise ValueError("max_steps, eval_every, patience and batch_size must be positive")


@dataclass(frozen=True, kw_only=True, slots=True)
class LDMConfig:
    """Lyapunov density model G(h, a) on the frozen latent (paper §IV.D, eqs. 10–11; Kang et al. 2022).

    loss = mean (G(h, a) − B)² + beta · mean[G(h, a_data) + logsumexp_a(−G(h, a))],
    B = E at terminal steps, else max{E, G_targ(h', a')}, E = clip(−log p(h, a)), where a' is
    the dataset's next action (``backup="data"``, SARSA-style, the default) or
    argmin_a' G(h', a') (``backup="min"``, the paper's eq. 11).
    """

    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden sizes of the G MLP (ReLU, linear output) [ALG]."""
    beta: float = 0.1
    """Weight of the conservative term [P §IV.F]."""
    gamma: float = 1.0
    """Discount in Fisac's form B = (1 − γ)E + γ·max{E, G'}; 1.0 is the paper's undiscounted
    backup [P eq. 11, LDM2]."""
    backup: LDMBackup = "data"
    """Next action of the backup: ``data``, the action the dataset took next (SARSA-style, as in
    the first author's later code [WU]), or ``min`` over a' (the paper's eq. 11: ``--set
    backup=min``). Rows whose next action is not in the data (the last step of a timed-out
    episode) use the min. ``data`` was chosen on calibration seeds
    (``reports/calibration/ldm_variants.md``): over training seeds 0, 10 and 11 it ranks the
    collisions that follow best of the variants (AUROC 0.82 vs the paper's 0.75 at H = 8) and,
    calibrated to CR ≤ 5 % with ``cql-ldm``, navigates in 12.65 ± 0.15 s vs 13.84 ± 0.77 s [MEAS]."""
    energy: LDMEnergy = "joint"
    """The label: ``joint`` is the paper's E = −log p(h | a) − log p̂(a); ``conditional`` drops
    the action prior, E = −log p(h | a) (m, σ of δ = m + kσ are then those of this E)."""
    lr: float = 3e-4
    """Adam learning rate; [LDM2] uses 1e-4 for 150k steps, the budget here is 10k [MEAS]."""
    batch_size: int = 256
    """Transitions per step; [LDM2] uses 1024, a quarter of that fits the ≈ 1 min budget [MEAS]."""
    warm_start_steps: int = 2_000
    """Steps regressing G(h, a_data) onto E (plus the beta term) before the backups start, so the
    sticky-upward max backup starts from G ≈ E [ALG]."""
    n_steps: int = 8_000
    """Backup steps after the warm start (≈ 100 epochs of 25k transitions in total; ≈ 40 s
    together with the warm start on 2 cores) [MEAS]."""
    tau: float = 0.005
    """Polyak rate of the target network per step [LDM2]."""
    label_clip_sigmas: float = 5.0
    """Labels are clipped to [min E − kσ, max E + kσ] over the flow's training pairs [ALG]."""
    grad_clip_norm: float = 10.0
    """Global gradient-norm clip."""
    threshold_ks: tuple[float, ...] = (-1.5, -0.5, 0.0, 0.5)
    """k values of δ = m + kσ whose fallback shares are reported [P §V.B, Fig. 4]."""
    log_every: int = 100
    """Steps per logged metrics row."""
    checkpoint_every: int = 2_000
    """Steps between resumable checkpoints (multiple of ``log_every``)."""

    def __post_init__(self) -> None:
        if self.beta < 0 or not 0.0 < self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ValueError("beta must be non-negative, gamma and tau in (0, 1]")
        if self.lr <= 0 or self.batch_size < 1 or self.n_steps < 0 or self.warm_start_steps < 0:
            raise ValueError("lr and batch_size must be positive, step counts non-negative")
        if self.n_steps + self.warm_start_steps < 1:
            raise ValueError("the LDM needs at least one step")
        if self.label_clip_sigmas <= 0:
            raise ValueError("label_clip_sigmas must be positive")
        if self.backup not in typing.get_args(LDMBackup) or self.energy not in typing.get_args(LDMEnergy):
            raise ValueError(f"backup must be one of {typing.get_args(LDMBackup)}, energy one of {typing.get_args(LDMEnergy)}")
        _check_sizes({"hidden_dims": self.hidden_dims}, {})
        _check_cadence(self.log_every, self.checkpoint_every)

    @property
    def total_steps(self) -> int:
        """Warm-start plus backup steps."""
        return self.warm_start_steps + self.n_steps


@dataclass(frozen=True, kw_only=True, slots=True)
class TrainSettings:
    """What a training run is, besides its hyperparameters: encoder, seeds, ensemble size, threads."""

    encoder: EncoderKind = "sarl"
    """State encoder of the policies: ``sarl`` (the paper's attention encoder, "Att") or ``gcn``."""
    seed: int = 0
    """Seed of a policy, flow or LDM run; initialisation, batches and splits derive from it."""
    ensemble_seed: int = 100
    """Member k of an ensemble uses seed ``ensemble_seed + k`` (distinct from the policy's)."""
    ensemble_members: int = 4
    """Policies in the ESM ensemble [P §V.B: 4]."""
    threads: int | None = None
    """torch threads per training; None picks the cores no other crowdlens training holds
    (``crowdlens.train.resources``). A result depends on the thread count (see the README)."""

    def __post_init__(self) -> None:
        if self.encoder not in ENCODER_KINDS:
            raise ValueError(f"unknown encoder {self.encoder!r}; choose one of {', '.join(ENCODER_KINDS)}")
        check_seeds(self.seed, 1)
        check_seeds(self.ensemble_seed, self.ensemble_members, "ensemble_seed")
        if self.ensemble_members < 1:
            raise ValueError("an ensemble needs at least one member")
        if self.threads is not None and self.threads < 1:
            raise ValueError("threads must be at least 1")
