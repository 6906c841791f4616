"""``capcli evaluate --on-env ENV``: a run evaluated on an env other than the one it was trained on (issue 31 §4),
into ``eval/<split>@env=ENV.mcap`` beside the split's own file.

The rule: a policy reads each robot's observation and capability vector, so the target env must give the same
layout, or the trained one's with what the target does not have at its end, filled with a value fixed for the
whole evaluation:

- capabilities: the target's names are the first of the trained env's, in order; a trained capability the
  target does not have is fixed at its largest value in the trained env's pool ("full": HMT-with-battery's
  battery on plain HMT);
- observation: the target's is the trained env's less the per-robot state the trained env declares and the
  target does not (``RobotState``, the battery's ``charge``), which is fixed at its reset value (a full charge),
  in declaration order, and must account for the whole difference in width.

Anything else is one message that names both layouts. The episode file's metadata says where it was evaluated
(``evaluated_env``, ``eval_overrides``); its ``env`` stays the run's, whose identity it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from capcli.errors import UserError


@dataclass(frozen=True)
class Layout:
    """What a policy of an env reads: each robot's observation width and capability names, and the per-robot state
    the env declares (name -> (width, reset value))."""

    env: str
    obs_dim: int
    capabilities: tuple[str, ...]
    states: dict[str, tuple[int, float | None]]

    def describe(self) -> str:
        return f"{self.env}: observation {self.obs_dim} wide, capabilities ({', '.join(self.capabilities)})"


def layout(env_name: str) -> Layout:
    from capcli import registry
    from capcli.envs import make_env

    env: Any = make_env(env_name, 1, 4)
    declared = env.declared() if hasattr(env, "declared") else ()
    states = {s.name: (int(torch.Size(s.shape).numel()), s.reset) for s in declared if s.per_robot}
    return Layout(env_name, int(env.obs_dim), tuple(registry.get_env(env_name).capabilities), states)


@dataclass(frozen=True)
class Fill:
    """What the target env lacks, fixed: appended to each robot's observation and capabilities."""

    obs: tuple[float, ...]
    capabilities: tuple[float, ...]
    note: str = ""
    """What was fixed, in words (the episode file records it)."""


def fill_for(trained: Layout, target: Layout, pool_max: tuple[float, ...]) -> Fill:
    """The ``Fill`` that lets a policy of ``trained`` act in ``target``; ``UserError`` naming both layouts when none
    does. ``pool_max``: the largest value of each capability in the trained env's pool."""
    n = len(target.capabilities)
    problem = ""
    if trained.capabilities[:n] != target.capabilities:
        problem = "the target's capabilities are not the first of the trained env's, in order"
    missing = [name for name in trained.states if name not in target.states]
    obs: list[float] = []
    for name in missing:
        width, reset = trained.states[name]
        if reset is None:
            problem = problem or f"{trained.env}'s state {name!r} has no reset value to fix it at"
        obs += [float(reset or 0.0)] * width
    if not problem and target.obs_dim + len(obs) != trained.obs_dim:
        if target.obs_dim == trained.obs_dim:
            obs = []  # the same width: the declared state is not in the observation
        else:
            problem = (f"the observations differ by {trained.obs_dim - target.obs_dim}, which the state "
                       f"{trained.env} declares and {target.env} does not ({', '.join(missing) or 'none'}, "
                       f"{len(obs)} wide) does not account for")
    if problem:
        raise UserError(f"--on-env {target.env}: a policy trained on {trained.describe()} cannot act in "
                        f"{target.describe()}: {problem}")
    fixed = [f"capability {name} at {value:g}" for name, value in zip(trained.capabilities[n:], pool_max[n:])]
    fixed += [f"state {name} at {trained.states[name][1]:g}" for name in missing if obs]
    return Fill(tuple(obs), tuple(pool_max[n:]), "; ".join(fixed) or "the same layout")


def pool_max(env_name: str) -> tuple[float, ...]:
    from capcli import registry
    from capcli.specs import resolve

    pool = resolve(registry.get_env(env_name).pool)
    pool = pool() if callable(pool) else pool
    return tuple(float(v) for v in torch.as_tensor(pool, dtype=torch.float32).amax(0).tolist())


def check_compatible(trained_envs: list[str], target: str) -> dict[str, Fill]:
    """Each trained env's ``Fill`` on ``target`` (``UserError`` for the first that has none)."""
    there = layout(target)
    return {env: fill_for(layout(env), there, pool_max(env)) for env in trained_envs}


class FilledActor(nn.Module):
    """A trained actor that acts in another env: the fixed values appended to each robot's observation and
    capabilities before the actor sees them."""

    def __init__(self, actor: Any, fill: Fill) -> None:
        super().__init__()
        self.actor, self.fill = actor, fill

    def forward(self, obs: torch.Tensor, team: Any, adjacency: torch.Tensor | None = None) -> torch.Tensor:
        from capcli.envs.api import Team

        if self.fill.obs:
            extra = torch.tensor(self.fill.obs, dtype=obs.dtype, device=obs.device)
            obs = torch.cat([obs, extra.expand(*obs.shape[:-1], len(self.fill.obs))], dim=-1)
        if self.fill.capabilities:
            caps = team.capabilities
            extra = torch.tensor(self.fill.capabilities, dtype=caps.dtype, device=caps.device)
            team = Team(torch.cat([caps, extra.expand(*caps.shape[:-1], len(self.fill.capabilities))], dim=-1),
                        team.ids)
        return self.actor(obs, team, adjacency)
