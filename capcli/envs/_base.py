"""What HSN and HMT share: team handling, input checks, masked resets, counters, adjacency."""

from __future__ import annotations

import torch

from capcli.envs import _rng
from capcli.envs.api import NUM_ACTIONS, POOL_SIZE, Team

VARIANTS = ("paper", "reference", "per_unit")
OPTIONS = ("comm_radius", "safety", "eval_penalty", "env_offset")
"""Options every env accepts (so one config can drive either env); each env says which apply."""

# Unit directions of the five actions: stop, -x, +x, -y, +y.
_DIRECTIONS = ((0.0, 0.0), (-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0))


def check_options(name: str, options: dict) -> None:
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for env {name!r}; valid options: {list(OPTIONS)}")


def masked(mask: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """``new`` where the env is in ``mask`` (B,), else ``old``; broadcasts over trailing dims."""
    return torch.where(mask.view(-1, *([1] * (new.dim() - 1))), new, old)


class BatchedEnv:
    """Base of the two simulators: B envs x N robots, batch-first tensors on one device.

    Subclasses set the class attributes below and implement ``_reset_state(mask)``, ``step``
    and ``observe``; they keep their own state tensors and list them in ``_state_keys``.
    """

    name: str
    obs_dim: int
    cap_dim: int
    max_steps: int
    metric_names: tuple[str, ...]
    final_metrics: tuple[str, ...] = ()
    # state every subclass keeps (set in its __init__ and _reset_state), read by the shared views below
    _pos: torch.Tensor
    _vel: torch.Tensor
    variants: tuple[str, ...] = ("paper", "reference")
    cap_low: float
    cap_high: float
    cap_low_inclusive: bool
    _state_keys: tuple[str, ...]

    def __init__(
        self,
        num_envs: int,
        team_size: int,
        *,
        variant: str = "paper",
        seed: int = 0,
        device: torch.device | str = "cpu",
        comm_radius: float | None = None,
        env_offset: int = 0,
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if not isinstance(team_size, int) or team_size < 1:
            raise ValueError(f"team_size must be a positive int, got {team_size!r}")
        if variant not in self.variants:
            raise ValueError(f"unknown variant {variant!r} for {self.name}; expected one of {list(self.variants)}")
        if comm_radius is not None and not comm_radius > 0:
            raise ValueError(f"comm_radius must be > 0 or None (fully connected), got {comm_radius!r}")
        if not isinstance(env_offset, int) or env_offset < 0:
            raise ValueError(f"env_offset must be an int >= 0, got {env_offset!r}")
        self.num_envs = num_envs
        self.team_size = team_size
        self.variant = variant
        self.seed = int(seed)
        self.device = torch.device(device)
        self.comm_radius = comm_radius
        self.env_offset = env_offset
        self._directions = torch.tensor(_DIRECTIONS, device=self.device)
        self._env_index = torch.arange(env_offset, env_offset + num_envs, device=self.device)
        self._episode = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._steps = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._all = torch.ones(num_envs, dtype=torch.bool, device=self.device)
        self._no_self = ~torch.eye(team_size, dtype=torch.bool, device=self.device)
        self._caps, self._ids = self._default_team()
        self.reset()

    # --- team ------------------------------------------------------------------------------

    def _default_team(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Pool robots 0, 1, ..., N-1 (wrapping at 20) in every env: training team 1 for N=4."""
        from capcli.envs.teams import pool

        p = pool(self.name)
        ids = torch.arange(self.team_size) % POOL_SIZE
        caps = p.capabilities[0, ids].to(self.device).expand(self.num_envs, -1, -1).clone()
        return caps, ids.to(self.device).expand(self.num_envs, -1).clone()

    @property
    def team(self) -> Team:
        return Team(self._caps, self._ids)

    def check_team(self, team: Team) -> None:
        caps, ids = team.capabilities, team.ids
        want = (self.num_envs, self.team_size, self.cap_dim)
        if tuple(caps.shape) != want:
            raise ValueError(
                f"{self.name}: team capabilities must have shape (num_envs, team_size, cap_dim) = {want}, "
                f"got {tuple(caps.shape)}"
            )
        if not caps.is_floating_point():
            raise ValueError(f"{self.name}: team capabilities must be a float tensor, got {caps.dtype}")
        if tuple(ids.shape) != want[:2] or ids.dtype != torch.long:
            raise ValueError(
                f"{self.name}: team ids must be a long tensor of shape {want[:2]}, got {ids.dtype} {tuple(ids.shape)}"
            )
        low_ok = caps >= self.cap_low if self.cap_low_inclusive else caps > self.cap_low
        if not bool((low_ok & (caps <= self.cap_high)).all()):
            bracket = "[" if self.cap_low_inclusive else "("
            raise ValueError(
                f"{self.name}: capabilities must lie in {bracket}{self.cap_low}, {self.cap_high}], "
                f"got min {caps.min().item():.4g}, max {caps.max().item():.4g}"
            )
        if bool(((ids < -1) | (ids >= POOL_SIZE)).any()):
            raise ValueError(f"{self.name}: team ids must be pool ids in 0..{POOL_SIZE - 1} or -1 (not in the pool)")

    def check_actions(self, actions: torch.Tensor) -> None:
        if not isinstance(actions, torch.Tensor) or actions.dtype != torch.long:
            got = actions.dtype if isinstance(actions, torch.Tensor) else type(actions).__name__
            raise ValueError(f"{self.name}: actions must be a torch.long tensor, got {got}")
        if actions.shape != (self.num_envs, self.team_size):
            raise ValueError(
                f"{self.name}: actions must have shape (num_envs, team_size) = {(self.num_envs, self.team_size)}, "
                f"got {tuple(actions.shape)}"
            )
        low, high = torch.aminmax(actions)
        if low.item() < 0 or high.item() >= NUM_ACTIONS:
            raise ValueError(f"{self.name}: actions must be in 0..{NUM_ACTIONS - 1} (stop, -x, +x, -y, +y)")

    # --- reset -----------------------------------------------------------------------------

    def reset(self, team: Team | None = None, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Start a new episode in the envs of ``mask`` (all if None) and return ``observe()``.

        ``team`` is always full-batch ``(B, N, C)``; only the masked envs take their rows.
        ``team=None`` keeps each env's current team.
        """
        if mask is None:
            mask = self._all
        elif mask.shape != (self.num_envs,) or mask.dtype != torch.bool:
            raise ValueError(f"{self.name}: mask must be a bool tensor of shape ({self.num_envs},), got "
                             f"{mask.dtype} {tuple(mask.shape)}")
        if team is not None:
            self.check_team(team)
            self._caps = masked(mask, team.capabilities.to(self.device, torch.float32), self._caps)
            self._ids = masked(mask, team.ids.to(self.device), self._ids)
        self._reset_state(mask)
        self._steps = masked(mask, torch.zeros_like(self._steps), self._steps)
        self._episode = self._episode + mask.long()
        self._refresh()
        return self.observe()

    def _keys(self, stream: int) -> torch.Tensor:
        return _rng.episode_keys(self.seed, self._env_index, self._episode, stream)

    def _reset_state(self, mask: torch.Tensor) -> None:
        raise NotImplementedError

    def observe(self) -> torch.Tensor:
        """(B, N, obs_dim) observations of the current state (each subclass's own)."""
        raise NotImplementedError

    def _refresh(self) -> None:
        """Recompute caches derived from the state (after a reset or a loaded state)."""

    # --- shared views ----------------------------------------------------------------------

    @property
    def positions(self) -> torch.Tensor:
        """(B, N, 2) robot positions; subclasses keep them in ``_pos``."""
        return self._pos

    @property
    def velocities(self) -> torch.Tensor:
        return self._vel

    @property
    def step_count(self) -> torch.Tensor:
        return self._steps

    @property
    def adjacency(self) -> torch.Tensor:
        """Who hears whom ``(B, N, N)`` bool, no self loops: all pairs, or pairs within ``comm_radius``."""
        if self.comm_radius is None:
            return self._no_self.expand(self.num_envs, -1, -1)
        pos = self.positions
        near = torch.cdist(pos, pos, compute_mode="donot_use_mm_for_euclid_dist") <= self.comm_radius
        return near & self._no_self

    # --- checkpoints -----------------------------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        state = {k: getattr(self, "_" + k).clone() for k in self._state_keys}
        state.update(caps=self._caps.clone(), ids=self._ids.clone(), steps=self._steps.clone(),
                     episode=self._episode.clone(), seed=torch.tensor(self.seed),
                     env_offset=torch.tensor(self.env_offset))
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        keys = set(self._state_keys) | {"caps", "ids", "steps", "episode", "seed", "env_offset"}
        if set(state) != keys:
            raise ValueError(f"{self.name}: state dict keys must be {sorted(keys)}, got {sorted(state)}")
        for k in keys - {"seed", "env_offset"}:
            mine = getattr(self, "_" + k)
            if state[k].shape != mine.shape:
                raise ValueError(
                    f"{self.name}: state {k!r} has shape {tuple(state[k].shape)}, expected {tuple(mine.shape)}"
                )
        for k in keys - {"seed", "env_offset"}:
            setattr(self, "_" + k, state[k].to(self.device, getattr(self, "_" + k).dtype).clone())
        self.seed = int(state["seed"])
        self.env_offset = int(state["env_offset"])
        self._env_index = torch.arange(self.env_offset, self.env_offset + self.num_envs, device=self.device)
        self._refresh()
