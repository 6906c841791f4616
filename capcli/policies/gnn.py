"""GNN actor: encoder, one graph convolution over the env's adjacency, head (docs/architecture.md, "The rooms").

    e_i = ReLU(W_enc x_i)
    h_i = ReLU(sum_{j in N(i) and i} phi(e_j))      phi = Linear-ReLU-Linear
    logits_i = head(concat(e_i, h_i[, c_i]))        head = Linear-ReLU-Linear

``aggregation="reference"`` is the authors' code instead: the neighbours' encodings are summed
first (no self term), then a bias-free phi, with no outer ReLU:
    h_i = phi0(sum_{j in N(i)} e_j)                  phi0 = Linear-ReLU-Linear, no biases

``aggregation="mean"`` is the paper's layer with the neighbours' sum divided by their number, so what the
outer ReLU sees keeps its training scale on teams larger than the training teams (docs/results/converged,
"Why the GNNs collapse"): h_i = ReLU(mean_{j in N(i)} phi(e_j) + phi(e_i)).

The sum over neighbours is one batched matmul with (adjacency + I), so the actor works for
any team size and is permutation equivariant. ``extra_in_encoder`` decides whether the id or
capability is communicated (enters the encoder, CA+CC and ID) or only reaches the head (CA).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from capcli.envs.api import NUM_ACTIONS, Team
from capcli.policies.features import Extra, actor_inputs, extra_dim
from capcli.policies.mlp import layer

AGGREGATIONS = ("paper", "reference", "mean")


class GNNActor(nn.Module):
    def __init__(self, obs_dim: int, cap_dim: int, extra: Extra, extra_in_encoder: bool, hidden: int = 64,
                 aggregation: str = "paper"):
        super().__init__()
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"unknown GNN aggregation {aggregation!r}; expected one of {list(AGGREGATIONS)}")
        self.aggregation = aggregation
        self.message_degree: float | None = None
        """Diagnostic, never trained with: rescale each robot's sum over its neighbours to that of a robot with
        this many neighbours (the training degree, 3 on 4-robot teams); None = as trained."""
        self.extra, self.obs_dim, self.cap_dim, self.extra_in_encoder = extra, obs_dim, cap_dim, extra_in_encoder
        e_dim = extra_dim(extra, cap_dim)
        self.encoder = nn.Sequential(layer(obs_dim + (e_dim if extra_in_encoder else 0), hidden), nn.ReLU())
        bias = aggregation != "reference"
        self.phi = nn.Sequential(layer(hidden, hidden, bias=bias), nn.ReLU(), layer(hidden, hidden, bias=bias))
        head_in = 2 * hidden + (0 if extra_in_encoder else e_dim)
        self.head = nn.Sequential(layer(head_in, hidden), nn.ReLU(), layer(hidden, NUM_ACTIONS, std=0.01))

    def inputs(self, obs: torch.Tensor, team: Team) -> torch.Tensor:
        """``(B, N, obs_dim + E)``: own observation then id or capability (what ``forward_inputs`` takes)."""
        return actor_inputs(self.extra, obs, team, self.cap_dim)

    def forward_inputs(self, x: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
        """``x`` from ``inputs``, ``adjacency`` (B, N, N) bool or 0/1 float without self loops -> logits (B, N, 5)."""
        # The slice is a strided view: the matmul reads it in place, no copy.
        e = self.encoder(x if self.extra_in_encoder else x[..., : self.obs_dim])
        weights = adjacency.to(e.dtype)
        if self.aggregation == "mean" or self.message_degree is not None:
            degree = 1.0 if self.message_degree is None else self.message_degree
            weights = weights * (degree / weights.sum(-1, keepdim=True).clamp(min=1.0))
        if self.aggregation == "reference":
            h = self.phi(torch.bmm(weights, e))
        else:
            messages = self.phi(e)
            # Self term added explicitly: the env's adjacency has no self loops.
            h = torch.relu(torch.bmm(weights, messages) + messages)
        head_in = [e, h] if self.extra_in_encoder else [e, h, x[..., self.obs_dim :]]
        return self.head(torch.cat(head_in, dim=-1))

    def forward(self, obs: torch.Tensor, team: Team, adjacency: torch.Tensor) -> torch.Tensor:
        """``obs`` (B, N, obs_dim), ``adjacency`` (B, N, N) bool without self loops -> logits (B, N, 5)."""
        return self.forward_inputs(self.inputs(obs, team), adjacency)


def build_id_gnn(obs_dim: int, cap_dim: int, config: Any) -> GNNActor:
    return GNNActor(obs_dim, cap_dim, Extra.ID, True, config.hidden, config.aggregation)


def build_ca_gnn(obs_dim: int, cap_dim: int, config: Any) -> GNNActor:
    """Capability only at the head: aware, not communicated."""
    return GNNActor(obs_dim, cap_dim, Extra.CAPABILITY, False, config.hidden, config.aggregation)


def build_ca_cc_gnn(obs_dim: int, cap_dim: int, config: Any) -> GNNActor:
    """Capability in the encoder input: communicated through the graph."""
    return GNNActor(obs_dim, cap_dim, Extra.CAPABILITY, True, config.hidden, config.aggregation)
