"""HMT, heterogeneous material transport (the paper's MPE task), batched.

Robots carry lumber and concrete from two depots to a construction site until both quotas
are met. Capability c_i = (lumber capacity, concrete capacity), each in [0, 1].

Modelling choices (docs/architecture.md, "Decisions and departures"):
- MPE point mass: v <- 0.75 v + 0.5 u, p <- clip(p + 0.1 v, -1, 1) for both coordinates
  (the velocity is not zeroed at a wall).
- Start: every robot at site + (U(-0.2, 0.2), U(-0.2, 0.2)), at rest (the paper: "a random
  position in the construction site zone"); quotas are integers drawn per episode from
  [int(0.5 N), int(2 N)).
- An empty robot in a depot always loads its full capacity of that material (nothing if
  that capacity is 0); a loaded robot in the site delivers all it carries.
- Within one step, robots act in index order: drops are processed as a prefix sum over
  robots, so when two robots deliver together the lower index counts as first. Pickups and
  the time penalty look at the quotas after this step's deliveries.
- ``paper``: pickup +0.25 (a load of a material whose quota is unmet), dropoff +0.75 (a
  delivery while that quota is unmet),
  surplus -0.10 x the amount delivered beyond the quota, -0.005 per robot per step while a
  quota is unmet. A quota is met when delivered >= quota (up to 1e-5 float slack).
- ``reference`` (the authors' code): no dropoff reward; a quota counts as met only once
  delivered > quota + 0.01; -0.10 x the whole load of any drop that leaves delivered above
  quota + 0.01; +0.25 x (lumber quota + concrete quota) to the robot whose drop meets the
  last quota.
- ``per_unit`` (capcli's repair of the paper's text, see docs/hmt_reward.md): the paper's
  terms, but pickup and dropoff pay per unit of material that the quota needs, rather than per
  event: +0.25 x the part of a load that the quota still needs after what the team has
  delivered and what it already carries (robots in index order, as for drops), +0.75 x the
  part of a drop that the quota still needed. Each unit of a quota is then paid at most once
  for its pickup and once for its drop, so an episode's positive rewards are bounded by
  1.0 x the quotas, and surplus (picked or delivered) never pays: a team cannot earn more by
  delivering small loads, by over-picking, or by waiting for teammates to load before it
  finishes.
- Terminated when both quotas are met; truncated at step 100 otherwise.
- Metrics: ``*_remaining`` = (quota - delivered) / quota (negative = over-provision; the
  denominator is at least 1, as a team of one can draw a quota of 0), ``quota_met``, and
  ``surplus``, the amount delivered beyond the quotas so far this episode.
"""

from __future__ import annotations

import torch

from capcli.envs.base import BaseEnv, EnvState, RobotState

LUMBER_DEPOT = (0.5, 0.5)
CONCRETE_DEPOT = (-0.5, 0.5)
SITE = (0.0, -0.5)
ZONE_RADIUS = 0.2
START_SPREAD = 0.2
DAMPING = 0.25
DT = 0.1
FORCE = 5.0
PICKUP_REWARD = 0.25
DROPOFF_REWARD = 0.75
SURPLUS_PENALTY = 0.10
TIME_PENALTY = 0.005
REFERENCE_MARGIN = 0.01
PAPER_SLACK = 1e-5
COMPLETION_BONUS = 0.25


def quota_range(team_size: int) -> tuple[int, int]:
    """Quotas are integers in ``[low, high)``."""
    return int(0.5 * team_size), int(2 * team_size)


CARRIES = ("lumber capacity", "concrete capacity")
"""The capability names HMT reads: how much of each material a robot loads (a subclass's spec may add more)."""


