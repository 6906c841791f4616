"""What capcli asks of an actor (``typing.Protocol``): capcli's MLP and GNN actors and a plugin's satisfy it.

The trainer builds each robot's input once per update (``inputs``) and evaluates minibatches of it
(``forward_inputs``); rollouts, evaluation, replay and the interop adapters call the actor itself. The
centralised critic reads the same ``inputs``, so they must be the own observation followed by the id or
capability (``capcli.policies.features.actor_inputs``): ``capcli.policies.probe`` checks every shape at
composition. An actor is also a ``torch.nn.Module`` (parameters, state dict, ``eval``, ``to``).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any, Protocol, Self, runtime_checkable

import torch
from torch import nn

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

    # The torch.nn.Module methods capcli calls on an actor (training, checkpoints, evaluation); every Module
    # has them, so a Module with the three methods above satisfies the whole protocol.
    def parameters(self, recurse: bool = True) -> Iterator[nn.Parameter]: ...

    def state_dict(self, *, prefix: str = "", keep_vars: bool = False) -> dict[str, Any]: ...

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False) -> Any: ...

    def eval(self) -> Self: ...

    def to(self, device: str | torch.device) -> Self: ...
