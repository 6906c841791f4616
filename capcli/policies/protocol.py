"""What capcli asks of an actor (``typing.Protocol``): capcli's MLP and GNN actors and a plugin's satisfy it.

The trainer builds each robot's input once per update (``inputs``) and evaluates minibatches of it
(``forward_inputs``); rollouts, evaluation, replay and the interop adapters call the actor itself. The
centralised critic reads the same ``inputs``, so they must be the own observation followed by the id or
capability (``capcli.policies.features.actor_inputs``): ``capcli.policies.probe`` checks every shape at
composition. An actor is also a ``torch.nn.Module`` (parameters, state dict, ``eval``, ``to``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from capcli.envs.api import Team


@runtime_checkable
class Actor(Protocol):
    """One actor shared by every robot of a team."""

    def inputs(self, obs: torch.Tensor, team: Team) -> torch.Tensor:
        """``obs (B, N, obs_dim)`` -> ``(B, N, obs_dim + E)``: own observation then the id (E = 20) or the
        capability (E = cap_dim), as ``features.actor_inputs`` builds it."""
        ...

    def forward_inputs(self, x: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
        """``x`` from ``inputs``, ``adjacency (B, N, N)`` bool or 0/1 float without self loops -> logits
        ``(B, N, 5)``."""
        ...

    def __call__(self, obs: torch.Tensor, team: Team, adjacency: torch.Tensor) -> torch.Tensor:
        """``forward_inputs(inputs(obs, team), adjacency)``: logits ``(B, N, 5)``."""
        ...
