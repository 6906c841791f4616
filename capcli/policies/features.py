"""Actor inputs built from env observations and the ``Team``: what each architecture may see.

ID architectures append a one-hot pool id (``POOL_SIZE``); capability-aware ones append the
capability vector. Both the actors and the centralised critic build their inputs here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from capcli.envs.api import POOL_SIZE, Team
from capcli.specs import Extra

__all__ = ["Extra", "actor_inputs", "check_team", "extra_dim", "extra_features"]


def extra_dim(extra: Extra, cap_dim: int) -> int:
    return POOL_SIZE if extra is Extra.ID else cap_dim


def check_team(extra: Extra, team: Team) -> None:
    """ID architectures can only run robots from the training pool (ids 0..POOL_SIZE-1)."""
    if extra is Extra.ID and bool((team.ids < 0).any() | (team.ids >= POOL_SIZE).any()):
        from capcli import registry

        aware = ", ".join(n for n, s in registry.archs(installed=False).items() if not s.uses_ids)
        raise ValueError(
            f"ID architectures need pool robots: every team id must be in 0..{POOL_SIZE - 1}, but this team "
            "has robots with no pool id (-1, e.g. the new-robots split); use a capability-aware "
            f"architecture ({aware}) for new robots"
        )


def extra_features(extra: Extra, team: Team, cap_dim: int) -> torch.Tensor:
    """``(B, N, E)`` float: one-hot pool ids or capabilities."""
    if extra is Extra.ID:
        check_team(extra, team)
        return F.one_hot(team.ids, POOL_SIZE).to(torch.float32)
    if team.capabilities.shape[-1] != cap_dim:
        raise ValueError(f"team capabilities have {team.capabilities.shape[-1]} dims, the network expects {cap_dim}")
    return team.capabilities.to(torch.float32)


def actor_inputs(extra: Extra, obs: torch.Tensor, team: Team, cap_dim: int) -> torch.Tensor:
    """``(B, N, obs_dim + E)``: own observation then the appended id or capability."""
    return torch.cat([obs, extra_features(extra, team, cap_dim).to(obs.dtype)], dim=-1)
