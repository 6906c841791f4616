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

from capcli import study
from capcli.envs import _rng
from capcli.envs._base import BatchedEnv
from capcli.envs.api import StepResult

LUMBER_DEPOT = (0.5, 0.5)
CONCRETE_DEPOT = (-0.5, 0.5)
SITE = (0.0, -0.5)
ZONE_RADIUS = 0.2
START_SPREAD = 0.2
DAMPING = 0.25
DT = 0.1
FORCE = 5.0
MAX_STEPS = study.EPISODE_STEPS["hmt"]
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


class HMTEnv(BatchedEnv):
    """Batched HMT; see the module docstring. Options ``safety`` and ``eval_penalty`` do not apply."""

    name = "hmt"
    obs_dim = 16
    cap_dim = study.CAP_DIMS["hmt"]
    max_steps = MAX_STEPS
    metric_names = ("lumber_remaining", "concrete_remaining", "quota_met", "surplus")
    variants = ("paper", "reference", "per_unit")
    final_metrics = ("lumber_remaining", "concrete_remaining", "quota_met", "surplus")
    """Metrics whose value at an episode's last step is the episode's value (the others: per-step mean)."""
    cap_low, cap_high, cap_low_inclusive = 0.0, 1.0, True
    _state_keys = ("pos", "vel", "load", "quotas", "delivered")

    def __init__(self, num_envs: int, team_size: int, *, safety: bool = True, eval_penalty: bool = False, **kw) -> None:
        device = torch.device(kw.get("device", "cpu"))
        self._zones = torch.tensor([LUMBER_DEPOT, CONCRETE_DEPOT, SITE], device=device)
        self._zone_x, self._zone_y = self._zones.T.contiguous()
        self._obs_offset = torch.cat([torch.zeros(4), self._zones.flatten().cpu(), torch.zeros(6)]).to(device)
        self._pos = torch.zeros(num_envs, team_size, 2, device=device)
        self._vel = torch.zeros_like(self._pos)
        self._load = torch.zeros_like(self._pos)
        self._quotas = torch.zeros(num_envs, 2, device=device)
        self._delivered = torch.zeros(num_envs, 2, device=device)
        self._norm = 1.0 / (2 * team_size)
        super().__init__(num_envs, team_size, **kw)

    @property
    def loads(self) -> torch.Tensor:
        return self._load

    @property
    def quotas(self) -> torch.Tensor:
        return self._quotas

    @property
    def delivered(self) -> torch.Tensor:
        return self._delivered

    def _reset_state(self, mask: torch.Tensor) -> None:
        m3 = mask[:, None, None]
        u = _rng.uniform(self._keys(stream=1), 2 * self.team_size).view(-1, self.team_size, 2)
        start = self._zones[2] + (2 * u - 1) * START_SPREAD
        low, high = quota_range(self.team_size)
        quotas = (low + (_rng.uniform(self._keys(stream=2), 2) * (high - low)).floor()).clamp_max(high - 1)
        self._pos = torch.where(m3, start, self._pos)
        self._vel = torch.where(m3, 0.0, self._vel)
        self._load = torch.where(m3, 0.0, self._load)
        self._quotas = torch.where(mask[:, None], quotas, self._quotas)
        self._delivered = torch.where(mask[:, None], 0.0, self._delivered)

    def _refresh(self) -> None:
        self._can_carry = self._caps > 0

    def _met(self, amount: torch.Tensor, quotas: torch.Tensor) -> torch.Tensor:
        if self.variant == "reference":
            return amount > quotas + REFERENCE_MARGIN
        return amount >= quotas - PAPER_SLACK

    def observe(self) -> torch.Tensor:
        pos = self._pos
        quota_state = torch.stack([self._quotas, self._delivered], -1).view(-1, 1, 4) * self._norm
        quota_state = quota_state.expand(-1, self.team_size, -1)
        # Layout: pos, vel, pos - lumber depot, pos - concrete depot, pos - site,
        # lumber quota, lumber delivered, concrete quota, concrete delivered (all / 2N), loads.
        return torch.cat([pos, self._vel, pos, pos, pos, quota_state, self._load], dim=-1).sub_(self._obs_offset)

    def step(self, actions: torch.Tensor) -> StepResult:
        self.check_actions(actions)
        force = self._directions.index_select(0, actions.view(-1)).view_as(self._vel)
        self._vel = torch.add(self._vel * (1 - DAMPING), force, alpha=FORCE * DT)
        self._pos = torch.add(self._pos, self._vel, alpha=DT).clamp_(-1.0, 1.0)
        self._steps = self._steps + 1
        x, y = self._pos.unbind(-1)
        dx, dy = x.unsqueeze(-1) - self._zone_x, y.unsqueeze(-1) - self._zone_y
        in_zone = torch.addcmul(dx * dx, dy, dy) < ZONE_RADIUS**2  # (B, N, 3): lumber, concrete, site
        quotas = self._quotas.unsqueeze(1)  # (B, 1, 2)

        # Deliveries, robots in index order: totals before and after each robot's own drop.
        # A robot carries one material, so team sums run over robots and materials at once.
        at_site = in_zone[..., 2:]
        drop = self._load * at_site
        after = self._delivered.unsqueeze(1) + drop.cumsum(1)
        before = after - drop
        if self.variant == "reference":
            over = after > quotas + REFERENCE_MARGIN
            reward = -SURPLUS_PENALTY * (drop * over).sum((-1, -2))
            over_l, over_c = over.unbind(-1)
            before_l, before_c = (before > quotas + REFERENCE_MARGIN).unbind(-1)
            finishing = (over_l & over_c & ~(before_l & before_c)).any(-1)
            reward = reward + (COMPLETION_BONUS * finishing) * self._quotas.sum(-1)
        else:
            surplus = (after - torch.maximum(before, quotas)).clamp_min_(0)
            surplus = surplus.masked_fill_(surplus <= PAPER_SLACK, 0.0).sum((-1, -2))
            if self.variant == "per_unit":
                useful = (torch.minimum(after, quotas) - before).clamp_min_(0).sum((-1, -2))
            else:
                useful = ((drop > 0) & ~self._met(before, quotas)).sum((-1, -2), dtype=surplus.dtype)
            reward = DROPOFF_REWARD * useful - SURPLUS_PENALTY * surplus
        self._delivered = after[:, -1]
        load = self._load.masked_fill(at_site, 0.0)

        # Pickups: an empty robot in a depot loads its full capacity of that material.
        met = self._met(self._delivered, self._quotas)  # (B, 2)
        load_l, load_c = load.unbind(-1)
        picking = in_zone[..., :2] & ((load_l + load_c) == 0).unsqueeze(-1) & self._can_carry
        if self.variant == "per_unit":
            # Pay only for what the quota still needs once the delivered and the in-transit
            # amounts are counted, robots in index order, so over-picking never pays.
            picked = picking * self._caps
            secured = (self._delivered + load.sum(1)).unsqueeze(1) + picked.cumsum(1)
            rewarded = (torch.minimum(secured, quotas) - (secured - picked)).clamp_min_(0).sum((-1, -2))
        else:
            rewarded = (picking & ~met.unsqueeze(1)).sum((-1, -2), dtype=reward.dtype)
        self._load = torch.where(picking, self._caps, load)
        done = met.all(-1)
        reward = torch.add(reward, rewarded, alpha=PICKUP_REWARD)
        reward = torch.where(done, reward, reward - TIME_PENALTY * self.team_size)

        remaining = (self._quotas - self._delivered) / self._quotas.clamp_min(1.0)
        lumber_remaining, concrete_remaining = remaining.unbind(-1)
        metrics = {
            "lumber_remaining": lumber_remaining,
            "concrete_remaining": concrete_remaining,
            "quota_met": done.to(reward.dtype),
            "surplus": (self._delivered - self._quotas).clamp_min_(0).sum(-1),
        }
        truncated = (self._steps >= MAX_STEPS) & ~done
        return StepResult(self.observe(), reward, done, truncated, metrics)