class HMTEnv(BaseEnv):
    """Batched HMT; see the module docstring. Options ``safety`` and ``eval_penalty`` do not apply."""

    obs_dim = 16
    metric_names = ("lumber_remaining", "concrete_remaining", "quota_met", "surplus")
    final_metrics = ("lumber_remaining", "concrete_remaining", "quota_met", "surplus")
    reads = CARRIES
    load = RobotState(2, shown=True)
    """(B, N, 2): lumber and concrete carried (a robot carries one material at a time)."""
    quotas = EnvState(2)
    """(B, 2): this episode's lumber and concrete quotas."""
    delivered = EnvState(2)
    """(B, 2): lumber and concrete delivered so far this episode."""

    def make_world(self) -> None:
        self.zones = torch.tensor([LUMBER_DEPOT, CONCRETE_DEPOT, SITE], device=self.device)
        """(3, 2): lumber depot, concrete depot, construction site."""
        self._zone_x, self._zone_y = self.zones.T.contiguous()
        self._norm = 1.0 / (2 * self.team_size)

    def reset_state(self, mask: torch.Tensor) -> None:
        u = self.uniform(stream=1, count=2 * self.team_size).view(-1, self.team_size, 2)
        start = self.zones[2] + (2 * u - 1) * START_SPREAD
        low, high = quota_range(self.team_size)
        quotas = (low + (self.uniform(stream=2, count=2) * (high - low)).floor()).clamp_max(high - 1)
        self.pos = torch.where(mask[:, None, None], start, self.pos)
        self.quotas = torch.where(mask[:, None], quotas, self.quotas)

    def refresh(self) -> None:
        self.carry = self.capability(*CARRIES)
        """(B, N, 2): each robot's lumber and concrete capacity."""
        self._can_carry = self.carry > 0

    def met(self, amount: torch.Tensor, quotas: torch.Tensor) -> torch.Tensor:
        """Whether ``amount`` meets ``quotas`` under this variant's rule (same shapes, bool)."""
        if self.variant == "reference":
            return amount > quotas + REFERENCE_MARGIN
        return amount >= quotas - PAPER_SLACK

    def in_zones(self) -> torch.Tensor:
        """(B, N, 3) bool: each robot inside the lumber depot, the concrete depot, the site."""
        x, y = self.pos.unbind(-1)
        dx, dy = x.unsqueeze(-1) - self._zone_x, y.unsqueeze(-1) - self._zone_y
        return torch.addcmul(dx * dx, dy, dy) < ZONE_RADIUS**2

    def observation_parts(self) -> list[torch.Tensor]:
        pos, zones = self.pos, self.zones
        quota_state = torch.stack([self.quotas, self.delivered], -1).view(-1, 1, 4) * self._norm
        # pos, vel, pos - each zone, lumber quota and delivered, concrete quota and delivered (all / 2N), loads
        return [pos, self.vel, pos - zones[0], pos - zones[1], pos - zones[2],
                quota_state.expand(-1, self.team_size, -1), self.load]

    def dynamics(self, actions: torch.Tensor) -> None:
        force = self.action_directions(actions)
        self.vel = torch.add(self.vel * (1 - DAMPING), force, alpha=FORCE * DT)
        self.pos = torch.add(self.pos, self.vel, alpha=DT).clamp_(-1.0, 1.0)

    def reward(self) -> torch.Tensor:
        """Deliveries, then pickups, and the time penalty: the rules of the variant (module docstring)."""
        in_zone = self.in_zones()
        quotas, carry = self.quotas.unsqueeze(1), self.carry  # (B, 1, 2), (B, N, 2)

        # Deliveries, robots in index order: totals before and after each robot's own drop.
        # A robot carries one material, so team sums run over robots and materials at once.
        at_site = in_zone[..., 2:]
        drop = self.load * at_site
        after = self.delivered.unsqueeze(1) + drop.cumsum(1)
        before = after - drop
        if self.variant == "reference":
            over = after > quotas + REFERENCE_MARGIN
            reward = -SURPLUS_PENALTY * (drop * over).sum((-1, -2))
            over_l, over_c = over.unbind(-1)
            before_l, before_c = (before > quotas + REFERENCE_MARGIN).unbind(-1)
            finishing = (over_l & over_c & ~(before_l & before_c)).any(-1)
            reward = reward + (COMPLETION_BONUS * finishing) * self.quotas.sum(-1)
        else:
            surplus = (after - torch.maximum(before, quotas)).clamp_min_(0)
            surplus = surplus.masked_fill_(surplus <= PAPER_SLACK, 0.0).sum((-1, -2))
            if self.variant == "per_unit":
                useful = (torch.minimum(after, quotas) - before).clamp_min_(0).sum((-1, -2))
            else:
                useful = ((drop > 0) & ~self.met(before, quotas)).sum((-1, -2), dtype=surplus.dtype)
            reward = DROPOFF_REWARD * useful - SURPLUS_PENALTY * surplus
        self.delivered = after[:, -1]
        load = self.load.masked_fill(at_site, 0.0)

        # Pickups: an empty robot in a depot loads its full capacity of that material.
        met = self.met(self.delivered, self.quotas)  # (B, 2)
        load_l, load_c = load.unbind(-1)
        picking = in_zone[..., :2] & ((load_l + load_c) == 0).unsqueeze(-1) & self._can_carry
        if self.variant == "per_unit":
            # Pay only for what the quota still needs once the delivered and the in-transit
            # amounts are counted, robots in index order, so over-picking never pays.
            picked = picking * carry
            secured = (self.delivered + load.sum(1)).unsqueeze(1) + picked.cumsum(1)
            rewarded = (torch.minimum(secured, quotas) - (secured - picked)).clamp_min_(0).sum((-1, -2))
        else:
            rewarded = (picking & ~met.unsqueeze(1)).sum((-1, -2), dtype=reward.dtype)
        self.load = torch.where(picking, carry, load)
        reward = torch.add(reward, rewarded, alpha=PICKUP_REWARD)
        return torch.where(met.all(-1), reward, reward - TIME_PENALTY * self.team_size)

    def terminated(self) -> torch.Tensor:
        """Both quotas met."""
        return self.met(self.delivered, self.quotas).all(-1)

    def metrics(self) -> dict[str, torch.Tensor]:
        remaining = (self.quotas - self.delivered) / self.quotas.clamp_min(1.0)
        lumber_remaining, concrete_remaining = remaining.unbind(-1)
        return {
            "lumber_remaining": lumber_remaining,
            "concrete_remaining": concrete_remaining,
            "quota_met": self.terminated().to(lumber_remaining.dtype),
            "surplus": (self.delivered - self.quotas).clamp_min_(0).sum(-1),
        }
