"""What every system of ``capcli bench peers`` shares: its row, the greedy evaluation that makes the curve,
and the budget (training wall clock, paused while the greedy policy plays)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

ENV = "hsn"
TEAM_SIZE = 4
DEFAULT_TARGET = -200.0
"""Greedy training-teams return (HSN ``paper`` reward summed over the 81 steps, mean over the 5
teams x 4 episodes) that the race times. On these episodes uniform random actions score -338,
all-stop -348 and the best constant action (-x) -211, so -200 needs a policy that reacts to its
observation. For scale: capcli's stochastic training-rollout return is -117 (CA(MLP)) / -139
(CA+CC(GNN)) after 337k env steps and -98 / -66 after 2M."""


@dataclass
class PeerRow:
    system: str
    status: str
    """'ok', 'skipped' (an extra is missing: see ``reason``) or 'failed'."""
    reason: str = ""
    env_steps: int = 0
    train_wall_s: float = 0.0
    env_steps_per_s: float = 0.0
    target: float = DEFAULT_TARGET
    reached: bool = False
    steps_to_target: int | None = None
    wall_to_target_s: float | None = None
    best_return: float = -math.inf
    final_return: float = -math.inf
    peak_rss_mb: float = 0.0
    evals: int = 0
    curve: list[tuple[int, float, float]] = field(default_factory=list)
    """(env steps, training wall s, greedy return) after each update."""
    start_return: float | None = None
    """Greedy return of the untrained policy (evaluated before the first step)."""
    setup_s: float = 0.0
    """Building the system (config, env, networks) before its first step; not in train_wall_s."""
    settings: str = ""


class GreedyEval:
    """Greedy play of every training team, ``episodes`` episodes each, on ``capcli.envs`` (fixed seed).

    ``act(obs (B, N, obs_dim), team, adjacency (B, N, N)) -> actions (B, N) long``.
    """

    def __init__(self, env_name: str = ENV, episodes: int = 4, seed: int = 2023) -> None:
        from capcli.envs import make_env, training_teams

        teams = training_teams(env_name)
        self.team = teams.repeat_interleave(episodes)
        self.env = make_env(env_name, self.team.num_envs, teams.size, seed=seed)
        self.seed = seed
        self._make = (env_name, self.team.num_envs, teams.size)

    @torch.inference_mode()
    def __call__(self, act: Callable) -> float:
        from capcli.envs import make_env

        env = make_env(*self._make, seed=self.seed)  # the same starts every time
        obs = env.reset(self.team)
        total = torch.zeros(env.num_envs)
        alive = torch.ones(env.num_envs, dtype=torch.bool)
        for _ in range(env.max_steps):
            actions = act(obs, self.team, env.adjacency).to(torch.long).reshape(env.num_envs, env.team_size)
            result = env.step(actions)
            total += torch.where(alive, result.reward, 0.0)
            alive &= ~result.done
            obs = result.obs
            if not bool(alive.any()):
                break
        return float(total.mean())


class Budget:
    """Training wall clock (paused during evaluation), the budget, and the curve."""

    def __init__(self, row: PeerRow, seconds: float, max_steps: int, evaluate: GreedyEval) -> None:
        self.row, self.seconds, self.max_steps, self.evaluate = row, seconds, max_steps, evaluate
        self.train_s = 0.0
        self._created = self._since = time.perf_counter()

    def start(self, act: Callable) -> None:
        """Training begins: what came before (imports, config, building) is the setup time; the
        untrained greedy policy's return is recorded (untimed) as ``start_return``."""
        self.row.setup_s = round(time.perf_counter() - self._created, 3)
        self.row.start_return = round(self.evaluate(act), 2)
        self._since = time.perf_counter()

    def checkpoint(self, env_steps: int, act: Callable) -> bool:
        """Record an update; True while the budget lasts."""
        now = time.perf_counter()
        self.train_s += now - self._since
        ret = self.evaluate(act)
        row = self.row
        row.curve.append((int(env_steps), round(self.train_s, 3), round(ret, 2)))
        row.evals += 1
        row.env_steps, row.train_wall_s = int(env_steps), round(self.train_s, 3)
        row.best_return, row.final_return = max(row.best_return, ret), ret
        if not row.reached and ret >= row.target:
            row.reached, row.steps_to_target, row.wall_to_target_s = True, int(env_steps), round(self.train_s, 3)
        self._since = time.perf_counter()
        return self.train_s < self.seconds and env_steps < self.max_steps
