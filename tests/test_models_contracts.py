"""One contract for every trainable model: an update returns finite floats, gradients reach every
parameter, outputs have the right shapes (d3rlpy ``algo_tester`` style, tiny dimensions)."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import pytest
import torch
from torch import nn

from crowdlens.config import CQLConfig, FlowConfig, LDMConfig
from crowdlens.train.cql import build_q_network, cql_update, double_dqn_targets
from crowdlens.train.features import TransitionTensors, torch_init_scope
from crowdlens.train.flow import build_flow, flow_nll
from crowdlens.train.ldm import LDMBatch, build_ldm, ldm_update

TINY_CQL = CQLConfig(head_dims=(16,), sarl_mlp1_dims=(16, 8), sarl_mlp2_dims=(8, 4), sarl_attention_dims=(8,), gcn_embed_dims=(8, 8))


def batch_of(b: int, n: int, seed: int) -> TransitionTensors:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, n, 13, generator=gen)
    mask = torch.rand(b, n, generator=gen) > 0.2
    return TransitionTensors(
        obs=obs,
        mask=mask,
        next_obs=torch.randn(b, n, 13, generator=gen),
        next_mask=mask.clone(),
        action=torch.randint(0, 81, (b,), generator=gen),
        reward=torch.randn(b, generator=gen),
        terminal=torch.rand(b, generator=gen) > 0.8,
        discount=torch.full((b,), 0.97),
        episode=torch.zeros(b, dtype=torch.long),
    )


def assert_update_contract(module: nn.Module, update: Callable[[], dict[str, torch.Tensor]]) -> None:
    before = copy.deepcopy(module.state_dict())
    metrics = update()
    assert metrics, "an update reports metrics"
    for name, value in metrics.items():
        assert value.ndim == 0, name
        assert math.isfinite(float(value)), name
    for name, param in module.named_parameters():
        assert param.grad is not None, f"no gradient reaches {name}"
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, f"zero gradient at {name}"
    changed = [k for k, v in module.state_dict().items() if not torch.equal(v, before[k])]
    assert changed, "the update changed no weight"


@pytest.mark.parametrize("encoder", ["sarl", "gcn"])
def test_q_network_update_contract(encoder: str) -> None:
    with torch_init_scope(0):
        net = build_q_network(encoder, TINY_CQL)
    target = copy.deepcopy(net)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    batch = batch_of(64, 4, seed=1)
    with torch.no_grad():
        next_q = target.q_values(batch.next_obs, batch.next_mask)
    assert next_q.shape == (64, 81)
    assert_update_contract(net, lambda: cql_update(net, opt, batch, next_q, TINY_CQL).named())


def test_flow_update_contract() -> None:
    with torch_init_scope(0):
        flow = build_flow(5, FlowConfig(num_layers=2, hidden_features=16))
    opt = torch.optim.Adam(flow.parameters(), lr=1e-3)
    # Every action appears, so every embedding row gets a gradient.
    action = torch.arange(81).repeat(2)
    z = torch.randn(action.shape[0], 5, generator=torch.Generator().manual_seed(2))

    def update() -> dict[str, torch.Tensor]:
        loss = flow_nll(flow, z, action)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return {"nll": loss.detach()}

    assert_update_contract(flow, update)
    assert flow.energy(z[:7], action[:7]).shape == (7,)


def test_ldm_update_contract() -> None:
    cfg = LDMConfig(hidden_dims=(16, 16))
    with torch_init_scope(0):
        net = build_ldm(6, cfg, n_actions=81)
    target = copy.deepcopy(net)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(3)
    batch = LDMBatch(
        latent=torch.randn(64, 6, generator=gen),
        action=torch.randint(0, 81, (64,), generator=gen),
        energy=torch.randn(64, generator=gen),
        next_latent=torch.randn(64, 6, generator=gen),
        terminal=torch.rand(64, generator=gen) > 0.8,
        next_action=torch.randint(-1, 81, (64,), generator=gen),
    )
    assert net(batch.latent).shape == (64, 81)
    target_before = copy.deepcopy(target.state_dict())
    assert_update_contract(net, lambda: ldm_update(net, target, opt, batch, cfg, warm_start=False).named())
    moved = [k for k, v in target.state_dict().items() if not torch.equal(v, target_before[k])]
    assert moved, "the Polyak step moves the target net"


def test_double_dqn_targets_by_hand() -> None:
    reward = torch.tensor([0.5, 1.0, -0.25])
    discount = torch.tensor([0.9, 0.9, 0.8])
    terminal = torch.tensor([False, True, False])
    online = torch.tensor([[0.0, 2.0], [5.0, 0.0], [1.0, 0.0]])  # picks actions 1, 0, 0
    target = torch.tensor([[10.0, 3.0], [float("inf"), 7.0], [4.0, 100.0]])
    y = double_dqn_targets(reward, discount, terminal, online, target)
    torch.testing.assert_close(y, torch.tensor([0.5 + 0.9 * 3.0, 1.0, -0.25 + 0.8 * 4.0]))
