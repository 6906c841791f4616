"""Scripted HMT teams: hand-written controllers that probe what a reward rule pays for.

Two strategies, batched like the env (no loop over envs or robots):
- ``finish``: each empty robot fetches, of the materials still needed, the one it carries most
  of; the team fills the quotas as fast as this simple rule can.
- ``stall``: each empty robot fetches, of the materials still needed, the one it carries least
  of (but more than nothing), so every trip moves little material and the quotas fill late.

If a reward rule gives ``stall`` a higher return than ``finish``, a return-maximising learner is
paid not to finish: see docs/hmt_reward.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from capcli.envs.api import Team
from capcli.envs.hmt import CONCRETE_DEPOT, LUMBER_DEPOT, SITE, HMTEnv

STRATEGIES = ("finish", "stall")
_VELOCITY_LEAD = 0.3
"""Steer at target - position - lead x velocity: brakes before the zone instead of overshooting."""


def scripted_actions(env: HMTEnv, strategy: str) -> torch.Tensor:
    """``(B, N)`` actions of ``strategy`` for the env's current state."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; expected one of {list(STRATEGIES)}")
    caps = env.team.capabilities
    needed = (env.quotas - env.delivered > 1e-6).unsqueeze(1)  # (B, 1, 2)
    if strategy == "finish":
        material = (caps * needed).argmax(-1)
    else:
        material = caps.masked_fill((caps <= 0) | ~needed, float("inf")).argmin(-1)
    zones = torch.tensor([LUMBER_DEPOT, CONCRETE_DEPOT, SITE], device=caps.device)
    carrying = env.loads.sum(-1, keepdim=True) > 0
    target = torch.where(carrying, zones[2], zones[material])
    error = target - env.positions - _VELOCITY_LEAD * env.velocities
    return (error.unsqueeze(-2) * env.directions).sum(-1).argmax(-1)


@dataclass
class ScriptedResult:
    strategy: str
    variant: str
    mean_return: float
    mean_discounted_return: float
    quota_met: float
    """Share of episodes that met both quotas."""
    mean_steps: float


def play(team: Team, strategy: str, variant: str, seed: int = 0, gamma: float = 0.99) -> ScriptedResult:
    """One episode per team row with ``strategy`` under ``variant``'s reward rules."""
    B, N = team.ids.shape
    env = HMTEnv(B, N, variant=variant, seed=seed)
    env.reset(team)
    alive = torch.ones(B, dtype=torch.bool)
    ret, discounted, steps = torch.zeros(B), torch.zeros(B), torch.zeros(B)
    met = torch.zeros(B, dtype=torch.bool)
    for t in range(env.max_steps):
        result = env.step(scripted_actions(env, strategy))
        reward = result.reward * alive
        ret += reward
        discounted += gamma**t * reward
        steps += alive
        met |= result.terminated & alive
        alive &= ~result.done
        if not bool(alive.any()):
            break
    return ScriptedResult(strategy, variant, float(ret.mean()), float(discounted.mean()), float(met.float().mean()),
                          float(steps.mean()))
