"""Centralised critic (training only): every robot's actor input + the robot's one-hot index -> value.

    V_i = MLP(concat(x_1, ..., x_N, onehot(i)))      MLP: 64 -> 64 -> 1

The first layer is split into a joint part (computed once per team) plus a per-index bias row,
which equals one Linear over the concatenation without building N copies of the joint input.
The critic is tied to the training team size.
"""

from __future__ import annotations

import torch
from torch import nn

from capcli.envs.api import Team
from capcli.policies.features import Extra, actor_inputs, extra_dim
from capcli.policies.mlp import layer


class CentralCritic(nn.Module):
    def __init__(self, obs_dim: int, cap_dim: int, extra: Extra, team_size: int, hidden: int = 64):
        super().__init__()
        self.extra, self.cap_dim, self.team_size = extra, cap_dim, team_size
        joint_dim = team_size * (obs_dim + extra_dim(extra, cap_dim))
        self.joint = layer(joint_dim, hidden)
        self.index = nn.Parameter(torch.zeros(team_size, hidden))  # the one-hot index's weight columns
        nn.init.orthogonal_(self.index, 2**0.5)
        self.rest = nn.Sequential(nn.ReLU(), layer(hidden, hidden), nn.ReLU(), layer(hidden, 1, std=1.0))

    def forward_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` (B, N, obs_dim + E): the actor inputs (``actor.inputs``) -> values (B, N)."""
        if x.shape[1] != self.team_size:
            raise ValueError(f"the centralised critic was built for teams of {self.team_size}, got {x.shape[1]} robots")
        joint = self.joint(x.flatten(1))  # (B, H)
        return self.rest(joint.unsqueeze(1) + self.index).squeeze(-1)

    def forward(self, obs: torch.Tensor, team: Team) -> torch.Tensor:
        """``obs`` (B, N, obs_dim) -> values (B, N)."""
        return self.forward_inputs(actor_inputs(self.extra, obs, team, self.cap_dim))
