"""Lyapunov density model G(h, ·) on the policy's latent (paper §IV.D, eqs. 7–11; Kang et al. 2022).

G(h, a) estimates the lowest level of the energy E = −log p(h, a) that the robot can keep to for
the rest of the trajectory after taking a in the state with latent h; its fixed point is
G = max{E, min_a' G(h', a')}. At run time the policy's action a is trusted while
G(h, a) < δ = m + kσ (eq. 9). The network is an MLP with one linear output per action and no
output squashing (none of the reference implementations bounds G).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from crowdlens.models.encoders import mlp


class LDMNetwork(nn.Module):
    """G(h, ·): latent (B, latent_dim) → (B, n_actions) nats, ReLU hidden layers, linear output."""

    def __init__(self, *, latent_dim: int, n_actions: int, hidden_dims: Sequence[int]) -> None:
        """Build the network.

        Args:
            latent_dim: dimension of h.
            n_actions: number of discrete actions (81).
            hidden_dims: hidden sizes (default in ``LDMConfig``: 256, 256).
        """
        super().__init__()
        self.net = mlp([latent_dim, *hidden_dims, n_actions], last_relu=False)
        self.latent_dim = latent_dim
        self.n_actions = n_actions

    @property
    def output_layer(self) -> nn.Linear:
        """The final linear layer (its bias sets the initial level of G)."""
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        return last

    def forward(self, latent: Tensor) -> Tensor:
        """G(h, a) for every action, (B, n_actions) nats."""
        g: Tensor = self.net(latent)
        return g
