"""``hsn_speed``: HSN whose robots also differ in speed, a capability type the paper never had.

Capability = (sensing radius, speed factor); a robot drives at ``speed x 0.15 m/s`` (HSN's top speed), so a
step moves it at most ``speed`` x HSN's 0.1436 m, and its own speed factor enters its observation (x, y, speed).
Everything else (reward, safety filter, metrics, summary, geometry) is HSN's.
"""

from __future__ import annotations

import torch

from capcli.envs import hsn
from capcli.envs.teams import HSN_POOL

SPEEDS = torch.tensor([1.0, 0.6, 0.8, 0.5] * 5)
"""Pool robot k's speed factor: every training team of 4 has a fast, a slow and two in between."""


def pool() -> torch.Tensor:
    """The 20 pool robots ``(20, 2)``: HSN's radii, and a speed each."""
    return torch.cat([HSN_POOL, SPEEDS.unsqueeze(-1)], dim=-1)


def new_robots(u: torch.Tensor) -> torch.Tensor:
    """Robots never seen in training from one uniform each: radius U(0.2, 0.6) and a speed in [0.5, 1) drawn from
    the uniform's digits further down (independent of the radius for practical purposes)."""
    return torch.stack([0.2 + 0.4 * u, 0.5 + 0.5 * torch.frac(u * 997.0)], dim=-1)


class HSNSpeedEnv(hsn.HSNEnv):
    """HSN whose robots also have a speed factor (its spec's capability "speed")."""

    obs_dim = 3
    reads = ("sensing radius", "speed")

    def observation_parts(self) -> list[torch.Tensor]:
        return [*super().observation_parts(), self.capability("speed")]

    def move(self, actions: torch.Tensor) -> torch.Tensor:
        return super().move(actions) * self.capability("speed")
