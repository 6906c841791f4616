"""capcli's batched envs for other stacks: PettingZoo (``capcli.interop.pettingzoo``) and
TorchRL/BenchMARL (``capcli.interop.torchrl``), each behind an optional extra.

Both adapters drive the same ``capcli.envs`` object that capcli's own PPO drives: they add no rule
of their own, only the translation of observations, actions, rewards and done flags. What they
share lives here: the one place that touches capcli internals which may move (``_capcli``), the
check for a missing extra, team resolution, and the per-robot observation (an architecture's
actor input).
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import torch

EXTRAS = {"pettingzoo": "pettingzoo", "supersuit": "pettingzoo", "torchrl": "torchrl", "tensordict": "torchrl",
          "benchmarl": "torchrl", "vmas": "vmas", "stable_baselines3": "peers"}
"""Importable module -> the capcli extra that installs it."""


def require(module: str, extra: str | None = None) -> ModuleType:
    """Import ``module`` or raise one ``UserError`` line that names the extra to install."""
    from capcli.errors import UserError

    try:
        return importlib.import_module(module)
    except ImportError as err:
        extra = extra or EXTRAS.get(module.split(".")[0], module)
        raise UserError(f"{module} is not installed: pip install 'capcli[{extra}]'") from err


def _capcli() -> dict[str, Any]:
    """The capcli internals the adapters use, imported in one place (easy to re-point if they move)."""
    from capcli.envs import ENV_NAMES, NUM_ACTIONS, POOL_SIZE, Team, TeamResampler, make_env, training_teams
    from capcli.policies import get_arch
    from capcli.policies.features import Extra, actor_inputs, extra_dim

    return dict(ENV_NAMES=ENV_NAMES, NUM_ACTIONS=NUM_ACTIONS, POOL_SIZE=POOL_SIZE, Team=Team,
                TeamResampler=TeamResampler, make_env=make_env, training_teams=training_teams,
                get_arch=get_arch, Extra=Extra, actor_inputs=actor_inputs, extra_dim=extra_dim)


def check_env_name(env_name: str) -> str:
    """``env_name`` if the registry knows it (capcli's envs and the plugins'), else ``ValueError``."""
    from capcli import registry

    if registry.find_env(env_name) is None:
        raise ValueError(f"unknown env {env_name!r}; expected one of {list(registry.envs())}")
    return env_name


class TeamSource:
    """Where each env's team comes from: the training teams (redrawn every ``resample_every``
    episodes, exactly as capcli's PPO does) or one fixed team.

    ``team``: None (training teams, resampled), an int 0..4 (that training team, fixed), a
    ``capcli.envs.Team`` (one team ``(1, N, C)`` for every env, or ``(B, N, C)``), or robot
    capabilities as a nested sequence ``N x C`` (or ``N`` floats when C = 1), ids -1.
    """

    def __init__(self, env_name: str, num_envs: int, team_size: int, cap_dim: int, team: Any = None,
                 resample_every: int = 10, seed: int = 0, device: torch.device | str = "cpu") -> None:
        c = _capcli()
        self.num_envs, self.device = num_envs, torch.device(device)
        self.resampler = None
        self._fixed = None
        if team is None:
            if team_size != 4:
                raise ValueError(f"team=None means the 5 training teams, which have 4 robots; got team_size="
                                 f"{team_size}: pass a team of {team_size} robots")
            self.resampler = c["TeamResampler"](env_name, num_envs, resample_every=resample_every, seed=seed,
                                                device=self.device)
            return
        if isinstance(team, bool):
            raise ValueError(f"bad team {team!r}: expected None, a training-team index 0..4, a Team or capabilities")
        if isinstance(team, int):
            teams = c["training_teams"](env_name)
            if not 0 <= team < teams.num_envs:
                raise ValueError(f"training team index must be in 0..{teams.num_envs - 1}, got {team}")
            if team_size != teams.size:
                raise ValueError(f"training team {team} has {teams.size} robots, got team_size={team_size}")
            fixed = teams.select(slice(team, team + 1))
        elif isinstance(team, c["Team"]):
            fixed = team
        elif isinstance(team, (Sequence, torch.Tensor)):
            try:
                caps = torch.as_tensor(team, dtype=torch.float32)
            except (TypeError, ValueError) as err:
                raise ValueError(f"bad team {team!r}: capabilities must be numbers, N x {cap_dim}") from err
            if caps.dim() == 1 and cap_dim == 1:
                caps = caps.unsqueeze(-1)
            if caps.dim() != 2 or caps.shape != (team_size, cap_dim):
                raise ValueError(f"team capabilities must have shape (team_size, cap_dim) = ({team_size}, {cap_dim}), "
                                 f"got {tuple(caps.shape)}")
            fixed = c["Team"](caps.unsqueeze(0), torch.full((1, team_size), -1, dtype=torch.long))
        else:
            raise ValueError(f"bad team {team!r}: expected None, a training-team index 0..4, a Team or capabilities")
        if fixed.num_envs == 1 and num_envs > 1:
            fixed = c["Team"](fixed.capabilities.expand(num_envs, -1, -1).clone(),
                              fixed.ids.expand(num_envs, -1).clone())
        if fixed.num_envs != num_envs or fixed.size != team_size:
            raise ValueError(f"team has {fixed.num_envs} envs x {fixed.size} robots, expected {num_envs} x {team_size}")
        self._fixed = fixed.to(self.device)

    @property
    def team(self):
        return self.resampler.team if self.resampler is not None else self._fixed

    def episode_done(self, done: torch.Tensor):
        if self.resampler is not None:
            return self.resampler.episode_done(done)
        return self._fixed


class Observer:
    """Per-robot observation = the actor input of architecture ``arch`` (own obs + capability, or own
    obs + one-hot pool id for ID architectures), and the critic's state = every robot's input."""

    def __init__(self, arch: str, obs_dim: int, cap_dim: int, team_size: int) -> None:
        c = _capcli()
        self.arch = c["get_arch"](arch)  # ValueError for an unknown architecture
        self.extra = self.arch.extra
        self.cap_dim, self.team_size = cap_dim, team_size
        self.dim = obs_dim + c["extra_dim"](self.extra, cap_dim)
        self._inputs = c["actor_inputs"]

    def check_team(self, team) -> None:
        self.arch.check_team(team)

    def inputs(self, obs: torch.Tensor, team) -> torch.Tensor:
        """``(B, N, dim)`` float32."""
        return self._inputs(self.extra, obs, team, self.cap_dim).to(torch.float32)


__all__ = ["EXTRAS", "Observer", "TeamSource", "check_env_name", "require"]
