"""Batched simulators: HSN (sensor network) and HMT (material transport), and any plugin's env.

``make_env`` is the one entry point (it builds the env class of the name's spec in ``capcli.registry``, checked
against the spec by ``checks``); ``base`` holds ``BaseEnv``, the public base an env subclasses, ``api`` the
contract (``Team``, ``StepResult``, ``Env``), ``teams`` the pools and the evaluation splits.
"""

from __future__ import annotations

import torch

from capcli import registry, study
from capcli.envs.api import NUM_ACTIONS, POOL_SIZE, Env, StepResult, Team
from capcli.envs.base import OPTIONS, VARIANTS, BaseEnv, EnvState, RobotState, State, check_options, masked
from capcli.envs.hmt import HMTEnv
from capcli.envs.hsn import HSNEnv
from capcli.envs.teams import DEFAULT_SIZES, SPLITS, TeamResampler, pool, sample_split, training_teams

ENV_NAMES = study.ENVS


def make_env(
    name: str,
    num_envs: int,
    team_size: int,
    *,
    variant: str = "",
    seed: int = 0,
    device: torch.device | str = "cpu",
    **options,
) -> Env:
    """A batch of ``num_envs`` envs with teams of ``team_size`` robots.

    Options (every env accepts all of them, so one config drives either env):
    ``comm_radius: float | None = None`` (graph edges within this distance; None = all pairs),
    ``safety: bool = True`` (HSN collision filter; no effect in HMT),
    ``eval_penalty: bool = False`` (HSN ``reference``: -1 per violating step; no effect otherwise),
    ``env_offset: int = 0`` (env b draws its random starts as env ``env_offset + b``: a B=1
    env with ``env_offset=b`` replays env b of a bigger batch).
    """
    from capcli.envs.checks import built_env, check_spec_fields

    spec = registry.get_env(name)  # ValueError naming the known envs
    check_options(name, options)
    check_spec_fields(spec)
    return built_env(spec, num_envs, team_size, variant=variant, seed=seed, device=device, **options)


__all__ = [
    "DEFAULT_SIZES", "ENV_NAMES", "NUM_ACTIONS", "OPTIONS", "POOL_SIZE", "SPLITS", "VARIANTS", "BaseEnv", "Env",
    "EnvState", "HMTEnv", "HSNEnv", "RobotState", "State", "StepResult", "Team", "TeamResampler", "make_env",
    "masked", "pool", "sample_split", "training_teams",
]
