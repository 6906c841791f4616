"""``hmt_battery``: HMT whose robots also have a battery, a third capability that limits how far a robot drives
before it must go back to the construction site to recharge.

Written against capcli's public env API only (``capcli.envs.BaseEnv`` through ``HMTEnv``, docs/extending.md):
the capability is read by its name, the charge is declared once (``RobotState``), and the hooks it overrides
call HMT's own. Capability = (lumber capacity, concrete capacity, battery); a full charge lasts
``battery x RANGE`` metres, a robot with an empty charge can only stop (it coasts to rest), and any robot inside
the site is recharged to full at the end of its move. Its charge enters its observation.
"""

from __future__ import annotations

import torch

from capcli.envs import RobotState
from capcli.envs.hmt import HMTEnv
from capcli.envs.teams import HMT_POOL

RANGE = 3.0
"""Metres a full charge lasts for a battery of 1.0 (a site -> depot -> site round trip is about 1.5 m to 2.3 m)."""
BATTERIES = torch.tensor([1.0, 0.5, 0.75, 0.35] * 5)
"""Pool robot k's battery: every training team of 4 has a long-range, a short-range and two in between."""


def pool() -> torch.Tensor:
    """The 20 pool robots ``(20, 3)``: HMT's lumber and concrete capacities, and a battery each."""
    return torch.cat([HMT_POOL, BATTERIES.unsqueeze(-1)], dim=-1)


def new_robots(u: torch.Tensor) -> torch.Tensor:
    """Robots never seen in training: HMT's (lumber ~ U(0, 1), concrete = 1 - lumber), and a battery in [0.35, 1)
    from the uniform's digits further down."""
    return torch.stack([u, 1.0 - u, 0.35 + 0.65 * torch.frac(u * 997.0)], dim=-1)


class BatteryHMTEnv(HMTEnv):
    """HMT with a battery per robot (module docstring)."""

    obs_dim = HMTEnv.obs_dim + 1
    reads = (*HMTEnv.reads, "battery")
    metric_names = (*HMTEnv.metric_names, "stranded")
    charge = RobotState(1, reset=1.0, shown=True)
    """(B, N, 1): what is left of each robot's charge, 1 = full; checkpointed, reset to full, in episode files."""

    def dynamics(self, actions: torch.Tensor) -> None:
        empty = self.charge[..., 0] <= 0
        start = self.positions.clone()
        super().dynamics(actions.masked_fill(empty, 0))  # an empty robot can only stop
        moved = torch.linalg.vector_norm(self.positions - start, dim=-1, keepdim=True)
        reach = (RANGE * self.capability("battery")).clamp_min(1e-6)
        left = (self.charge - moved / reach).clamp_min(0.0)
        self.charge = torch.where(self.in_zones()[..., 2:], 1.0, left)

    def observation_parts(self) -> list[torch.Tensor]:
        return [*super().observation_parts(), self.charge]

    def metrics(self) -> dict[str, torch.Tensor]:
        """HMT's metrics, and ``stranded``: the fraction of the team whose charge is empty."""
        return {**super().metrics(), "stranded": (self.charge[..., 0] <= 0).float().mean(-1)}
