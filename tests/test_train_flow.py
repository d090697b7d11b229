"""Flow: a normalized density in latent units, lower held-out NLL in distribution than shifted."""

from __future__ import annotations

import math

import pytest
import torch

from crowdlens.config import FlowConfig
from crowdlens.models.flow import LatentFlow
from crowdlens.train.features import episode_ranges, episode_split, torch_init_scope
from crowdlens.train.flow import EnergyStats, action_log_prior, build_flow, cosine_lr, flow_nll, latent_standardization

CFG = FlowConfig(num_layers=2, hidden_features=32, num_bins=8, tail_bound=5.0, context_dim=4)


def two_mode_data(n: int, dim: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Latents whose distribution depends on a binary action: N(2, 0.5²) for a = 0, N(−1, 0.3²) for a = 1."""
    gen = torch.Generator().manual_seed(seed)
    action = torch.randint(0, 2, (n,), generator=gen)
    centre = torch.where(action == 0, 2.0, -1.0).unsqueeze(1)
    scale = torch.where(action == 0, 0.5, 0.3).unsqueeze(1)
    return centre + scale * torch.randn(n, dim, generator=gen), action


def fit(dim: int, steps: int, seed: int = 0) -> tuple[LatentFlow, torch.Tensor, torch.Tensor]:
    h, a = two_mode_data(2048, dim, seed)
    with torch_init_scope(seed):
        flow = build_flow(dim, CFG, n_actions=2)
    mean, std = latent_standardization(h, CFG.min_std)
    flow.set_statistics(mean, std, action_log_prior(a, 2))
    opt = torch.optim.Adam(flow.parameters(), lr=3e-3)
    z = flow.standardize(h)
    gen = torch.Generator().manual_seed(seed + 1)
    for _ in range(steps):
        idx = torch.randint(0, h.shape[0], (256,), generator=gen)
        loss = flow_nll(flow, z[idx], a[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return flow.eval(), h, a


@pytest.mark.parametrize("dim", [1, 2])
def test_density_integrates_to_one(dim: int) -> None:
    flow, _, _ = fit(dim, steps=150)
    step = 0.02 if dim == 1 else 0.05
    axis = torch.arange(-6.0, 7.0, step)
    grid = axis.unsqueeze(1) if dim == 1 else torch.cartesian_prod(axis, axis)
    for action in (0, 1):
        with torch.no_grad():
            log_p = flow.log_prob(grid, torch.full((grid.shape[0],), action))
        mass = float(torch.exp(log_p).sum()) * step**dim
        assert mass == pytest.approx(1.0, abs=0.02)


def test_heldout_in_distribution_beats_shifted() -> None:
    flow, _, _ = fit(2, steps=150)
    held, action = two_mode_data(512, 2, seed=99)  # fresh samples of the same distribution
    with torch.no_grad():
        nll_in = float(-flow.log_prob(held, action).mean())
        nll_shift = float(-flow.log_prob(held + 1.5, action).mean())
        nll_wrong_action = float(-flow.log_prob(held, 1 - action).mean())
    assert nll_in < nll_shift - 1.0
    assert nll_in < nll_wrong_action - 1.0


def test_energy_adds_the_action_prior() -> None:
    flow, h, a = fit(1, steps=5)
    log_prior = action_log_prior(a, 2)
    counts = torch.bincount(a, minlength=2).double()
    torch.testing.assert_close(log_prior.double(), torch.log((counts + 1) / (counts.sum() + 2)), atol=1e-6, rtol=0)
    with torch.no_grad():
        torch.testing.assert_close(flow.energy(h[:9], a[:9]), -flow.log_prob(h[:9], a[:9]) - log_prior[a[:9]])


def test_standardization_floors_constant_features() -> None:
    h = torch.cat([torch.randn(100, 1), torch.full((100, 1), 0.3)], dim=1)
    mean, std = latent_standardization(h, 1e-3)
    assert float(std[1]) == pytest.approx(1e-3)
    assert float(mean[1]) == pytest.approx(0.3)


def test_episode_split_keeps_episodes_whole() -> None:
    episode = torch.repeat_interleave(torch.arange(20), 5)
    train, held = episode_split(episode, 0.1, seed=0)
    assert int(held.sum()) == 10  # two whole episodes
    assert set(episode[train].tolist()).isdisjoint(episode[held].tolist())
    again = episode_split(episode, 0.1, seed=0)
    assert torch.equal(again[1], held)


def test_episode_ranges_merge_consecutive_seeds() -> None:
    assert episode_ranges(torch.tensor([5, 3, 4, 4, 9, 10, 12])) == ((3, 6), (9, 11), (12, 13))


def test_cosine_lr_and_stats() -> None:
    assert cosine_lr(0, 100, 1e-3, 1e-4) == pytest.approx(1e-3)
    assert cosine_lr(100, 100, 1e-3, 1e-4) == pytest.approx(1e-4)
    stats = EnergyStats.of(torch.tensor([1.0, 2.0, 3.0]))
    assert stats.m == pytest.approx(2.0)
    assert stats.sigma == pytest.approx(math.sqrt(2 / 3))
    assert stats.threshold(-0.5) == pytest.approx(2.0 - 0.5 * math.sqrt(2 / 3))
