"""Pure tensor functions of PPO: advantages, n-step returns, losses. Time-major ``(T, B, ...)``.

Conventions shared by every function here, for step ``t`` of a rollout of length ``T``:
- ``rewards[t]``: reward of the joint action at ``t`` (team reward, broadcast over robots);
- ``values[t]``: V(s_t) of the observation acted on at ``t``;
- ``next_values[t]``: V of the observation *returned* by step ``t``. For an episode cut by the
  time limit this is the final observation (not the next episode's reset observation), so
  truncation bootstraps correctly; for the last step it is the rollout's bootstrap value;
- ``terminated[t]``: the episode really ended (no value beyond it);
- ``done[t]``: terminated or truncated (the trajectory does not continue into ``t + 1``).
Masks are ``(T, B)`` and broadcast over trailing dims (robots).
"""

from __future__ import annotations

from typing import NamedTuple

import torch


def _expand(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return mask.reshape(mask.shape + (1,) * (like.dim() - mask.dim())).expand_as(like)


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    done: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE(lambda) -> (advantages, returns = advantages + values), both shaped like ``values``."""
    rewards = _expand(rewards, values) if rewards.dim() < values.dim() else rewards
    not_term = (~_expand(terminated, values)).to(values.dtype)
    not_done = (~_expand(done, values)).to(values.dtype)
    deltas = rewards + gamma * not_term * next_values - values
    advantages = torch.zeros_like(values)
    running = torch.zeros_like(values[0])
    for t in reversed(range(values.shape[0])):
        running = deltas[t] + gamma * lam * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values


def nstep_returns(
    rewards: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    done: torch.Tensor,
    gamma: float,
    n: int,
) -> torch.Tensor:
    """n-step returns G_t = sum_{k<m} gamma^k r_{t+k} + gamma^m V(next obs of t+m-1).

    m = n, or fewer where the episode ends (a truncation bootstraps from its final observation,
    a termination adds nothing) or the rollout ends (bootstraps from ``next_values[T-1]``).
    """
    if n < 1:
        raise ValueError(f"n-step returns need n >= 1, got {n}")
    T = next_values.shape[0]
    rewards = _expand(rewards, next_values) if rewards.dim() < next_values.dim() else rewards
    returns = torch.zeros_like(next_values)
    alive = torch.ones_like(done, dtype=torch.bool)  # (T, B): still accumulating
    t = torch.arange(T, device=done.device)
    discount = 1.0
    for k in range(n):
        idx = (t + k).clamp(max=T - 1)
        in_range = (t + k < T).reshape((T,) + (1,) * (done.dim() - 1))
        live = alive & in_range
        returns += _expand(live, returns) * discount * rewards[idx]
        last = (t + k >= T - 1).reshape(in_range.shape) | (k == n - 1)
        stop = live & (done[idx] | last)
        bootstrap = _expand(stop & ~terminated[idx], returns)
        returns += bootstrap * (discount * gamma) * next_values[idx]
        alive = live & ~stop
        discount *= gamma
    return returns


class PolicyLoss(NamedTuple):
    loss: torch.Tensor
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor


def clipped_policy_loss(
    new_logprob: torch.Tensor, old_logprob: torch.Tensor, advantages: torch.Tensor, clip: float
) -> PolicyLoss:
    """PPO's clipped surrogate (to minimise): mean of max(-A r, -A clip(r, 1-eps, 1+eps)).

    ``approx_kl`` is the low-variance estimator mean((r - 1) - log r) (Schulman's k3).
    """
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - clip, 1.0 + clip)
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip).float().mean()
    return PolicyLoss(torch.max(unclipped, clipped).mean(), approx_kl, clip_fraction)


def value_loss(
    new_values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, clip: float | None
) -> torch.Tensor:
    """0.5 * mean squared error to the returns; with ``clip``, PPO's pessimistic clipped variant."""
    unclipped = (new_values - returns) ** 2
    if clip is None:
        return 0.5 * unclipped.mean()
    clipped = (old_values + (new_values - old_values).clamp(-clip, clip) - returns) ** 2
    return 0.5 * torch.max(unclipped, clipped).mean()


def normalise(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    return (x - x.mean()) / (x.std() + eps)


def log_softmax(logits: torch.Tensor) -> torch.Tensor:
    """``log_softmax`` over the last dim, spelled out: torch's kernel is ~3x slower (forward and
    backward) on a last dim of 5 actions. Equal to it up to float rounding (1 ulp)."""
    shifted = logits - logits.detach().amax(-1, keepdim=True)
    return shifted - shifted.exp().sum(-1, keepdim=True).log()


def categorical_logprob_entropy(logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-probability of ``actions`` and entropy, per robot, from logits ``(..., A)``."""
    log_probs = log_softmax(logits)
    logprob = log_probs.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    entropy = -(log_probs.exp() * log_probs).sum(-1)
    return logprob, entropy

