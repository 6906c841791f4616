"""``BaseEnv``, the public base of an env: declare its state, override its hooks (docs/extending.md, "Write an env").

Modelled on VMAS's ``BaseScenario`` (make_world, reset_world_at, observation, reward) and BenchMARL's ``Task``:
B envs x N robots, batch-first tensors ``(B, N, ...)`` on one device, no Python loop over envs or robots.

- The spec is the one home of the env's name, capability names, episode length and variants: the base reads
  them from the ``EnvSpec`` it is built for (``self.spec``), never from class attributes of its own.
- State is declared once, as class attributes (``battery = RobotState(1, reset=1.0, shown=True)``): the base
  allocates it, resets it in the envs of a mask, checkpoints it, and records the shown ones in episode files.
- A step is ``dynamics`` -> ``reward`` -> ``terminated`` -> ``metrics`` -> ``observation``; each is a hook.
"""

from __future__ import annotations

from typing import Any, ClassVar, overload

import torch

from capcli.envs import _rng
from capcli.envs.api import NUM_ACTIONS, POOL_SIZE, StepResult, Team
from capcli.specs import EnvSpec, resolve

VARIANTS = ("paper", "reference", "per_unit")
OPTIONS = ("comm_radius", "safety", "eval_penalty", "env_offset")
"""Options every env accepts (so one config can drive either env); each env says which apply."""
ACTION_DIRECTIONS = ((0.0, 0.0), (-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0))
"""Unit directions of the five actions: stop, -x, +x, -y, +y."""
_COUNTERS = ("caps", "ids", "steps", "episode", "seed", "env_offset")
"""What the base checkpoints besides the declared state (names kept from before the declarations: old
checkpoints still load)."""


def check_options(name: str, options: dict) -> None:
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for env {name!r}; valid options: {list(OPTIONS)}")


def masked(mask: torch.Tensor, new: torch.Tensor | float, old: torch.Tensor) -> torch.Tensor:
    """``new`` where the env is in ``mask`` (B,), else ``old``; broadcasts over trailing dims."""
    return torch.where(mask.view(-1, *([1] * (old.dim() - 1))), new, old)


class State:
    """``State(*shape, reset=0.0, shown=False, dtype=torch.float32)``: a state tensor an env declares as a class
    attribute (use ``RobotState`` or ``EnvState``), read and assigned as ``self.<name>``."""

    per_robot: ClassVar[bool] = True
    """``(B, N, *shape)`` per robot, or ``(B, *shape)`` per env."""

    def __init__(self, *shape: int, reset: float | None = 0.0, shown: bool = False,
                 dtype: torch.dtype = torch.float32) -> None:
        self.shape, self.reset, self.shown, self.dtype = tuple(shape), reset, shown, dtype
        self.name = ""  # the attribute's name, set when the class is made

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, env: None, owner: type | None = None) -> State: ...

    @overload
    def __get__(self, env: BaseEnv, owner: type | None = None) -> torch.Tensor: ...

    def __get__(self, env: BaseEnv | None, owner: type | None = None) -> Any:
        return self if env is None else env.state[self.name]

    def __set__(self, env: BaseEnv, value: torch.Tensor) -> None:
        env.state[self.name] = value

    def allocate(self, num_envs: int, team_size: int, device: torch.device) -> torch.Tensor:
        """B, N, device -> zeros (B, N, *shape) or (B, *shape) of ``dtype`` (the base calls it once)."""
        lead = (num_envs, team_size) if self.per_robot else (num_envs,)
        return torch.zeros(*lead, *self.shape, dtype=self.dtype, device=device)


class RobotState(State):
    """Per-robot state ``(B, N, *shape)``. ``reset``: the value masked envs take at a reset before
    ``reset_state`` runs (None: only ``reset_state`` writes it); ``shown``: recorded at every step of an
    episode file (the ``/state`` topic's ``loads``, in declaration order), which replay and Foxglove draw."""


class EnvState(State):
    """Per-env state ``(B, *shape)`` (HMT's quotas); ``reset`` as for ``RobotState``; never shown."""

    per_robot = False
    """Allocated ``(B, *shape)``."""


