"""LDM: targets and loss by hand, and the learned G matches the exact fixed point on a chain MDP."""

from __future__ import annotations

import dataclasses

import torch

from crowdlens.config import LDMConfig
from crowdlens.models.ldm import LDMNetwork
from crowdlens.train.ldm import LDMBatch, LDMTraining, ldm_loss, ldm_targets
from crowdlens.train.resources import torch_threads
from crowdlens.train.sinks import PhaseTimer


def test_ldm_targets_by_hand() -> None:
    energy = torch.tensor([1.0, 5.0, 2.0, 3.0])
    terminal = torch.tensor([False, False, True, False])
    online = torch.tensor([[0.0, 1.0], [2.0, -1.0], [0.0, 0.0], [9.0, 8.0]])  # argmin: 0, 1, -, 1
    target = torch.tensor([[4.0, 0.0], [7.0, 3.0], [100.0, 100.0], [0.0, 6.0]])
    b = ldm_targets(energy, terminal, online, target, gamma=1.0)
    torch.testing.assert_close(b, torch.tensor([4.0, 5.0, 2.0, 6.0]))
    discounted = ldm_targets(energy, terminal, online, target, gamma=0.5)
    torch.testing.assert_close(discounted, torch.tensor([2.5, 5.0, 2.0, 4.5]))


def test_conservative_term_lowers_data_action_and_raises_the_rest() -> None:
    g = torch.tensor([[1.0, 2.0, 0.5]], requires_grad=True)
    terms = ldm_loss(g, torch.tensor([0]), torch.tensor([1.0]), beta=1.0)
    terms.loss.backward()
    assert g.grad is not None
    expected = torch.tensor([[1.0, 0.0, 0.0]]) - torch.softmax(-g.detach(), dim=1)
    torch.testing.assert_close(g.grad, expected)  # the TD part is zero: G(h, a) = B
    assert float(terms.cql_term.detach()) >= 0.0


def chain_mdp(n_states: int, seed: int) -> tuple[LDMBatch, torch.Tensor]:
    """States 0…S−1 (one-hot latents), action a moves s → min(s + 1 + a, S − 1); reaching S − 1 ends.

    Returns the data (every state-action pair of states 0…S−2) and the exact G* by value iteration.
    """
    gen = torch.Generator().manual_seed(seed)
    states = torch.arange(n_states - 1).repeat_interleave(2)
    actions = torch.tensor([0, 1]).repeat(n_states - 1)
    nxt = torch.clamp(states + 1 + actions, max=n_states - 1)
    terminal = nxt == n_states - 1
    energy_table = torch.rand(n_states - 1, 2, generator=gen) * 5.0
    energy = energy_table[states, actions]
    g = energy_table.clone()
    for _ in range(2 * n_states):  # G ← max{E, min_a' G(s', a')}, terminal: G = E
        best_next = torch.cat([g.min(dim=1).values, torch.zeros(1)])[nxt]
        g = torch.where(terminal, energy, torch.maximum(energy, best_next)).reshape(n_states - 1, 2)
    eye = torch.eye(n_states)
    return LDMBatch(eye[states], actions, energy, eye[nxt], terminal), g.reshape(-1)


def fit_ldm(data: LDMBatch, cfg: LDMConfig, *, n_actions: int, seed: int) -> LDMNetwork:
    """The LDM's steps alone: no run directory, no logs."""
    algo = LDMTraining(data, cfg, n_actions=n_actions, seed=seed, timer=PhaseTimer())
    for step in range(cfg.total_steps):
        algo.update(step)
    return algo.net.eval()


def test_learned_g_matches_value_iteration_on_a_chain() -> None:
    data, g_star = chain_mdp(7, seed=0)
    assert torch.any(g_star > data.energy + 0.5), "the chain must have pairs the backup raises"
    cfg = LDMConfig(
        hidden_dims=(64, 64),
        beta=0.0,
        lr=3e-3,
        batch_size=32,
        warm_start_steps=200,
        n_steps=1200,
        tau=0.05,
        log_every=100,
        checkpoint_every=500,
    )
    with torch_threads(1):
        net = fit_ldm(data, cfg, n_actions=2, seed=0)
    with torch.no_grad():
        g = net(data.latent).gather(1, data.action.unsqueeze(1)).squeeze(1)
    assert torch.max(torch.abs(g - g_star)) < 0.05


def test_beta_term_raises_unseen_actions() -> None:
    data, _ = chain_mdp(5, seed=1)
    keep = data.action == 0  # only action 0 is in the data
    seen = LDMBatch(*(t[keep] for t in data))
    cfg = LDMConfig(
        hidden_dims=(32,), lr=3e-3, batch_size=16, warm_start_steps=100, n_steps=400, tau=0.05, log_every=100, checkpoint_every=500
    )
    gaps = {}
    for beta in (0.0, 1.0):
        net = fit_ldm(seen, dataclasses.replace(cfg, beta=beta), n_actions=2, seed=0)
        with torch.no_grad():
            g = net(seen.latent)
        gaps[beta] = float((g[:, 1] - g[:, 0]).mean())
    assert gaps[1.0] > gaps[0.0] + 0.5
