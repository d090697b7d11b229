"""The ensemble's decision rule (paper §V.B, after ThriftyDAgger): mean advantage and novelty.

A_k(s, a) = Q_k(s, a) − Σ_a' softmax(Q_k(s, ·))_a' · Q_k(s, a') removes each member's own
(Boltzmann) baseline, so members with different offsets vote on equal terms; the ensemble takes
argmax_a mean_k A_k(s, a). Its novelty is the std over members of Q_k(s, a*) at that action.
"""

from __future__ import annotations

import torch
from torch import Tensor


def ensemble_choice(q: Tensor) -> tuple[Tensor, Tensor]:
    """The ensemble's action (B,) and novelty (B,) from the members' Q-values ``q`` (K, B, A)."""
    baseline = (torch.softmax(q, dim=2) * q).sum(dim=2, keepdim=True)  # (K, B, 1)
    action = (q - baseline).mean(dim=0).argmax(dim=1)  # (B,)
    chosen = q.gather(2, action[None, :, None].expand(q.shape[0], -1, 1))[..., 0]  # (K, B)
    return action, chosen.std(dim=0)
