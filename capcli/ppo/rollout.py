"""The training rollout of ``capcli.ppo``: preallocated ``(T, B, ...)`` buffers, episode statistics, and
the collection loop (stochastic actions, masked resets, training-team resampling)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from capcli.envs.api import Team
from capcli.policies import sample_actions
from capcli.ppo.functional import log_softmax
from capcli.ppo.parts import Parts, autocast


@dataclass
class Rollout:
    """Preallocated ``(T, B, ...)`` buffers, refilled in place every update."""

    obs: torch.Tensor  # observation acted on at t
    next_obs: torch.Tensor  # observation returned by step t (the final one where an episode ended)
    capabilities: torch.Tensor
    ids: torch.Tensor
    adjacency: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    done: torch.Tensor

    @staticmethod
    def allocate(T: int, B: int, N: int, obs_dim: int, cap_dim: int, device: torch.device) -> Rollout:
        def z(*shape: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.zeros(shape, dtype=dtype, device=device)

        return Rollout(
            z(T, B, N, obs_dim), z(T, B, N, obs_dim), z(T, B, N, cap_dim), z(T, B, N, dtype=torch.long),
            z(T, B, N, N, dtype=torch.bool), z(T, B, N, dtype=torch.long), z(T, B, N), z(T, B),
            z(T, B, dtype=torch.bool), z(T, B, dtype=torch.bool),
        )

    def team(self) -> Team:
        """The team of every (t, env) row, flattened to ``(T*B, N, ...)``."""
        return Team(self.capabilities.flatten(0, 1), self.ids.flatten(0, 1))


class EpisodeStats:
    """Per-env running episode sums, and totals over the episodes finished since the last ``read``.

    Return and length are sums over the episode; a metric in ``final_metrics`` takes its value at
    the episode's last step (HMT's quota met: a flag only true on the last step), any other its
    per-step mean. ``steps_to_quota`` (HMT) is the length of an episode that ended by termination,
    else ``max_steps``, as the evaluation counts it. All tensors: no host sync inside the rollout loop.
    """

    def __init__(self, num_envs: int, metric_names: tuple[str, ...], device: torch.device,
                 final_metrics: tuple[str, ...] = (), max_steps: int | None = None):
        extra = ("steps_to_quota",) if "quota_met" in final_metrics else ()
        self.names = ("return", "length") + tuple(metric_names) + extra
        self._final = torch.tensor([name in final_metrics for name in metric_names], device=device)
        self._max_steps = float(max_steps or 0)
        self.running = torch.zeros(len(self.names) - len(extra), num_envs, device=device)
        self.finished = torch.zeros(len(self.names), device=device)  # sums of per-episode values
        self.count = torch.zeros((), device=device)
        self._ones = torch.ones(num_envs, device=device)
        self.last: dict[str, float] = {name: float("nan") for name in self.names}

    def step(self, reward: torch.Tensor, metrics: dict[str, torch.Tensor], done: torch.Tensor, any_done: bool) -> None:
        names = self.names[2:2 + len(self._final)]
        values = torch.stack([metrics[name] for name in names]) if names else self.running[2:, :]
        self.running[:2] += torch.stack([reward, self._ones])
        if names:
            self.running[2:] = torch.where(self._final[:, None], values, self.running[2:] + values)
        if any_done:
            length = self.running[1]
            means = torch.where(self._final[:, None], self.running[2:], self.running[2:] / length)
            rows = [self.running[:2], means]
            if len(self.names) > len(self.running):
                met = metrics["quota_met"] > 0.5
                rows.append(torch.where(met, length, self._max_steps)[None])
            per_episode = torch.cat(rows)
            self.finished += (per_episode * done).sum(1)
            self.count += done.sum()
            self.running *= ~done

    def read(self) -> dict[str, float]:
        """Means over the episodes finished since the last read (the previous means if none did; NaN
        before the first), and ``episodes``: how many finished."""
        count = float(self.count)
        if count > 0:
            self.last = {name: v / count for name, v in zip(self.names, self.finished.tolist())}
        self.finished.zero_()
        self.count.zero_()
        return {**self.last, "episodes": count}

    def state_dict(self) -> dict[str, Any]:
        return {"running": self.running.clone(), "finished": self.finished.clone(), "count": self.count.clone(),
                "last": dict(self.last)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.running.copy_(state["running"])
        self.finished.copy_(state["finished"])
        self.count.copy_(state["count"])
        self.last = dict(state["last"])


@torch.inference_mode()
def collect(parts: Parts, buf: Rollout, obs: torch.Tensor, stats: EpisodeStats) -> torch.Tensor:
    """Fill ``buf`` with T steps of stochastic actions; returns the observation to act on next.

    Inference mode (not just no_grad) drops all autograd bookkeeping: ~20% faster at these small
    batches. The buffers are ordinary tensors written in place; tensors made here (the returned
    observation, env state) are inference tensors, which nothing edits in place outside.
    """
    env, resampler = parts.env, parts.resampler
    team = resampler.team  # changes only when an episode ends
    precision = autocast(parts.precision, parts.device)
    for t in range(buf.obs.shape[0]):
        adjacency = env.adjacency
        buf.obs[t] = obs
        buf.capabilities[t] = team.capabilities
        buf.ids[t] = team.ids
        buf.adjacency[t] = adjacency
        with precision:
            logits = parts.actor(obs, team, adjacency).float()
        actions = sample_actions(logits, parts.generator)
        buf.actions[t] = actions
        buf.logprobs[t] = log_softmax(logits).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        result = env.step(actions)
        done = result.done
        buf.next_obs[t] = result.obs
        buf.rewards[t] = result.reward
        buf.terminated[t] = result.terminated
        buf.done[t] = done
        # Envs never auto-reset. Most steps end no episode (HSN: 1 in 81), and a masked reset
        # still costs a full pass, so skip it; one host sync per step is cheap on CPU.
        any_done = bool(done.any())
        stats.step(result.reward, result.metrics, done, any_done)
        if any_done:
            team = resampler.episode_done(done)
            obs = env.reset(team, mask=done)
        else:
            obs = result.obs
    return obs
