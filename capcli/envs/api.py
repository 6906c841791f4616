"""The contract between simulators and everything that drives them.

Tensors are batch-first: ``(envs, robots, ...)``. Envs never reset themselves: after a step
reports ``terminated | truncated`` for an env, the caller resets it with a mask. This keeps
the final observation of an episode available for time-limit bootstrapping.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from capcli.specs import NUM_ACTIONS, POOL_SIZE

__all__ = ["NUM_ACTIONS", "POOL_SIZE", "Env", "StepResult", "Team"]


@dataclass(frozen=True)
class Team:
    """One team per env: capabilities ``(B, N, C)`` float, pool ids ``(B, N)`` long (-1: not in the pool)."""

    capabilities: torch.Tensor
    ids: torch.Tensor

    @property
    def num_envs(self) -> int:
        return self.capabilities.shape[0]

    @property
    def size(self) -> int:
        return self.capabilities.shape[1]

    def to(self, device: torch.device | str) -> Team:
        return Team(self.capabilities.to(device), self.ids.to(device))

    def select(self, index: torch.Tensor | slice) -> Team:
        return Team(self.capabilities[index], self.ids[index])

    def repeat_interleave(self, repeats: int) -> Team:
        """Each team ``repeats`` times in a row (teams x episodes in one batch)."""
        return Team(
            self.capabilities.repeat_interleave(repeats, dim=0),
            self.ids.repeat_interleave(repeats, dim=0),
        )


@dataclass(frozen=True)
class StepResult:
    """What one joint action of every team returns.

    ``obs`` is the observation after the step (never a reset observation). ``metrics`` holds
    per-env float tensors ``(B,)`` for this step, named as in ``Env.metric_names``.
    """

    obs: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    metrics: dict[str, torch.Tensor]

    @property
    def done(self) -> torch.Tensor:
        return self.terminated | self.truncated


class Env(Protocol):
    """What PPO, evaluation and the episode writer rely on; HSN and HMT both satisfy it."""

    name: str
    num_envs: int
    team_size: int
    obs_dim: int
    cap_dim: int
    max_steps: int
    metric_names: tuple[str, ...]
    final_metrics: tuple[str, ...]
    """Metrics whose episode value is the last step's (HMT's quota met), not the per-step mean."""
    device: torch.device

    @property
    def team(self) -> Team: ...

    @property
    def positions(self) -> torch.Tensor: ...  # (B, N, 2)

    @property
    def velocities(self) -> torch.Tensor: ...  # (B, N, 2)

    @property
    def loads(self) -> torch.Tensor: ...  # (B, N, 2) HMT (lumber, concrete) carried; zeros (B, N, 0) for HSN

    @property
    def adjacency(self) -> torch.Tensor: ...  # (B, N, N) bool, no self loops

    @property
    def step_count(self) -> torch.Tensor: ...  # (B,) long, steps taken in the current episode

    def reset(self, team: Team | None = None, mask: torch.Tensor | None = None) -> torch.Tensor: ...

    def step(self, actions: torch.Tensor) -> StepResult: ...

    def observe(self) -> torch.Tensor: ...

    def state_dict(self) -> dict[str, torch.Tensor]: ...

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None: ...
