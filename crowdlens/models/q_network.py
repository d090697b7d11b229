"""The DQN of the paper (§IV.C): encoder h = f_θ(s), then an MLP head Q(s, ·) = f_φ(h).

The head is CrowdNav's value MLP (150-100-100) with one output per discrete action instead of
one state value. ``forward`` returns both h and Q from one pass, because CQL needs the Q-values
and the flow / LDM need the latent of the very same network.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from torch import Tensor, nn

from crowdlens.models.encoders import GCNEncoder, SARLEncoder, mlp


class QOutput(NamedTuple):
    """Latent and Q-values of a batch.

    Attributes:
        latent: (B, latent_dim) h = f_θ(s).
        q: (B, n_actions) Q(s, a) for every action.
        attention: (B, N) the encoder's per-human weights (see ``EncoderOutput``).
    """

    latent: Tensor
    q: Tensor
    attention: Tensor


class QNetwork(nn.Module):
    """Encoder followed by a ReLU MLP head with ``n_actions`` linear outputs."""

    def __init__(self, encoder: SARLEncoder | GCNEncoder, *, head_dims: Sequence[int], n_actions: int) -> None:
        """Build the network.

        Args:
            encoder: the state encoder; its ``latent_dim`` is the head's input size.
            head_dims: hidden sizes of the head (CrowdNav mlp3: 150, 100, 100).
            n_actions: number of discrete actions (81).
        """
        super().__init__()
        self.encoder = encoder
        self.head = mlp([encoder.latent_dim, *head_dims, n_actions], last_relu=False)
        self.latent_dim = encoder.latent_dim
        self.n_actions = n_actions

    def forward(self, obs: Tensor, mask: Tensor) -> QOutput:
        """Latent, Q-values and attention of ego rows ``obs`` (B, N, 13) with ``mask`` (B, N)."""
        latent, attention = self.encoder.encode(obs, mask)
        return QOutput(latent, self.head(latent), attention)

    def latent(self, obs: Tensor, mask: Tensor) -> Tensor:
        """h = f_θ(s), (B, latent_dim)."""
        return self.encoder.encode(obs, mask).latent

    def q_values(self, obs: Tensor, mask: Tensor) -> Tensor:
        """Q(s, ·), (B, n_actions)."""
        q: Tensor = self.head(self.encoder.encode(obs, mask).latent)
        return q
