"""Conditional neural spline flow p(h | a) on the policy's latent (paper §IV.D, ref. [23]).

The flow models the frozen encoder's latent h given the discrete action a, and the joint
density factors as log p(h, a) = log p(h | a) + log p̂(a) with p̂ the add-one-smoothed empirical
action frequency. The LDM's label is the energy

    E(h, a) = −log p(h | a) − log p̂(a)        (nats; the paper's −log P(f_θ(s), a), eq. 11).

Layers: ``num_layers`` × [masked autoregressive rational-quadratic spline (Durkan et al. 2019,
nflows ``MaskedPiecewiseRationalQuadraticAutoregressiveTransform``) with linear tails outside
[−tail_bound, tail_bound]], separated by ``ReversePermutation``; base N(0, I); context = a
learned 81 → ``context_dim`` action embedding (an ``nn.Embedding``, i.e. a bias-free linear map
of the one-hot action). The spline works on z = (h − μ)/s, with μ and s the training-set mean
and std held as buffers, so log p(h | a) = log p(z | a) − Σ_d log s_d.
"""

from __future__ import annotations

import torch
from nflows.distributions import StandardNormal
from nflows.flows import Flow
from nflows.transforms import (
    CompositeTransform,
    MaskedPiecewiseRationalQuadraticAutoregressiveTransform,
    ReversePermutation,
    Transform,
)
from torch import Tensor, nn


class LatentFlow(nn.Module):
    """p(h | a) · p̂(a) over latents h (B, latent_dim) and action indices a (B,) int64."""

    def __init__(
        self,
        *,
        latent_dim: int,
        n_actions: int,
        num_layers: int,
        hidden_features: int,
        num_blocks: int,
        num_bins: int,
        tail_bound: float,
        context_dim: int,
    ) -> None:
        """Build the flow (statistics start as identity / uniform; see ``set_statistics``).

        Args:
            latent_dim: dimension D of h.
            n_actions: number of discrete actions (81).
            num_layers: spline layers.
            hidden_features: width of each layer's MADE.
            num_blocks: residual blocks per MADE.
            num_bins: spline bins K.
            tail_bound: the spline acts on [−B, B] of the standardized latent; identity outside.
            context_dim: size of the learned action embedding.
        """
        super().__init__()
        transforms: list[Transform] = []
        for k in range(num_layers):
            if k > 0:
                transforms.append(ReversePermutation(features=latent_dim))
            transforms.append(
                MaskedPiecewiseRationalQuadraticAutoregressiveTransform(
                    features=latent_dim,
                    hidden_features=hidden_features,
                    context_features=context_dim,
                    num_bins=num_bins,
                    tails="linear",
                    tail_bound=tail_bound,
                    num_blocks=num_blocks,
                    use_residual_blocks=True,
                )
            )
        self.flow = Flow(
            CompositeTransform(transforms),
            StandardNormal([latent_dim]),
            embedding_net=nn.Embedding(n_actions, context_dim),
        )
        self.latent_dim = latent_dim
        self.n_actions = n_actions
        self.register_buffer("latent_mean", torch.zeros(latent_dim))
        self.register_buffer("latent_std", torch.ones(latent_dim))
        self.register_buffer("log_prior", torch.full((n_actions,), -float(torch.log(torch.tensor(float(n_actions))))))

    latent_mean: Tensor
    latent_std: Tensor
    log_prior: Tensor

    def set_statistics(self, latent_mean: Tensor, latent_std: Tensor, log_prior: Tensor) -> None:
        """Store the standardization (D,), (D,) and the action log-frequencies log p̂(a) (n_actions,)."""
        with torch.no_grad():
            self.latent_mean.copy_(latent_mean)
            self.latent_std.copy_(latent_std)
            self.log_prior.copy_(log_prior)

    def standardize(self, latent: Tensor) -> Tensor:
        """z = (h − μ)/s, (B, D)."""
        return (latent - self.latent_mean) / self.latent_std

    def log_prob_standardized(self, z: Tensor, action: Tensor) -> Tensor:
        """log p(z | a) (B,) of standardized latents z (B, D); the training objective."""
        log_prob: Tensor = self.flow.log_prob(z, context=action)
        return log_prob

    def log_prob(self, latent: Tensor, action: Tensor) -> Tensor:
        """log p(h | a) (B,) in nats, a density over the raw latent h (B, D)."""
        log_det = torch.log(self.latent_std).sum()
        return self.log_prob_standardized(self.standardize(latent), action) - log_det

    def energy(self, latent: Tensor, action: Tensor) -> Tensor:
        """E(h, a) = −log p(h | a) − log p̂(a), (B,) nats."""
        return -self.log_prob(latent, action) - self.log_prior[action]

    def forward(self, latent: Tensor, action: Tensor) -> Tensor:
        """E(h, a), (B,) nats."""
        return self.energy(latent, action)
