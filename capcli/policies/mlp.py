"""MLP actor: each robot's own input -> 4 hidden layers -> 5 logits; no communication."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from capcli.envs.api import NUM_ACTIONS, Team
from capcli.policies.features import Extra, actor_inputs, extra_dim


def layer(in_dim: int, out_dim: int, std: float = 2**0.5, bias: bool = True) -> nn.Linear:
    """Orthogonal init (CleanRL's PPO default); small ``std`` on output layers keeps early policies near uniform."""
    linear = nn.Linear(in_dim, out_dim, bias=bias)
    nn.init.orthogonal_(linear.weight, std)
    if bias:
        nn.init.zeros_(linear.bias)
    return linear


class MLPActor(nn.Module):
    def __init__(self, obs_dim: int, cap_dim: int, extra: Extra, hidden: int = 64, layers: int = 4):
        super().__init__()
        self.extra, self.cap_dim = extra, cap_dim
        dims = [obs_dim + extra_dim(extra, cap_dim)] + [hidden] * layers
        body: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            body += [layer(d_in, d_out), nn.ReLU()]
        self.net = nn.Sequential(*body, layer(hidden, NUM_ACTIONS, std=0.01))

    def inputs(self, obs: torch.Tensor, team: Team) -> torch.Tensor:
        """``(B, N, obs_dim + E)``: what ``forward_inputs`` takes (built once per PPO update, not per minibatch)."""
        return actor_inputs(self.extra, obs, team, self.cap_dim)

    def forward_inputs(self, x: torch.Tensor, adjacency: torch.Tensor | None = None) -> torch.Tensor:
        return self.net(x)

    def forward(self, obs: torch.Tensor, team: Team, adjacency: torch.Tensor | None = None) -> torch.Tensor:
        """``obs`` (B, N, obs_dim) -> logits (B, N, 5). ``adjacency`` is ignored (no communication)."""
        return self.net(self.inputs(obs, team))


def build_id_mlp(obs_dim: int, cap_dim: int, config: Any) -> MLPActor:
    return MLPActor(obs_dim, cap_dim, Extra.ID, config.hidden)


def build_ca_mlp(obs_dim: int, cap_dim: int, config: Any) -> MLPActor:
    return MLPActor(obs_dim, cap_dim, Extra.CAPABILITY, config.hidden)
