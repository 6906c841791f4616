"""The training pools, the evaluation splits, and the training-team resampler, for every env of the registry.

Each env's pool and new-robot sampler are in its spec (``EnvSpec.pool``, ``EnvSpec.new_robots``); the
paper's two are defined here.

Pool robot ``4 k + j`` is robot j of training team k + 1 in the paper's tables
(``tab:hsn_training_teams``, ``tab:hmt_training_teams``; the HMT table lists
(concrete, lumber), capcli's capability order is (lumber, concrete)).

Splits come from the counter-based hash of ``_rng``: team k of a split is a function of
(seed, env, split, team size, k) only, so the same seed gives the same teams whatever else
differs (library versions included), and the first k of n teams do not depend on n.
"""

from __future__ import annotations

import zlib

import torch

from capcli import registry, study
from capcli.envs import _rng
from capcli.envs.api import POOL_SIZE, Team
from capcli.specs import resolve

_HSN_TEAMS = (
    (0.2191, 0.2946, 0.2608, 0.3668),
    (0.2746, 0.2746, 0.5824, 0.5756),
    (0.3178, 0.3467, 0.5317, 0.6073),
    (0.2007, 0.5722, 0.5153, 0.4622),
    (0.4487, 0.5526, 0.5826, 0.58343),
)
_HMT_TEAMS_CONCRETE_LUMBER = (
    ((0.9, 0.1), (0.7, 0.3), (1.0, 0.0), (0.0, 1.0)),
    ((0.9, 0.1), (0.7, 0.3), (0.0, 1.0), (0.2, 0.8)),
    ((0.8, 0.2), (0.3, 0.7), (0.4, 0.6), (0.7, 0.3)),
    ((1.0, 0.0), (0.0, 1.0), (0.1, 0.9), (0.3, 0.7)),
    ((0.6, 0.4), (0.3, 0.7), (0.7, 0.3), (0.0, 1.0)),
)

HSN_POOL = torch.tensor(_HSN_TEAMS, dtype=torch.float32).reshape(POOL_SIZE, 1)
HMT_POOL = torch.tensor(_HMT_TEAMS_CONCRETE_LUMBER, dtype=torch.float32).reshape(POOL_SIZE, 2).flip(-1)


def hsn_new_robots(u: torch.Tensor) -> torch.Tensor:
    """HSN's new robots: sensing radius ~ U(0.2, 0.6)."""
    return (0.2 + 0.4 * u).unsqueeze(-1)


def hmt_new_robots(u: torch.Tensor) -> torch.Tensor:
    """HMT's new robots: lumber ~ U(0, 1), concrete = 1 - lumber."""
    return torch.stack([u, 1.0 - u], dim=-1)


POOLS: dict[str, torch.Tensor] = {"hsn": HSN_POOL, "hmt": HMT_POOL}
"""Capabilities of the 20 pool robots ``(20, C)``, row = pool id, of capcli's envs (``pool_capabilities``
answers for every env)."""

NUM_TRAINING_TEAMS = study.NUM_TRAINING_TEAMS
TRAINING_TEAM_SIZE = study.TRAINING_TEAM_SIZE
TRAINING_TEAM_SIZES = study.TRAINING_TEAM_SIZES  # what env.team_size is checked against at composition
SPLITS = study.SPLITS
DEFAULT_SIZES: dict[str, tuple[int, ...]] = study.TEAM_SIZES
NEW_ROBOT_RANGES = {s.name: s.new_robots_text for s in registry.BUILTIN_ENVS}


def _env_name(env: object) -> str:
    name = env if isinstance(env, str) else getattr(env, "name", None)
    if not isinstance(name, str) or registry.find_env(name) is None:
        raise ValueError(f"unknown env {name!r}; expected one of {sorted(registry.envs(installed=False))}")
    return name


def pool_capabilities(env: object) -> torch.Tensor:
    """Capabilities of the env's 20 pool robots ``(20, C)`` float32, from its spec (checked)."""
    name = _env_name(env)
    if name in POOLS:
        return POOLS[name]
    spec = registry.get_env(name)
    value = resolve(spec.pool)
    caps = torch.as_tensor(value() if callable(value) else value, dtype=torch.float32)
    if tuple(caps.shape) != (POOL_SIZE, spec.cap_dim):
        raise ValueError(f"env {name!r}: its pool must be {POOL_SIZE} robots x {spec.cap_dim} capabilities, "
                         f"got shape {tuple(caps.shape)}")
    return caps


def pool(env: object) -> Team:
    """The 20 pool robots as one team: capabilities ``(1, 20, C)``, ids ``(1, 20)`` = 0..19."""
    caps = pool_capabilities(env)
    return Team(caps.unsqueeze(0).clone(), torch.arange(POOL_SIZE).unsqueeze(0))


def training_teams(env: object) -> Team:
    """The 5 training teams of 4: capabilities ``(5, 4, C)``, ids = pool ids."""
    caps = pool_capabilities(env)
    ids = torch.arange(POOL_SIZE).view(NUM_TRAINING_TEAMS, TRAINING_TEAM_SIZE)
    return Team(caps[ids].clone(), ids)


def _env_stream(env: str) -> int:
    """The split streams' env index: capcli's envs in sorted order (as every split drawn so far), a plugin's
    from a hash of its name (past capcli's, so it never shares their draws)."""
    own = sorted(POOLS)
    return own.index(env) if env in own else 100 + zlib.crc32(env.encode()) % 100_000


