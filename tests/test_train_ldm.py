"""LDM: targets and loss by hand, and the learned G matches the exact fixed point on a chain MDP."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from crowdlens.config import LDMConfig
from crowdlens.models.ldm import LDMNetwork
from crowdlens.train.ldm import LDMBatch, LDMTraining, energy_labels, ldm_loss, ldm_targets, needs_argmin, next_data_actions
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
    # SARSA-style: the data's next action (−1: none in the data, the argmin instead)
    sarsa = ldm_targets(energy, terminal, online, target, gamma=1.0, next_action=torch.tensor([1, 0, 0, -1]))
    torch.testing.assert_close(sarsa, torch.tensor([1.0, 7.0, 2.0, 6.0]))
    # Where every non-terminal row has a data next action (the terminal one need not), the online G
    # is not read: leaving it out gives the same targets; a row that needs the argmin refuses.
    complete = torch.tensor([1, 0, -1, 0])
    assert not needs_argmin(terminal, complete) and needs_argmin(terminal, torch.tensor([1, 0, 0, -1])) and needs_argmin(terminal, None)
    for gamma in (1.0, 0.5):
        assert torch.equal(
            ldm_targets(energy, terminal, None, target, gamma=gamma, next_action=complete),
            ldm_targets(energy, terminal, online, target, gamma=gamma, next_action=complete),
        )
    with pytest.raises(ValueError, match="next_g_online is needed"):
        ldm_targets(energy, terminal, None, target, gamma=1.0, next_action=torch.tensor([1, 0, 0, -1]))


def test_next_data_actions_follow_each_episode() -> None:
    episode = torch.tensor([3, 1, 3, 1, 3])
    step = torch.tensor([1, 0, 0, 1, 2])
    action = torch.tensor([10, 20, 30, 40, 50])
    # episode 3: steps 0, 1, 2 take 30, 10, 50; episode 1: 20, 40
    torch.testing.assert_close(next_data_actions(episode, step, action), torch.tensor([50, 40, 10, -1, -1]))


def test_conditional_energy_drops_the_action_prior() -> None:
    log_prior = torch.log(torch.tensor([0.5, 0.25, 0.25]))
    energy = torch.tensor([3.0, 4.0])
    action = torch.tensor([0, 2])
    torch.testing.assert_close(energy_labels(energy, action, log_prior, "joint"), energy)
    torch.testing.assert_close(energy_labels(energy, action, log_prior, "conditional"), energy + log_prior[action])


def test_conservative_term_lowers_data_action_and_raises_the_rest() -> None:
    g = torch.tensor([[1.0, 2.0, 0.5]], requires_grad=True)
    terms = ldm_loss(g, torch.tensor([0]), torch.tensor([1.0]), beta=1.0)
    terms.loss.backward()
    assert g.grad is not None
    expected = torch.tensor([[1.0, 0.0, 0.0]]) - torch.softmax(-g.detach(), dim=1)
    torch.testing.assert_close(g.grad, expected)  # the TD part is zero: G(h, a) = B
    assert float(terms.cql_term.detach()) >= 0.0


def chain_mdp(n_states: int, seed: int, *, backup: str = "min", gamma: float = 1.0) -> tuple[LDMBatch, torch.Tensor]:
    """States 0…S−1 (one-hot latents), action a moves s → min(s + 1 + a, S − 1); reaching S − 1 ends.

    The dataset's next action at state s is a fixed random choice per state (what a behaviour
    policy took). Returns the data (every state-action pair of states 0…S−2) and the exact G* of
    the variant's operator by value iteration: a' = argmin (``min``) or the data's (``data``),
    and Fisac's discount (1 − γ)E + γ·max{E, G'}.
    """
    gen = torch.Generator().manual_seed(seed)
    states = torch.arange(n_states - 1).repeat_interleave(2)
    actions = torch.tensor([0, 1]).repeat(n_states - 1)
    nxt = torch.clamp(states + 1 + actions, max=n_states - 1)
    terminal = nxt == n_states - 1
    energy_table = torch.rand(n_states - 1, 2, generator=gen) * 5.0
    behaviour = torch.cat([torch.randint(0, 2, (n_states - 1,), generator=gen), torch.zeros(1, dtype=torch.int64)])
    energy = energy_table[states, actions]
    next_action = torch.where(terminal, -1, behaviour[nxt])
    g = energy_table.clone()
    for _ in range(200 * n_states):  # G ← (1 − γ)E + γ·max{E, G(s', a')}, terminal: G = E
        padded = torch.cat([g, torch.zeros(1, 2)])
        g_next = padded.min(dim=1).values[nxt] if backup == "min" else padded[nxt, behaviour[nxt]]
        backed = (1 - gamma) * energy + gamma * torch.maximum(energy, g_next)
        g = torch.where(terminal, energy, backed).reshape(n_states - 1, 2)
    eye = torch.eye(n_states)
    return LDMBatch(eye[states], actions, energy, eye[nxt], terminal, next_action), g.reshape(-1)


def fit_ldm(data: LDMBatch, cfg: LDMConfig, *, n_actions: int, seed: int) -> LDMNetwork:
    """The LDM's steps alone: no run directory, no logs."""
    algo = LDMTraining(data, cfg, n_actions=n_actions, seed=seed, timer=PhaseTimer())
    for step in range(cfg.total_steps):
        algo.update(step)
    return algo.net.eval()


@pytest.mark.parametrize(("backup", "gamma"), [("min", 1.0), ("data", 1.0), ("min", 0.8), ("min", 0.95), ("data", 0.9)])
def test_learned_g_matches_value_iteration_on_a_chain(backup: str, gamma: float) -> None:
    data, g_star = chain_mdp(7, seed=0, backup=backup, gamma=gamma)
    assert torch.any(g_star > data.energy + 0.5), "the chain must have pairs the backup raises"
    cfg = LDMConfig(
        backup=backup,  # type: ignore[arg-type]
        gamma=gamma,
        hidden_dims=(64, 64),
        beta=0.0,
        lr=3e-3,
        batch_size=32,
        warm_start_steps=200,
        n_steps=400,  # 600 updates in all fit G* to within 1e-5 in each case, 20 leave it 0.64 off (measured)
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
