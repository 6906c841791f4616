"""``ca_attn``: CA+CC(GNN) with attention over teammates' messages instead of their sum.

    e_i = ReLU(W_enc [o_i, c_i])                      the capability enters the encoder: it is communicated
    a_ij = softmax_{j in N(i) and i}(q_i . k_j / sqrt(d))   per head, over i's neighbours and itself
    h_i = ReLU(W_out concat_heads(sum_j a_ij v_j))
    logits_i = head([e_i, h_i])

Like capcli's GNN it works for any team size and is permutation equivariant; like every actor it takes a
capability vector of the size it was built for only (docs/extending.md, "Capabilities of another size").
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from capcli.envs.api import NUM_ACTIONS, Team
from capcli.policies.features import Extra, actor_inputs
from capcli.policies.mlp import layer


class AttentionActor(nn.Module):
    def __init__(self, obs_dim: int, cap_dim: int, hidden: int = 64, heads: int = 2):
        super().__init__()
        self.cap_dim, self.heads, self.head_dim = cap_dim, heads, hidden // heads
        self.encoder = nn.Sequential(layer(obs_dim + cap_dim, hidden), nn.ReLU())
        self.qkv = layer(hidden, 3 * hidden, std=1.0)
        self.out = nn.Sequential(layer(hidden, hidden), nn.ReLU())
        self.head = nn.Sequential(layer(2 * hidden, hidden), nn.ReLU(), layer(hidden, NUM_ACTIONS, std=0.01))

    def inputs(self, obs: torch.Tensor, team: Team) -> torch.Tensor:
        return actor_inputs(Extra.CAPABILITY, obs, team, self.cap_dim)

    def forward_inputs(self, x: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
        e = self.encoder(x)
        b, n, _ = e.shape
        q, k, v = self.qkv(e).view(b, n, 3, self.heads, self.head_dim).unbind(2)  # each (B, N, H, D)
        scores = torch.einsum("bihd,bjhd->bhij", q, k) / self.head_dim**0.5
        hears = adjacency.bool() | torch.eye(n, dtype=torch.bool, device=x.device)  # itself too
        weights = scores.masked_fill(~hears.unsqueeze(1), float("-inf")).softmax(-1)
        h = torch.einsum("bhij,bjhd->bihd", weights, v).reshape(b, n, -1)
        return self.head(torch.cat([e, self.out(h)], dim=-1))

    def forward(self, obs: torch.Tensor, team: Team, adjacency: torch.Tensor) -> torch.Tensor:
        return self.forward_inputs(self.inputs(obs, team), adjacency)


def build(obs_dim: int, cap_dim: int, config: Any) -> AttentionActor:
    """The spec's builder: ``config`` is an ``AttnConfig`` (hidden, heads)."""
    return AttentionActor(obs_dim, cap_dim, config.hidden, config.heads)