def _split_uniform(env: str, split: str, team_size: int, n_teams: int, seed: int) -> torch.Tensor:
    """``(n_teams, team_size)`` uniforms in [0, 1); row k depends on (seed, env, split, size, k) only."""
    stream = 1000 + 10 * _env_stream(env) + SPLITS.index(split)
    keys = _rng.episode_keys(int(seed), torch.arange(n_teams), torch.full((n_teams,), team_size), stream)
    return _rng.uniform(keys, team_size)


def new_robots(env: object, u: torch.Tensor) -> torch.Tensor:
    """Capabilities ``(*u.shape, C)`` of new robots from uniforms ``u`` in [0, 1) (the env spec's sampler)."""
    caps = resolve(registry.get_env(_env_name(env)).new_robots)(u)
    return caps


def sample_split(env: object, split: str, team_size: int, n_teams: int, seed: int) -> Team:
    """``n_teams`` teams of ``team_size`` for an evaluation split.

    - ``train``: the 5 training teams, repeated in order to make ``n_teams`` (size 4 only).
    - ``new-teams`` / ``large-teams``: robots drawn uniformly from the pool with replacement;
      ids are the pool ids (two draws of one robot are two robots with equal capabilities).
    - ``new-robots``: new capabilities from the env spec's sampler (hsn radius ~ U(0.2, 0.6); hmt
      lumber ~ U(0, 1), concrete = 1 - lumber), ids -1.
    """
    name = _env_name(env)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {list(SPLITS)}")
    if not isinstance(team_size, int) or team_size < 1:
        raise ValueError(f"team_size must be a positive int, got {team_size!r}")
    if not isinstance(n_teams, int) or n_teams < 1:
        raise ValueError(f"n_teams must be a positive int, got {n_teams!r}")
    if split == "train":
        if team_size != TRAINING_TEAM_SIZE:
            raise ValueError(f"split 'train' has teams of {TRAINING_TEAM_SIZE} robots only, got team_size={team_size}")
        teams = training_teams(name)
        return teams.select(torch.arange(n_teams) % NUM_TRAINING_TEAMS)
    u = _split_uniform(name, split, team_size, n_teams, seed)
    if split == "new-robots":
        return Team(new_robots(name, u), torch.full((n_teams, team_size), -1, dtype=torch.long))
    ids = (u * POOL_SIZE).long().clamp_max(POOL_SIZE - 1)
    return Team(pool_capabilities(name)[ids], ids)


class TeamResampler:
    """Gives each training env one of the 5 training teams, redrawn every ``resample_every`` episodes.

    Envs count their own finished episodes and switch independently. Draws are counter-based
    (a hash of seed, env index and resample count), so env b's team sequence does not depend
    on the batch size or on the other envs.
    """

    def __init__(self, env: object, num_envs: int, resample_every: int = 10, seed: int = 0,
                 device: torch.device | str = "cpu") -> None:
        if resample_every < 1:
            raise ValueError(f"resample_every must be >= 1, got {resample_every}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env_name = _env_name(env)
        self.num_envs = num_envs
        self.resample_every = resample_every
        self.seed = int(seed)
        self.device = torch.device(device)
        teams = training_teams(self.env_name)
        self._caps, self._ids = teams.capabilities.to(self.device), teams.ids.to(self.device)
        self._env_index = torch.arange(num_envs, device=self.device)
        self._episodes = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._choice = self._draw(torch.zeros_like(self._episodes))

    def _draw(self, rounds: torch.Tensor) -> torch.Tensor:
        u = _rng.uniform(_rng.episode_keys(self.seed, self._env_index, rounds, stream=7), 1)[:, 0]
        return (u * NUM_TRAINING_TEAMS).long().clamp_max(NUM_TRAINING_TEAMS - 1)

    @property
    def team(self) -> Team:
        return Team(self._caps[self._choice], self._ids[self._choice])

    @property
    def team_index(self) -> torch.Tensor:
        """Which training team (0..4) each env has ``(B,)``."""
        return self._choice

    def episode_done(self, done: torch.Tensor) -> Team:
        """Count finished episodes ``done (B,)`` bool; switch envs that reached a multiple of ``resample_every``."""
        if done.shape != (self.num_envs,) or done.dtype != torch.bool:
            raise ValueError(
                f"done must be a bool tensor of shape ({self.num_envs},), got {done.dtype} {tuple(done.shape)}"
            )
        self._episodes = self._episodes + done.to(self.device).long()
        switch = done.to(self.device) & (self._episodes % self.resample_every == 0)
        self._choice = torch.where(switch, self._draw(self._episodes // self.resample_every), self._choice)
        return self.team

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"episodes": self._episodes.clone(), "choice": self._choice.clone(), "seed": torch.tensor(self.seed)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        for k in ("episodes", "choice"):
            if state[k].shape != (self.num_envs,):
                raise ValueError(
                    f"resampler state {k!r} must have shape ({self.num_envs},), got {tuple(state[k].shape)}"
                )
        self._episodes = state["episodes"].to(self.device, torch.long).clone()
        self._choice = state["choice"].to(self.device, torch.long).clone()
        self.seed = int(state["seed"])
