"""Would one batched module make the 4-member ensemble cheap? (issue 9: 4 members ≤ 2× one member)

    python benchmarks/ensemble_stacked.py [--threads 1] [--json]

Times the compute of one CQL step (a no-grad forward at the next states, a forward and backward at
the states; no optimizer, no sampling) of the SARL Q-network at batch 256 with 4 humans, for:

* one member (the policy's ``QNetwork``);
* 4 members one after another (what ``CQLTraining`` does);
* 4 members as one module with stacked weights: every Linear of the encoder and head becomes one
  ``baddbmm`` over the member axis, so each layer is a single kernel call for all members.

The stacked forward is a throwaway of this script (same layer sizes and operations as
``SARLEncoder`` + head, not bit-identical to them); it is not used by training. Inputs are random:
only the timing matters. Each figure is the best of 5 runs of 50 steps after 20 warm-up steps.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import torch
from torch import Tensor, nn

from crowdlens.config import CQLConfig
from crowdlens.models.build import build_q_network
from crowdlens.models.q_network import QNetwork

MEMBERS, BATCH, HUMANS, ROW = 4, 256, 4, 13
Stacked = list[tuple[Tensor, Tensor]]


def stacked_layers(layer_lists: list[list[nn.Linear]]) -> Stacked:
    """(K, in, out) weights and (K, 1, out) biases of the members' corresponding Linear layers."""
    return [
        (
            torch.stack([lin.weight.T.detach() for lin in same]).requires_grad_(),
            torch.stack([lin.bias.detach() for lin in same])[:, None, :].requires_grad_(),
        )
        for same in zip(*layer_lists, strict=True)
    ]


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def apply(x: Tensor, layers: Stacked, *, last_relu: bool) -> Tensor:
    for i, (w, b) in enumerate(layers):
        x = torch.baddbmm(b, x, w)
        if i < len(layers) - 1 or last_relu:
            x = torch.relu(x)
    return x


class StackedSARL:
    """K SARL Q-networks as stacked weights (the members' own initial weights)."""

    def __init__(self, nets: list[QNetwork]) -> None:
        self.mlp1 = stacked_layers([linears(n.encoder.mlp1) for n in nets])
        self.mlp2 = stacked_layers([linears(n.encoder.mlp2) for n in nets])
        self.attention = stacked_layers([linears(n.encoder.attention) for n in nets])
        self.head = stacked_layers([linears(n.head) for n in nets])
        self.k = len(nets)

    def parameters(self) -> list[Tensor]:
        return [t for layers in (self.mlp1, self.mlp2, self.attention, self.head) for pair in layers for t in pair]

    def q_values(self, obs: Tensor) -> Tensor:
        """(K, B, A) Q-values of ego rows (B, N, 13) without padding."""
        k, (b, n, d) = self.k, obs.shape
        e = apply(obs.reshape(1, b * n, d).expand(k, -1, -1), self.mlp1, last_relu=True)  # (K, BN, E)
        e_dim = e.shape[-1]
        global_state = e.view(k, b, n, e_dim).mean(2)  # (K, B, E)
        w0, b0 = self.attention[0]
        per_state = torch.baddbmm(b0, global_state, w0[:, e_dim:, :])  # (K, B, A1)
        pre = torch.bmm(e, w0[:, :e_dim, :]).view(k, b, n, -1) + per_state[:, :, None, :]
        scores = apply(torch.relu(pre).view(k, b * n, -1), self.attention[1:], last_relu=False).view(k, b, n)
        features = apply(e, self.mlp2, last_relu=False).view(k, b, n, -1)
        crowd = (torch.softmax(scores, 2)[..., None] * features).sum(2)
        latent = torch.cat([obs[None, :, 0, :6].expand(k, -1, -1), crowd], -1)
        return apply(latent, self.head, last_relu=False)


def best_ms(step: Callable[[], None]) -> float:
    for _ in range(20):
        step()
    runs = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(50):
            step()
        runs.append((time.perf_counter() - start) / 50 * 1e3)
    return min(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    nets = [build_q_network("sarl", CQLConfig()) for _ in range(MEMBERS)]
    obs, next_obs = torch.randn(BATCH, HUMANS, ROW), torch.randn(BATCH, HUMANS, ROW)
    mask = torch.ones(BATCH, HUMANS, dtype=torch.bool)
    action = torch.randint(0, 81, (BATCH,))

    def member_step(net: QNetwork) -> None:
        with torch.no_grad():
            net.q_values(next_obs, mask)
        q = net.q_values(obs, mask)
        loss = q.gather(1, action[:, None]).mean() + torch.logsumexp(q, 1).mean()
        net.zero_grad(set_to_none=True)
        loss.backward()

    def sequential_step() -> None:
        for net in nets:
            member_step(net)

    stacked = StackedSARL(nets)

    def stacked_step() -> None:
        with torch.no_grad():
            stacked.q_values(next_obs)
        q = stacked.q_values(obs)
        loss = MEMBERS * (q.gather(2, action[None, :, None].expand(MEMBERS, -1, 1)).mean() + torch.logsumexp(q, 2).mean())
        for p in stacked.parameters():
            p.grad = None
        loss.backward()

    one = best_ms(lambda: member_step(nets[0]))
    sequential = best_ms(sequential_step)
    batched = best_ms(stacked_step)
    report = {
        "threads": args.threads,
        "one_member_ms": round(one, 2),
        "sequential_ms": round(sequential, 2),
        "stacked_ms": round(batched, 2),
        "sequential_over_one": round(sequential / one, 2),
        "stacked_over_one": round(batched / one, 2),
    }
    if args.json:
        print(json.dumps(report))
        return
    print(
        f"{args.threads} thread(s), one CQL step's compute: one member {one:.2f} ms, 4 members in turn {sequential:.2f} ms "
        f"({sequential / one:.2f}×), 4 members stacked {batched:.2f} ms ({batched / one:.2f}×; bar ≤ 2×)"
    )


if __name__ == "__main__":
    main()
