"""Batched evaluation rollouts and the per-episode summaries the ``/episode`` topic records.

One batch holds every team x episode of one team size (``Team.repeat_interleave``). The batch
is stepped until every env has finished once; envs never reset themselves, so a finished env
keeps being stepped but its results are masked out of its episode (``t < length``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from capcli.envs.api import Team
from capcli.store.episodes import EpisodeSteps


@dataclass
class Rollouts:
    """What a batch of B episodes did, time-major; entries at ``t >= length[b]`` are not env b's."""

    length: torch.Tensor  # (B,) long, steps until the episode ended
    terminated: torch.Tensor  # (B,) bool, ended by termination (HMT: quotas met) rather than time
    rewards: torch.Tensor  # (T, B) team reward of step t
    metrics: dict[str, torch.Tensor]  # name -> (T, B) per-step metric
    positions: torch.Tensor  # (T+1, B, N, 2) reset state, then after each step
    velocities: torch.Tensor  # (T+1, B, N, 2)
    loads: torch.Tensor  # (T+1, B, N, K)
    actions: torch.Tensor  # (T, B, N)
    quotas: torch.Tensor | None  # (B, 2) HMT quotas of the episode

    @property
    def alive(self) -> torch.Tensor:
        """``(T, B)`` bool: step t belongs to env b's episode."""
        return torch.arange(self.rewards.shape[0]).unsqueeze(1) < self.length

    @property
    def returns(self) -> torch.Tensor:
        return (self.rewards * self.alive).sum(0)

    def episode_steps(self) -> list[EpisodeSteps]:
        """Per-episode slices (numpy views) for the episode writer."""
        pos, vel, loads = self.positions.numpy(), self.velocities.numpy(), self.loads.numpy()
        actions, rewards = self.actions.numpy(), self.rewards.numpy()
        return [
            EpisodeSteps(pos[: n + 1, b], vel[: n + 1, b], actions[:n, b], rewards[:n, b], loads[: n + 1, b])
            for b, n in enumerate(self.length.tolist())
        ]


@torch.no_grad()
def rollout(env: Any, actor: nn.Module, team: Team, greedy: bool = True, generator: torch.Generator | None = None) -> Rollouts:
    """Reset ``env`` with ``team`` and step it until every env's episode has ended."""
    from capcli.ppo import act

    B, device = env.num_envs, env.device
    obs = env.reset(team)
    quotas = env.quotas.clone() if hasattr(env, "quotas") else None
    positions, velocities, loads = [env.positions.clone()], [env.velocities.clone()], [env.loads.clone()]
    rewards, actions, metrics = [], [], {name: [] for name in env.metric_names}
    length = torch.zeros(B, dtype=torch.long, device=device)
    terminated = torch.zeros(B, dtype=torch.bool, device=device)
    running = torch.ones(B, dtype=torch.bool, device=device)
    for t in range(env.max_steps):
        a = act(actor, obs, team, env.adjacency, greedy=greedy, generator=generator)
        result = env.step(a)
        obs = result.obs
        actions.append(a)
        rewards.append(result.reward)
        for name in metrics:
            metrics[name].append(result.metrics[name])
        positions.append(env.positions.clone())
        velocities.append(env.velocities.clone())
        loads.append(env.loads.clone())
        ending = running & result.done
        length = torch.where(ending, t + 1, length)
        terminated |= ending & result.terminated
        running &= ~result.done
        if not running.any():
            break
    length = torch.where(running, len(rewards), length)  # only if an env never reports done
    # Everything to the CPU once: the summaries and the episode file are built there.
    return Rollouts(
        length=length.cpu(), terminated=terminated.cpu(), rewards=torch.stack(rewards).float().cpu(),
        metrics={k: torch.stack(v).float().cpu() for k, v in metrics.items()},
        positions=torch.stack(positions).cpu(), velocities=torch.stack(velocities).cpu(), loads=torch.stack(loads).cpu(),
        actions=torch.stack(actions).cpu(), quotas=None if quotas is None else quotas.cpu(),
    )


def _at(series: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """``series[step[b], b]`` for a ``(T, B)`` series."""
    return series.gather(0, step.unsqueeze(0)).squeeze(0)


def _by_step(series: torch.Tensor, length: torch.Tensor, max_steps: int) -> torch.Tensor:
    """``(max_steps, B)``: the series of each episode, padded with its last value (as the paper's figures do)."""
    t = torch.arange(max_steps).unsqueeze(1)
    return series.gather(0, torch.minimum(t, length.unsqueeze(0) - 1).expand(-1, series.shape[1]))


def summarise(env_name: str, r: Rollouts, team: Team, max_steps: int, split: str, episodes_per_team: int,
              team_offset: int = 0) -> list[dict[str, Any]]:
    """One ``/episode`` summary per env of the batch, field names as DESIGN.md §7 / the report reads them."""
    B, length = team.num_envs, r.length
    alive = r.alive.float()
    last = length - 1
    columns: dict[str, Any] = {
        "team_index": (torch.arange(B) // episodes_per_team + team_offset).tolist(),
        "episode": (torch.arange(B) % episodes_per_team).tolist(),
        "capabilities": team.capabilities.tolist(),
        "ids": team.ids.tolist(),
        "return": r.returns.tolist(),
        "steps": length.tolist(),
    }
    m = r.metrics
    if env_name == "hsn":
        columns.update(
            overlap=((m["overlap"] * alive).sum(0) / length).tolist(),
            connected_final=(_at(m["connected"], last) > 0.5).tolist(),
            connected_frac=((m["connected"] * alive).sum(0) / length).tolist(),
            violations=(m["violations"] * alive).sum(0).tolist(),
            collisions=(m["collisions"] * alive).sum(0).tolist(),
            boundary_violations=(m["boundary_violations"] * alive).sum(0).tolist(),
            connected_by_step=(_by_step(m["connected"], length, max_steps) > 0.5).T.tolist(),
        )
    elif env_name == "hmt":
        assert r.quotas is not None
        columns.update(
            steps_to_quota=torch.where(r.terminated, length, max_steps).tolist(),
            quota_met=(_at(m["quota_met"], last) > 0.5).tolist(),
            surplus=_at(m["surplus"], last).tolist(),
            quota_lumber=r.quotas[:, 0].round().long().tolist(),
            quota_concrete=r.quotas[:, 1].round().long().tolist(),
            quota_met_by_step=(_by_step(m["quota_met"], length, max_steps) > 0.5).T.tolist(),
            lumber_remaining_by_step=_rounded(_by_step(m["lumber_remaining"], length, max_steps).T),
            concrete_remaining_by_step=_rounded(_by_step(m["concrete_remaining"], length, max_steps).T),
        )
    else:
        raise ValueError(f"no episode summary for env {env_name!r}; expected hsn or hmt")
    size = team.size
    keys = list(columns)
    return [
        {"split": split, "team_size": size, **dict(zip(keys, values))}
        for values in zip(*(columns[k] for k in keys))
    ]


def _rounded(x: torch.Tensor) -> list:
    """Fractions to 6 decimals: float32 noise in JSON is bytes, not information."""
    return np.round(x.double().numpy(), 6).tolist()
