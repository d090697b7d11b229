"""State encoders h = f_θ(s) on ego-centric rows (paper eq. 5): SARL attention and RGL graph.

Both take CrowdNav's rotated rows ``obs`` (B, N, self_dim + human_dim) float32, whose first
``self_dim`` features describe the robot (identical in every row) and the rest one human, and a
``mask`` (B, N) bool that is True for real humans. Padding humans are removed with ``where``
(never by multiplying with 0, which would keep a NaN alive), so they change nothing; every
reduction over humans is a sum, so the output does not depend on the humans' order.

References:
    SARL: C. Chen et al., "Crowd-robot interaction: crowd-aware robot navigation with
    attention-based deep reinforcement learning", ICRA 2019 (CrowdNav ``sarl.py``).
    GCN: C. Chen et al., "Relational graph learning for crowd navigation", IROS 2020 (RGL
    ``graph_model.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import torch
from torch import Tensor, nn


class EncoderOutput(NamedTuple):
    """What an encoder computes in one forward pass.

    Attributes:
        latent: (B, latent_dim) the latent feature h.
        attention: (B, N) weight of each human in the robot's feature (SARL: the attention
            softmax; GCN: the robot node's row of the similarity matrix, restricted to humans).
            Padding humans get exactly 0.
    """

    latent: Tensor
    attention: Tensor


class Encoder(Protocol):
    """The interface every state encoder implements."""

    latent_dim: int

    def encode(self, obs: Tensor, mask: Tensor) -> EncoderOutput: ...

    def __call__(self, obs: Tensor, mask: Tensor) -> Tensor: ...


def mlp(dims: Sequence[int], *, last_relu: bool) -> nn.Sequential:
    """Linear layers ``dims[0] → … → dims[-1]`` with ReLU between them (and after the last if asked).

    This is CrowdNav's ``mlp`` builder.
    """
    layers: list[nn.Module] = []
    for k, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(d_in, d_out))
        if k < len(dims) - 2 or last_relu:
            layers.append(nn.ReLU(inplace=True))  # on the Linear's fresh output: no copy, same numbers
    return nn.Sequential(*layers)


def _check_inputs(obs: Tensor, mask: Tensor, row_dim: int) -> None:
    if obs.ndim != 3 or obs.shape[-1] != row_dim:
        raise ValueError(f"obs must be (B, N, {row_dim}), got {tuple(obs.shape)}")
    if obs.shape[1] == 0:
        raise ValueError("obs needs at least one row: the robot's self state is read from row 0")
    if mask.shape != obs.shape[:2] or mask.dtype != torch.bool:
        raise ValueError(f"mask must be bool {tuple(obs.shape[:2])}, got {mask.dtype} {tuple(mask.shape)}")


class SARLEncoder(nn.Module):
    """SARL's crowd encoder with CrowdNav's global state (``with_global_state = true``).

    e_i = mlp1(row_i) (ReLU after every layer), g = masked mean of e_i, score_i =
    attention([e_i, g]), w = masked softmax(score), c = Σ_i w_i · mlp2(e_i) and
    h = [self features of row 0, c]. With CrowdNav's sizes, latent_dim = 6 + 50 = 56.
    """

    def __init__(
        self,
        *,
        self_dim: int,
        human_dim: int,
        mlp1_dims: Sequence[int],
        mlp2_dims: Sequence[int],
        attention_dims: Sequence[int],
    ) -> None:
        """Build the encoder.

        Args:
            self_dim: robot features at the start of each row (6).
            human_dim: human features after them (7).
            mlp1_dims: hidden sizes of mlp1 (CrowdNav: 150, 100).
            mlp2_dims: hidden sizes of mlp2 (CrowdNav: 100, 50).
            attention_dims: hidden sizes of the attention MLP before its scalar output (100, 100).
        """
        super().__init__()
        self.self_dim = self_dim
        self.human_dim = human_dim
        e_dim = mlp1_dims[-1]
        self.mlp1 = mlp([self_dim + human_dim, *mlp1_dims], last_relu=True)
        self.mlp2 = mlp([e_dim, *mlp2_dims], last_relu=False)
        self.attention = mlp([2 * e_dim, *attention_dims, 1], last_relu=False)
        self.latent_dim = self_dim + mlp2_dims[-1]

    def encode(self, obs: Tensor, mask: Tensor) -> EncoderOutput:
        """Latent h (B, latent_dim) and attention weights (B, N) of ego rows (B, N, 13)."""
        _check_inputs(obs, mask, self.self_dim + self.human_dim)
        b, n, d = obs.shape
        # The per-human MLPs run on (B·N, ·) rows; padding humans are removed with where, which a
        # batch without padding (every training batch of a fixed-size crowd) skips. Both are the
        # same numbers: where(True, x, 0) is x, and the sum over N is divided by N either way.
        padded = not bool(mask.all())
        keep = mask.reshape(b * n, 1)
        e = self.mlp1(obs.reshape(b * n, d))  # (B·N, E)
        if padded:
            e = torch.where(keep, e, 0.0)
        e_dim = e.shape[-1]
        count = mask.sum(dim=1, keepdim=True).clamp(min=1).to(e.dtype)  # (B, 1)
        global_state = e.view(b, n, e_dim).sum(dim=1) / count  # (B, E)
        # attention([e_i, g]): the first layer's g half is the same for every human, so it is
        # applied once per state instead of per row (identical result, ~10 % fewer FLOPs).
        first = self.attention[0]
        assert isinstance(first, nn.Linear)
        per_state = global_state @ first.weight[:, e_dim:].T + first.bias  # (B, A1)
        pre = (e @ first.weight[:, :e_dim].T).view(b, n, -1) + per_state.unsqueeze(1)  # (B, N, A1)
        scores = self.attention[1:](pre.view(b * n, -1)).view(b, n)  # (B, N)
        if padded:
            # Padding gets −inf before the softmax (exact zero weight). A scene with no human would
            # give a row of −inf and NaN weights, so such rows are zeroed instead: c = 0.
            has_any = mask.any(dim=1, keepdim=True)  # (B, 1)
            scores = torch.where(mask, scores, -math.inf)
            scores = torch.where(has_any, scores, 0.0)
            weights = torch.where(mask, torch.softmax(scores, dim=1), 0.0)  # (B, N)
        else:
            weights = torch.softmax(scores, dim=1)
        features = self.mlp2(e)  # (B·N, F)
        if padded:
            features = torch.where(keep, features, 0.0)
        crowd = torch.bmm(weights.unsqueeze(1), features.view(b, n, -1)).squeeze(1)  # (B, F)
        latent = torch.cat([obs[:, 0, : self.self_dim], crowd], dim=-1)  # (B, 6 + F)
        return EncoderOutput(latent, weights)

    def forward(self, obs: Tensor, mask: Tensor) -> Tensor:
        """Latent h (B, latent_dim)."""
        return self.encode(obs, mask).latent


class GCNEncoder(nn.Module):
    """RGL's relational graph encoder on CrowdNav's rotated rows (RGL ``gcn.py`` convention).

    Node embeddings X = [w_r(self features of row 0); w_h(human features of each row)]
    (B, 1 + N, X), embedded-Gaussian similarity A = row-softmax(X W_a Xᵀ) with padding humans
    masked out as columns, then ``num_layers`` propagations H_{l+1} = ReLU(A H_l W_l) + H_l
    (the skip connection is an out-of-place add; RGL's in-place add breaks autograd, RGL#19).
    h is the robot node's final row, so latent_dim = X = 32.

    Initialisation: RGL draws W_a and W_l from randn. With X = 32 that makes the similarity
    logits' std ≈ 40 (a peaked A: mean largest weight 0.77 against 0.30) and the latent ≈ 40× the node-embedding
    scale (measured on circle-crossing-like data). In a 10k-step CQL run on such data the randn
    GCN trained, but its TD loss (0.005 → 0.019) and gradient norm (0.17 → 1.2) kept rising and
    Q on data actions reached 1.8 against 1.45 with the scaled draws, whose TD loss stayed
    ≈ 0.009. So by default the draws are scaled: W_a ~ N(0, 1/X²) (logits' std ≈ 1.3) and
    W_l ~ N(0, 1/X) (variance preserving).
    ``randn_init=True`` restores RGL's unscaled draws.
    """

    def __init__(
        self,
        *,
        self_dim: int,
        human_dim: int,
        embed_dims: Sequence[int],
        num_layers: int,
        randn_init: bool,
    ) -> None:
        """Build the encoder.

        Args:
            self_dim: robot features at the start of each row (6).
            human_dim: human features after them (7).
            embed_dims: hidden sizes of w_r and w_h, ReLU after each (RGL: 64, 32); the last is X.
            num_layers: graph-convolution layers (RGL: 2).
            randn_init: draw W_a and W_l from an unscaled randn as RGL does.
        """
        super().__init__()
        self.self_dim = self_dim
        self.human_dim = human_dim
        x_dim = embed_dims[-1]
        self.w_r = mlp([self_dim, *embed_dims], last_relu=True)
        self.w_h = mlp([human_dim, *embed_dims], last_relu=True)
        a_scale, l_scale = (1.0, 1.0) if randn_init else (1.0 / x_dim, 1.0 / math.sqrt(x_dim))
        self.w_a = nn.Parameter(torch.randn(x_dim, x_dim) * a_scale)
        self.w_layers = nn.ParameterList([nn.Parameter(torch.randn(x_dim, x_dim) * l_scale) for _ in range(num_layers)])
        self.latent_dim = x_dim

    def encode(self, obs: Tensor, mask: Tensor) -> EncoderOutput:
        """Latent h (B, latent_dim) and the robot's similarity weights over humans (B, N)."""
        _check_inputs(obs, mask, self.self_dim + self.human_dim)
        robot = self.w_r(obs[:, 0, : self.self_dim]).unsqueeze(1)  # (B, 1, X)
        humans = torch.where(mask.unsqueeze(-1), self.w_h(obs[:, :, self.self_dim :]), 0.0)  # (B, N, X)
        x = torch.cat([robot, humans], dim=1)  # (B, 1+N, X)
        node_mask = torch.cat([torch.ones_like(mask[:, :1]), mask], dim=1)  # (B, 1+N)
        logits = torch.einsum("bix,xy,bjy->bij", x, self.w_a, x)  # (B, 1+N, 1+N)
        # The robot column is always present, so no row is all −inf.
        logits = torch.where(node_mask.unsqueeze(1), logits, -math.inf)
        adjacency = torch.softmax(logits, dim=-1)  # (B, 1+N, 1+N)
        h = x
        for w in self.w_layers:
            h = torch.relu(adjacency @ h @ w) + h  # out-of-place skip connection
        return EncoderOutput(h[:, 0, :], adjacency[:, 0, 1:])

    def forward(self, obs: Tensor, mask: Tensor) -> Tensor:
        """Latent h (B, latent_dim)."""
        return self.encode(obs, mask).latent
