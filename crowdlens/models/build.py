"""Build the networks from their configs: the one place where config fields become module sizes.

Every builder draws its initial weights from torch's global generator; callers wrap it in
``crowdlens.train.features.torch_init_scope(seed)`` to make the draw deterministic.
"""

from __future__ import annotations

from crowdlens.config import CQLConfig, FlowConfig, LDMConfig
from crowdlens.errors import CrowdlensError
from crowdlens.models.encoders import GCNEncoder, SARLEncoder
from crowdlens.models.flow import LatentFlow
from crowdlens.models.inputs import HUMAN_DIM
from crowdlens.models.ldm import LDMNetwork
from crowdlens.models.q_network import QNetwork
from crowdlens.sim.actions import N_ACTIONS
from crowdlens.sim.observe import SELF_DIM


def build_q_network(
    encoder: str, cfg: CQLConfig, *, self_dim: int = SELF_DIM, human_dim: int = HUMAN_DIM, n_actions: int = N_ACTIONS
) -> QNetwork:
    """The DQN with the ``encoder`` (``sarl`` or ``gcn``) sized by ``cfg``."""
    enc: SARLEncoder | GCNEncoder
    if encoder == "sarl":
        enc = SARLEncoder(
            self_dim=self_dim,
            human_dim=human_dim,
            mlp1_dims=cfg.sarl_mlp1_dims,
            mlp2_dims=cfg.sarl_mlp2_dims,
            attention_dims=cfg.sarl_attention_dims,
        )
    elif encoder == "gcn":
        enc = GCNEncoder(
            self_dim=self_dim,
            human_dim=human_dim,
            embed_dims=cfg.gcn_embed_dims,
            num_layers=cfg.gcn_layers,
            randn_init=cfg.gcn_randn_init,
        )
    else:
        raise CrowdlensError(f"unknown encoder {encoder!r}; choose sarl or gcn")
    return QNetwork(enc, head_dims=cfg.head_dims, n_actions=n_actions)


def build_flow(latent_dim: int, cfg: FlowConfig, n_actions: int = N_ACTIONS) -> LatentFlow:
    """The conditional spline flow p(h | a) sized by ``cfg``."""
    return LatentFlow(
        latent_dim=latent_dim,
        n_actions=n_actions,
        num_layers=cfg.num_layers,
        hidden_features=cfg.hidden_features,
        num_blocks=cfg.num_blocks,
        num_bins=cfg.num_bins,
        tail_bound=cfg.tail_bound,
        context_dim=cfg.context_dim,
    )


def build_ldm(latent_dim: int, cfg: LDMConfig, n_actions: int = N_ACTIONS) -> LDMNetwork:
    """The G network sized by ``cfg``."""
    return LDMNetwork(latent_dim=latent_dim, n_actions=n_actions, hidden_dims=cfg.hidden_dims)
