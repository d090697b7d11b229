"""Encoders: shapes, invariance to the order of humans, padding humans change nothing."""

from __future__ import annotations

import pytest
import torch

from crowdlens.models.encoders import GCNEncoder, SARLEncoder
from crowdlens.models.q_network import QNetwork
from crowdlens.train.features import torch_init_scope


def make_encoder(kind: str, *, randn_init: bool = False) -> SARLEncoder | GCNEncoder:
    with torch_init_scope(0):
        if kind == "sarl":
            return SARLEncoder(self_dim=6, human_dim=7, mlp1_dims=(150, 100), mlp2_dims=(100, 50), attention_dims=(100, 100))
        return GCNEncoder(self_dim=6, human_dim=7, embed_dims=(64, 32), num_layers=2, randn_init=randn_init)


def ego_batch(batch: int, n: int, seed: int) -> torch.Tensor:
    """Random ego rows whose first 6 features are shared across a state's rows, as ego_rows makes them."""
    gen = torch.Generator().manual_seed(seed)
    rows = torch.randn(batch, n, 13, generator=gen)
    rows[:, :, :6] = torch.randn(batch, 1, 6, generator=gen)
    return rows


@pytest.mark.parametrize(("kind", "latent_dim"), [("sarl", 56), ("gcn", 32)])
def test_latent_shape_and_attention(kind: str, latent_dim: int) -> None:
    enc = make_encoder(kind)
    obs = ego_batch(5, 4, seed=1)
    mask = torch.tensor([[True, True, True, True], [True, False, True, False]] + [[True] * 4] * 3)
    out = enc.encode(obs, mask)
    assert enc.latent_dim == latent_dim
    assert out.latent.shape == (5, latent_dim)
    assert out.attention.shape == (5, 4)
    assert torch.all(out.attention[1, ~mask[1]] == 0.0)
    if kind == "sarl":
        torch.testing.assert_close(out.attention.sum(dim=1), torch.ones(5))
        # h starts with the robot's self features (row 0).
        torch.testing.assert_close(out.latent[:, :6], obs[:, 0, :6])


@pytest.mark.parametrize("kind", ["sarl", "gcn"])
def test_invariant_to_human_order(kind: str) -> None:
    enc = make_encoder(kind)
    obs = ego_batch(8, 5, seed=2)
    mask = torch.rand(8, 5, generator=torch.Generator().manual_seed(3)) > 0.3
    mask[:, 0] = True
    perm = torch.tensor([3, 0, 4, 1, 2])
    a = enc.encode(obs, mask)
    b = enc.encode(obs[:, perm], mask[:, perm])
    torch.testing.assert_close(a.latent, b.latent, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.attention[:, perm], b.attention, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("kind", ["sarl", "gcn"])
def test_padding_humans_change_nothing(kind: str) -> None:
    enc = make_encoder(kind)
    obs = ego_batch(6, 3, seed=4)
    mask = torch.ones(6, 3, dtype=torch.bool)
    padded = torch.cat([obs, torch.full((6, 2, 13), float("nan"))], dim=1)
    padded[:, 3:, :6] = obs[:, :1, :6]  # the self features are present in every row
    padded[2, 4] = 1e6  # garbage, not only NaN
    padded_mask = torch.cat([mask, torch.zeros(6, 2, dtype=torch.bool)], dim=1)
    a = enc.encode(obs, mask)
    b = enc.encode(padded, padded_mask)
    assert torch.isfinite(b.latent).all()
    torch.testing.assert_close(a.latent, b.latent, atol=1e-5, rtol=1e-5)
    assert torch.all(b.attention[:, 3:] == 0.0)


@pytest.mark.parametrize("kind", ["sarl", "gcn"])
def test_scene_without_humans_is_finite(kind: str) -> None:
    enc = make_encoder(kind)
    obs = ego_batch(2, 3, seed=5)
    mask = torch.zeros(2, 3, dtype=torch.bool)
    out = enc.encode(obs, mask)
    assert torch.isfinite(out.latent).all()
    if kind == "sarl":
        assert torch.all(out.latent[:, 6:] == 0.0)  # no crowd feature


def test_gcn_randn_init_and_gradients_through_skip_connection() -> None:
    for randn_init in (False, True):
        enc = make_encoder("gcn", randn_init=randn_init)
        net = QNetwork(enc, head_dims=(16,), n_actions=81)
        obs = ego_batch(4, 3, seed=6)
        mask = torch.ones(4, 3, dtype=torch.bool)
        net.q_values(obs, mask).sum().backward()  # RGL's in-place skip add would raise here
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())


def test_q_network_outputs_agree() -> None:
    net = QNetwork(make_encoder("sarl"), head_dims=(150, 100, 100), n_actions=81)
    obs = ego_batch(3, 4, seed=7)
    mask = torch.ones(3, 4, dtype=torch.bool)
    out = net(obs, mask)
    assert out.q.shape == (3, 81)
    torch.testing.assert_close(out.q, net.q_values(obs, mask))
    torch.testing.assert_close(out.latent, net.latent(obs, mask))
    with pytest.raises(ValueError, match="obs must be"):
        net(obs[..., :12], mask)
