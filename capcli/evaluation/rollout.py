"""Batched evaluation rollouts and the per-episode summaries the ``/episode`` topic records.

One batch holds every team x episode of one team size (``Team.repeat_interleave``). The batch
is stepped until every env has finished once; envs never reset themselves, so a finished env
keeps being stepped but its results are masked out of its episode (``t < length``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from capcli.envs.api import Team
from capcli.envs.summary import summary_columns
from capcli.errors import UserError
from capcli.policies.acting import sample_actions
from capcli.policies.protocol import Actor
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
def rollout(
    env: Any, actor: Actor, team: Team, greedy: bool = True, generator: torch.Generator | None = None
) -> Rollouts:
    """Reset ``env`` with ``team`` and step it until every env's episode has ended."""
    B, device = env.num_envs, env.device
    obs = env.reset(team)
    quotas = env.quotas.clone() if hasattr(env, "quotas") else None
    positions, velocities, loads = [env.positions.clone()], [env.velocities.clone()], [env.loads.clone()]
    rewards: list[torch.Tensor] = []
    actions: list[torch.Tensor] = []
    metrics: dict[str, list[torch.Tensor]] = {name: [] for name in env.metric_names}
    length = torch.zeros(B, dtype=torch.long, device=device)
    terminated = torch.zeros(B, dtype=torch.bool, device=device)
    running = torch.ones(B, dtype=torch.bool, device=device)
    for t in range(env.max_steps):
        logits = actor(obs, team, env.adjacency)
        if not bool(torch.isfinite(logits[running]).all()):  # argmax of NaN is action 0: a score of nothing
            bad = int((~torch.isfinite(logits)).flatten(1).any(1).logical_and(running).nonzero()[0])
            raise UserError(f"the actor's action logits are not finite (NaN or Inf) at step {t} of episode {bad} "
                            f"of the size-{team.size} batch; no episode file was written (training would have "
                            "failed on this: check the checkpoint and the architecture's forward pass)")
        step_actions = logits.argmax(-1) if greedy else sample_actions(logits, generator)
        result = env.step(step_actions)
        obs = result.obs
        actions.append(step_actions)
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
        length=length.cpu(),
        terminated=terminated.cpu(),
        rewards=torch.stack(rewards).float().cpu(),
        metrics={k: torch.stack(v).float().cpu() for k, v in metrics.items()},
        positions=torch.stack(positions).cpu(),
        velocities=torch.stack(velocities).cpu(),
        loads=torch.stack(loads).cpu(),
        actions=torch.stack(actions).cpu(),
        quotas=None if quotas is None else quotas.cpu(),
    )


def summarise(env_name: str, r: Rollouts, team: Team, max_steps: int, split: str,
              episodes_per_team: int) -> list[dict[str, Any]]:
    """One ``/episode`` summary per env of the batch: the common columns, then the env's own
    (``capcli.envs.summary``); field names as docs/architecture.md ("Episode files") lists them."""
    B, length = team.num_envs, r.length
    columns: dict[str, Any] = {
        "team_index": (torch.arange(B) // episodes_per_team).tolist(),
        "episode": (torch.arange(B) % episodes_per_team).tolist(),
        "capabilities": team.capabilities.tolist(),
        "ids": team.ids.tolist(),
        "return": r.returns.tolist(),
        "steps": length.tolist(),
    }
    columns.update(summary_columns(env_name, r.metrics, length, r.terminated, r.quotas, max_steps))
    size = team.size
    keys = list(columns)
    return [
        {"split": split, "team_size": size, **dict(zip(keys, values))}
        for values in zip(*(columns[k] for k in keys))
    ]