class BaseEnv:
    """B envs x N robots of one ``EnvSpec``; a subclass declares state and overrides the hooks. Built as
    ``cls(num_envs, team_size, *, spec, variant, seed, device, comm_radius, safety, eval_penalty, env_offset)``
    (``make_env`` passes the registry's spec)."""

    spec: EnvSpec
    """The spec it is built for: the one home of its name, capability names, episode length and variants."""
    name: str
    """``spec.name``: the store folder, the ``env=`` option, the pool it draws its teams from."""
    cap_dim: int
    """``spec.cap_dim``: C, the width of every capability tensor."""
    max_steps: int
    """``spec.episode_steps``: the time limit; ``step`` truncates there."""
    variants: tuple[str, ...]
    """``spec.variants``: the reward rules it knows."""
    variant: str
    """The reward rule of this batch (default: the spec's first)."""
    num_envs: int
    """B."""
    team_size: int
    """N."""
    seed: int
    """With the env index and episode count, what every random draw is a function of (``uniform``)."""
    device: torch.device
    """Where every tensor lives."""
    comm_radius: float | None
    """Option: graph edges within this distance (None: all pairs), read by ``adjacency``."""
    safety: bool
    """Option (HSN's collision filter); an env that has no such thing ignores it."""
    eval_penalty: bool
    """Option (HSN ``reference``'s -1 per violating step); ignored elsewhere."""
    env_offset: int
    """Option: env b draws as env ``env_offset + b`` (a B=1 env replays env b of a bigger batch)."""
    directions: torch.Tensor
    """(5, 2): the unit direction of each action (stop, -x, +x, -y, +y)."""
    state: dict[str, torch.Tensor]
    """Every declared ``State``'s tensor by name (what ``self.<name>`` reads and writes)."""

    obs_dim: ClassVar[int]
    """Width of each robot's observation: ``observation()`` is ``(B, N, obs_dim)``."""
    metric_names: ClassVar[tuple[str, ...]] = ()
    """The keys of ``metrics()``, each a ``(B,)`` float per step."""
    final_metrics: ClassVar[tuple[str, ...]] = ()
    """Metrics whose episode value is the last step's (HMT's quota met), not the per-step mean."""
    reads: ClassVar[tuple[str, ...]] = ()
    """Capability names the env reads with ``capability``; the spec must list each (checked when built)."""
    cap_low: ClassVar[float] = 0.0
    """Lowest capability value a team may have (with ``cap_low_inclusive``)."""
    cap_high: ClassVar[float] = 1.0
    """Highest capability value a team may have."""
    cap_low_inclusive: ClassVar[bool] = True
    """Whether ``cap_low`` itself is allowed."""

    pos = RobotState(2)
    """Robot positions ``(B, N, 2)``, in the world's metres."""
    vel = RobotState(2)
    """Robot velocities ``(B, N, 2)``."""

    def __init__(self, num_envs: int, team_size: int, *, spec: EnvSpec | str | None = None, variant: str = "",
                 seed: int = 0, device: torch.device | str = "cpu", comm_radius: float | None = None,
                 safety: bool = True, eval_penalty: bool = False, env_offset: int = 0) -> None:
        self.spec = spec_for(type(self), spec)
        self.name, self.cap_dim, self.max_steps = self.spec.name, self.spec.cap_dim, self.spec.episode_steps
        self.variants = self.spec.variants
        variant = variant or self.variants[0]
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
        missing = [c for c in self.reads if c not in self.spec.capabilities]
        if missing:
            raise ValueError(f"env {self.name!r}: {type(self).__name__} reads capabilities {missing}, but the "
                             f"spec's field capabilities is {self.spec.capabilities}")
        self.num_envs, self.team_size, self.variant, self.seed = num_envs, team_size, variant, int(seed)
        self.device = torch.device(device)
        self.comm_radius, self.safety, self.eval_penalty = comm_radius, bool(safety), bool(eval_penalty)
        self.env_offset = env_offset
        self.directions = torch.tensor(ACTION_DIRECTIONS, device=self.device)
        self._env_index = torch.arange(env_offset, env_offset + num_envs, device=self.device)
        self._episode = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._steps = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._all = torch.ones(num_envs, dtype=torch.bool, device=self.device)
        self._no_self = ~torch.eye(team_size, dtype=torch.bool, device=self.device)
        self.state = {
            f.name: f.allocate(num_envs, team_size, self.device) for f in self.declared()}
        self._nothing_shown = torch.zeros(num_envs, team_size, 0, device=self.device)
        self._caps, self._ids = self._default_team()
        self.make_world()
        self.reset()

    @classmethod
    def declared(cls) -> tuple[State, ...]:
        """Every ``State`` the class and its bases declare, bases first (each name once)."""
        seen: dict[str, State] = {}
        for klass in reversed(cls.__mro__):
            for value in vars(klass).values():
                if isinstance(value, State):
                    seen.pop(value.name, None)
                    seen[value.name] = value
        return tuple(seen.values())

    # --- hooks ------------------------------------------------------------------------------

    def make_world(self) -> None:
        """() -> None: build constants (zones, lattices) once, after the state is allocated, before the first reset."""

    def reset_state(self, mask: torch.Tensor) -> None:
        """mask (B,) bool -> None: write a new episode's start into the envs of ``mask`` only (``masked``)."""

    def refresh(self) -> None:
        """() -> None: recompute caches derived from the team and the state (after a reset or a loaded checkpoint)."""

    def dynamics(self, actions: torch.Tensor) -> None:
        """actions (B, N) long -> None: move the robots (update ``pos``, ``vel`` and any state that moving changes)."""
        raise NotImplementedError

    def reward(self) -> torch.Tensor:
        """() -> reward (B,) float: the team reward of the step just moved; task events (HMT's pickups) happen here."""
        raise NotImplementedError

    def terminated(self) -> torch.Tensor:
        """() -> (B,) bool: the task is done (called after ``reward``); default never."""
        return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def metrics(self) -> dict[str, torch.Tensor]:
        """() -> {name: (B,) float}: this step's metrics, keys ``metric_names`` (called after ``terminated``)."""
        return {}

    def observation_parts(self) -> list[torch.Tensor]:
        """() -> [(B, N, k), ...]: the pieces of each robot's observation, joined by one ``torch.cat``."""
        raise NotImplementedError

    # --- what the base does -----------------------------------------------------------------

    def observe(self) -> torch.Tensor:
        """() -> (B, N, obs_dim): the observation of the current state (``observation_parts`` joined)."""
        return torch.cat(self.observation_parts(), dim=-1)

    def step(self, actions: torch.Tensor) -> StepResult:
        """actions (B, N) long -> StepResult: one decision step of every env; never resets an env."""
        self.check_actions(actions)
        self.dynamics(actions)
        self._steps = self._steps + 1
        reward = self.reward()
        terminated = self.terminated()
        metrics = self.metrics()
        truncated = (self._steps >= self.max_steps) & ~terminated
        return StepResult(self.observe(), reward, terminated, truncated, metrics)

    def reset(self, team: Team | None = None, mask: torch.Tensor | None = None) -> torch.Tensor:
        """team (B, N, C) | None, mask (B,) bool | None -> (B, N, obs_dim): new episodes in the envs of ``mask``
        (all if None), those envs taking their rows of ``team`` (None: keep each env's team)."""
        if mask is None:
            mask = self._all
        elif mask.shape != (self.num_envs,) or mask.dtype != torch.bool:
            raise ValueError(f"{self.name}: mask must be a bool tensor of shape ({self.num_envs},), got "
                             f"{mask.dtype} {tuple(mask.shape)}")
        if team is not None:
            self.check_team(team)
            self._caps = masked(mask, team.capabilities.to(self.device, torch.float32), self._caps)
            self._ids = masked(mask, team.ids.to(self.device), self._ids)
        for f in self.declared():
            if f.reset is not None:
                old = self.state[f.name]
                self.state[f.name] = masked(mask, f.reset, old).to(old.dtype)
        self.reset_state(mask)
        self._steps = masked(mask, torch.zeros_like(self._steps), self._steps)
        self._episode = self._episode + mask.long()
        self.refresh()
        return self.observe()

    def uniform(self, stream: int, count: int) -> torch.Tensor:
        """stream int, count int -> (B, count) in [0, 1): this episode's draws, a function of (seed, env index,
        episode, stream) only, so no env's draws depend on the batch. capcli uses streams 1-9."""
        return _rng.uniform(_rng.episode_keys(self.seed, self._env_index, self._episode, stream), count)

    def capability(self, *names: str) -> torch.Tensor:
        """names -> (B, N, len(names)): the team's capability dims of those names (each listed in ``reads``)."""
        caps = self.spec.capabilities
        unknown = [n for n in names if n not in caps]
        if unknown:
            raise ValueError(f"env {self.name!r}: no capability {unknown} (the spec's capabilities: {caps})")
        index = [caps.index(n) for n in names]
        return self._caps if index == list(range(len(caps))) else self._caps[..., index]

    def action_directions(self, actions: torch.Tensor) -> torch.Tensor:
        """actions (B, N) long -> (B, N, 2): each action's unit direction."""
        return self.directions.index_select(0, actions.view(-1)).view(*actions.shape, 2)

    # --- views ------------------------------------------------------------------------------

    @property
    def team(self) -> Team:
        """Team: capabilities (B, N, C) float and pool ids (B, N) long of the current episodes."""
        return Team(self._caps, self._ids)

    @property
    def capabilities(self) -> torch.Tensor:
        """(B, N, C) float: every capability dim of every robot, in the spec's order."""
        return self._caps

    @property
    def positions(self) -> torch.Tensor:
        """(B, N, 2): robot positions (``pos``)."""
        return self.pos

    @property
    def velocities(self) -> torch.Tensor:
        """(B, N, 2): robot velocities (``vel``)."""
        return self.vel

    @property
    def loads(self) -> torch.Tensor:
        """(B, N, K): the shown ``RobotState`` fields side by side, as episode files record them (K may be 0)."""
        shown = [self.state[f.name].flatten(2) for f in self.declared() if f.shown and f.per_robot]
        if not shown:
            return self._nothing_shown
        return shown[0] if len(shown) == 1 else torch.cat(shown, dim=-1)

    @property
    def step_count(self) -> torch.Tensor:
        """(B,) long: steps taken in the current episode."""
        return self._steps

    @property
    def adjacency(self) -> torch.Tensor:
        """(B, N, N) bool, no self loops: who hears whom (all pairs, or pairs within ``comm_radius``)."""
        if self.comm_radius is None:
            return self._no_self.expand(self.num_envs, -1, -1)
        pos = self.positions
        near = torch.cdist(pos, pos, compute_mode="donot_use_mm_for_euclid_dist") <= self.comm_radius
        return near & self._no_self

    # --- checks and checkpoints -------------------------------------------------------------

    def _default_team(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Pool robots 0, 1, ..., N-1 (wrapping at 20) in every env: training team 1 for N=4."""
        from capcli.envs.teams import pool

        ids = torch.arange(self.team_size) % POOL_SIZE
        caps = pool(self.name).capabilities[0, ids].to(self.device).expand(self.num_envs, -1, -1).clone()
        return caps, ids.to(self.device).expand(self.num_envs, -1).clone()

    def check_team(self, team: Team) -> None:
        """team -> None: ValueError unless capabilities are (B, N, C) float within the bounds and ids (B, N) long."""
        caps, ids = team.capabilities, team.ids
        want = (self.num_envs, self.team_size, self.cap_dim)
        if tuple(caps.shape) != want:
            raise ValueError(f"{self.name}: team capabilities must have shape (num_envs, team_size, cap_dim) = "
                             f"{want}, got {tuple(caps.shape)}")
        if not caps.is_floating_point():
            raise ValueError(f"{self.name}: team capabilities must be a float tensor, got {caps.dtype}")
        if tuple(ids.shape) != want[:2] or ids.dtype != torch.long:
            raise ValueError(f"{self.name}: team ids must be a long tensor of shape {want[:2]}, got {ids.dtype} "
                             f"{tuple(ids.shape)}")
        low_ok = caps >= self.cap_low if self.cap_low_inclusive else caps > self.cap_low
        if not bool((low_ok & (caps <= self.cap_high)).all()):
            bracket = "[" if self.cap_low_inclusive else "("
            raise ValueError(f"{self.name}: capabilities must lie in {bracket}{self.cap_low}, {self.cap_high}], "
                             f"got min {caps.min().item():.4g}, max {caps.max().item():.4g}")
        if bool(((ids < -1) | (ids >= POOL_SIZE)).any()):
            raise ValueError(f"{self.name}: team ids must be pool ids in 0..{POOL_SIZE - 1} or -1 (not in the pool)")

    def check_actions(self, actions: torch.Tensor) -> None:
        """actions -> None: ValueError unless a (B, N) long tensor of actions 0..4."""
        if not isinstance(actions, torch.Tensor) or actions.dtype != torch.long:
            got = actions.dtype if isinstance(actions, torch.Tensor) else type(actions).__name__
            raise ValueError(f"{self.name}: actions must be a torch.long tensor, got {got}")
        if actions.shape != (self.num_envs, self.team_size):
            raise ValueError(f"{self.name}: actions must have shape (num_envs, team_size) = "
                             f"{(self.num_envs, self.team_size)}, got {tuple(actions.shape)}")
        low, high = torch.aminmax(actions)
        if low.item() < 0 or high.item() >= NUM_ACTIONS:
            raise ValueError(f"{self.name}: actions must be in 0..{NUM_ACTIONS - 1} (stop, -x, +x, -y, +y)")

    def _counters(self) -> dict[str, torch.Tensor]:
        return {"caps": self._caps, "ids": self._ids, "steps": self._steps, "episode": self._episode}

    def state_dict(self) -> dict[str, torch.Tensor]:
        """() -> {name: tensor}: the declared state, the team, the counters, seed and env_offset (a checkpoint)."""
        state = {k: v.clone() for k, v in self.state.items()}
        state.update({k: v.clone() for k, v in self._counters().items()})
        state.update(seed=torch.tensor(self.seed), env_offset=torch.tensor(self.env_offset))
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """{name: tensor} -> None: restore a ``state_dict`` (the same keys and shapes, else ValueError)."""
        mine = {**self.state, **self._counters()}
        if set(state) != set(mine) | set(_COUNTERS):
            raise ValueError(f"{self.name}: state dict keys must be {sorted(set(mine) | set(_COUNTERS))}, "
                             f"got {sorted(state)}")
        for k, now in mine.items():
            if state[k].shape != now.shape:
                raise ValueError(f"{self.name}: state {k!r} has shape {tuple(state[k].shape)}, expected "
                                 f"{tuple(now.shape)}")
        loaded = {k: state[k].to(self.device, now.dtype).clone() for k, now in mine.items()}
        self.state.update({k: loaded[k] for k in self.state})
        self._caps, self._ids, self._steps, self._episode = (loaded[k] for k in ("caps", "ids", "steps", "episode"))
        self.seed, self.env_offset = int(state["seed"]), int(state["env_offset"])
        self._env_index = torch.arange(self.env_offset, self.env_offset + self.num_envs, device=self.device)
        self.refresh()


def spec_for(cls: type, spec: EnvSpec | str | None) -> EnvSpec:
    """The spec an env is built for: the one given (or named), else the registry's one whose env_class is ``cls``."""
    from capcli import registry

    if isinstance(spec, EnvSpec):
        return spec
    if isinstance(spec, str):
        return registry.get_env(spec)
    found = []
    for candidate in registry.envs(installed=False).values():
        try:
            if resolve(candidate.env_class) is cls:
                found.append(candidate)
        except Exception:  # another plugin's class that does not import is not this one
            continue
    if len(found) != 1:
        names = [s.name for s in found]
        raise ValueError(f"{cls.__name__}: {'no registered env spec' if not found else f'the specs {names}'} "
                         "name it as env_class; build it with spec=<EnvSpec or name> (make_env does)")
    return found[0]
