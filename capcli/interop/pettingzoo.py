"""capcli's HSN and HMT as a PettingZoo ``ParallelEnv`` (extra ``capcli[pettingzoo]``).

One env (B = 1) of capcli's batched env; every rule is capcli's. Robots are agents
``robot_0 .. robot_{N-1}``, each with ``Discrete(5)`` actions (0 stop, 1 -x, 2 +x, 3 -y, 4 +y) and the
team's shared reward. An episode ends for every robot at once: ``terminations`` and
``truncations`` are capcli's ``terminated`` / ``truncated`` (HSN: truncated after 81 steps).

Observations (option ``arch``, default ``ca_mlp``): what that architecture's actor sees of its
own robot (``capcli.policies.features.actor_inputs``: own obs + capability, or + one-hot pool id
for ``id_*``). With ``flatten=False`` (default) each robot's observation is a ``Dict``:
``observation`` (that actor input), ``capability`` (C floats) and ``id`` (pool id, -1 if not in the
pool). With ``flatten=True`` it is the ``observation`` Box alone (for learners such as SB3 that
want one Box). GNN architectures also exchange messages between robots; a per-agent env cannot
do that for them, so learners here see the per-robot input only. ``state()`` is every robot's
input, concatenated (what capcli's centralised critic sees).

Teams: ``team=None`` gives the 5 training teams (4 robots), redrawn every ``resample_every``
episodes exactly as capcli's PPO does; an int 0..4 fixes one training team; a
``capcli.envs.Team`` or an ``N x C`` list of capabilities fixes any team.
``reset(seed=s)`` restarts the env and the team draws from seed s; ``reset()`` starts the next
episode of the same stream.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from capcli.interop import Observer, TeamSource, _capcli, check_env_name, require

require("pettingzoo")
require("gymnasium", "pettingzoo")

from gymnasium import spaces  # noqa: E402
from pettingzoo import ParallelEnv  # noqa: E402


class CapcliParallelEnv(ParallelEnv):
    """See the module docstring."""

    metadata = {"name": "capcli_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, env_name: str = "hsn", team: Any = None, team_size: int = 4, variant: str = "paper",
                 seed: int = 0, *, arch: str = "ca_mlp", flatten: bool = False, resample_every: int = 10,
                 device: str = "cpu", **options) -> None:
        c = _capcli()
        self.env_name = check_env_name(env_name)
        self.render_mode = None
        self._make = dict(name=env_name, num_envs=1, team_size=team_size, variant=variant, device=device, **options)
        self._team_arg, self._resample_every, self._device = team, resample_every, device
        self.team_size, self.flatten = team_size, bool(flatten)
        self._seed(seed)  # ValueError for a bad variant, option, size or team
        self.observer = Observer(arch, self.env.obs_dim, self.env.cap_dim, team_size)
        self.observer.check_team(self.teams.team)
        self.possible_agents = [f"robot_{i}" for i in range(team_size)]
        self.agents: list[str] = []
        self.metadata = dict(self.metadata, name=f"capcli_{env_name}_v0")
        box = spaces.Box(-np.inf, np.inf, (self.observer.dim,), np.float32)
        if self.flatten:
            obs_space: spaces.Space = box
        else:
            obs_space = spaces.Dict({
                "observation": box,
                "capability": spaces.Box(-np.inf, np.inf, (self.env.cap_dim,), np.float32),
                "id": spaces.Discrete(c["POOL_SIZE"] + 1, start=-1),
            })
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(c["NUM_ACTIONS"]) for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (team_size * self.observer.dim,), np.float32)
        self._obs: torch.Tensor | None = None
        self._started = False

    def _seed(self, seed: int) -> None:
        """A new env and team stream for ``seed``: episode counters back at 0, so reset(seed) repeats."""
        self.env = _capcli()["make_env"](seed=int(seed), **self._make)
        self.teams = TeamSource(self.env_name, 1, self.team_size, self.env.cap_dim, self._team_arg,
                                resample_every=self._resample_every, seed=int(seed), device=self._device)
        self.env.check_team(self.teams.team)  # capcli's own check: shape, range, ids
        self._started = False

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    # --- PettingZoo API ------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed(seed)
        elif self._started:
            # the episode that was running counts as finished (for the team redraws)
            self.teams.episode_done(torch.ones(1, dtype=torch.bool, device=self.env.device))
        team = self.teams.team
        self._obs = self.env.reset(team)
        self._started = True
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise ValueError("step() called on a finished episode; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions missing for {missing}")
        joint = torch.tensor([[int(actions[a]) for a in self.possible_agents]], dtype=torch.long,
                             device=self.env.device)
        result = self.env.step(joint)
        self._obs = result.obs
        reward = float(result.reward[0])
        terminated, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        info = {k: float(v[0]) for k, v in result.metrics.items()}
        obs = self._observations()
        agents = self.agents
        rewards = dict.fromkeys(agents, reward)
        terms = dict.fromkeys(agents, terminated)
        truncs = dict.fromkeys(agents, truncated)
        infos = {a: dict(info) for a in agents}
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _inputs(self) -> torch.Tensor:
        if self._obs is None:
            raise RuntimeError("reset() the env before stepping or observing it (the PettingZoo API's order)")
        return self.observer.inputs(self._obs, self.teams.team)[0]

    def _observations(self) -> dict[str, Any]:
        x = self._inputs().cpu().numpy()
        if self.flatten:
            return {a: x[i] for i, a in enumerate(self.possible_agents)}
        team = self.teams.team
        caps = team.capabilities[0].to(torch.float32).cpu().numpy()
        ids = team.ids[0].cpu().numpy()
        return {a: {"observation": x[i], "capability": caps[i], "id": np.int64(ids[i])}
                for i, a in enumerate(self.possible_agents)}

    def state(self) -> np.ndarray:
        if self._obs is None:
            raise ValueError("state() before reset()")
        return self._inputs().reshape(-1).cpu().numpy()

    def render(self) -> None:
        return None

    def close(self) -> None:
        pass


def parallel_env(env_name: str = "hsn", team: Any = None, team_size: int = 4, variant: str = "paper",
                 seed: int = 0, **options) -> CapcliParallelEnv:
    """A PettingZoo ``ParallelEnv`` over one env of capcli's batched ``env_name`` (see the module docstring).

    Options: ``arch`` (whose actor input is the observation, default ``ca_mlp``), ``flatten``
    (observation = that Box only), ``resample_every`` (training-team redraws, default 10),
    ``device``, and every ``capcli.envs.make_env`` option (``comm_radius``, ``safety``,
    ``eval_penalty``, ``env_offset``).
    """
    return CapcliParallelEnv(env_name, team, team_size, variant, seed, **options)


__all__ = ["CapcliParallelEnv", "parallel_env"]
