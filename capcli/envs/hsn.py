"""HSN, the heterogeneous sensor network (the paper's MARBLER / Robotarium task), batched.

Robots with sensing radius c_i spread out so that their sensing discs touch but overlap
little. Everything is batched over ``(envs, robots)``; no Python loop over envs or robots.

Modelling choices (docs/architecture.md, "Decisions and departures"; the reference code drives unicycles):
- Single integrator. An action sets a goal 0.2 m away (clipped to the goal area); during
  the decision step (29 sub-steps of 0.033 s) the robot drives straight at the goal at
  0.15 m/s and stops once within 0.02 m of it. Straight-line motion at constant speed has a
  closed form, so a step is computed without looping over sub-steps: the robot moves
  ``k * 0.00495`` m with ``k = clamp(ceil((dist - 0.02) / 0.00495), 0, 29)``, i.e. at most
  0.1436 m per step.
- Safety (stand-in for the Robotarium's barrier certificates, safety distance 0.17 m): a
  filter on each robot's straight-line displacement of the step. Robot i may close in on
  robot j (along the unit vector n_ij at the start of the step) by at most half of the slack
  ``(d_ij - 0.17) / 2``; j has the same budget towards i. A robot that breaks budgets first
  slides (its move becomes the mean of its projections onto the broken half-planes, as
  barrier certificates let robots slide past each other), the end point is clamped into the
  goal area (the Robotarium's certificates also hold the arena boundary), then the move is
  scaled back by the largest factor in [0, 1] that meets every budget. Each robot's path is
  a straight segment inside its half-planes, so the separation along n_ij stays >= 0.17 m at
  every instant of the step, not only at its end: pairs never come closer than 0.17 m
  minus float rounding (tests allow 1e-5 m). It is conservative: space a neighbour frees
  during a step is only used in the next step. Without safety, straight moves between
  points of the goal area stay in it, so boundary violations only occur for robots placed
  outside it.
- Collisions (centres < 0.135 m) and boundary violations (outside the arena) are counted on
  the positions after the step. With safety on collisions cannot occur; with safety off a
  pair that passes through each other within one step is not counted.
- Velocities are the mean velocity over the last decision step.
- Starts: distinct random nodes of a 0.3 m lattice inside the goal area (10 x 7 = 70 nodes,
  so teams of up to 70 robots).

Rewards (shared by the team): ``paper`` is the paper's pairwise reward. ``reference`` adds
``-min_i ||p_i||`` and, with option ``eval_penalty=True`` (meant for evaluation), -1 for every
step with a collision or boundary violation; ``eval_penalty`` has no effect in ``paper``.
"""

from __future__ import annotations

import torch

from capcli.envs import _pairs
from capcli.envs.base import BaseEnv

ARENA = (1.6, 1.0)
GOAL_AREA = (1.4, 0.9)
GOAL_STEP = 0.2
SUBSTEPS = 29
DT = 0.033
MAX_SPEED = 0.15
STOP_RADIUS = 0.02
SAFETY_DISTANCE = 0.17
COLLISION_DISTANCE = 0.135
LATTICE = 0.3
RADIUS_BOUNDS = (0.0, 1.0)
"""Sensing radii must lie in (0, 1] m (training robots use 0.2..0.6)."""

_SUBSTEP_TRAVEL = MAX_SPEED * DT
_STEP_TIME = SUBSTEPS * DT
_NEAR = SAFETY_DISTANCE + 2 * SUBSTEPS * _SUBSTEP_TRAVEL + 1e-3
"""Pairs farther apart than this cannot reach the safety distance within one step."""


def _lattice() -> torch.Tensor:
    xs = torch.arange(-1.35, 1.35 + 1e-6, LATTICE)
    ys = torch.arange(-0.9, 0.9 + 1e-6, LATTICE)
    return torch.cartesian_prod(xs, ys).to(torch.float32)


def _check_geometry(positions: torch.Tensor, radii: torch.Tensor) -> None:
    if positions.shape[-1] != 2 or positions.shape[:-1] != radii.shape:
        raise ValueError(
            f"positions must be (..., N, 2) and radii (..., N) with the same leading shape, "
            f"got {tuple(positions.shape)} and {tuple(radii.shape)}"
        )


def pairwise_reward(positions: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """The paper's team reward ``sum_{i<j} r_ij`` for positions ``(..., N, 2)``, radii ``(..., N)`` -> ``(...)``."""
    _check_geometry(positions, radii)
    return _pairs.reward(_pairs.pair_distances(positions), _pairs.pair_radii(radii))


def overlap_area(positions: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """Sum over pairs i<j of the lens area of the two sensing discs -> ``(...)``."""
    _check_geometry(positions, radii)
    return _pairs.overlap(_pairs.pair_distances(positions), _pairs.pair_radii(radii))


def connected(positions: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """Whether the sensing-overlap graph (edge where D_ij < 0) has one component -> bool ``(...)``."""
    _check_geometry(positions, radii)
    n = radii.shape[-1]
    return _pairs.connected(_pairs.pair_distances(positions), _pairs.pair_radii(radii), n)


def safe_displacement(
    positions: torch.Tensor, displacement: torch.Tensor, half_extent: torch.Tensor | None = None
) -> torch.Tensor:
    """The safety filter of the module docstring: displacements ``(B, N, 2)`` that keep pairs >= 0.17 m.

    ``half_extent`` (2,): also keep robots inside the box ``|x| <= hx, |y| <= hy`` (default: goal area).
    """
    if half_extent is None:
        half_extent = torch.tensor(GOAL_AREA, device=positions.device)
    return _pairs.safe_displacement(positions, displacement, half_extent, SAFETY_DISTANCE)


class HSNEnv(BaseEnv):
    """Batched HSN; see the module docstring for the model. Capability: sensing radius (1-D)."""

    obs_dim = 2
    metric_names = ("overlap", "connected", "collisions", "boundary_violations", "violations")
    reads = ("sensing radius",)
    cap_low, cap_high, cap_low_inclusive = RADIUS_BOUNDS[0], RADIUS_BOUNDS[1], False

    def make_world(self) -> None:
        lattice = _lattice()
        if self.team_size > lattice.shape[0]:
            raise ValueError(f"hsn: team_size must be <= {lattice.shape[0]} (start lattice nodes), "
                             f"got {self.team_size}")
        self._lattice = lattice.to(self.device)
        self._goal_high = torch.tensor(GOAL_AREA, device=self.device)
        self._goal_low = -self._goal_high
        self._arena = torch.tensor(ARENA, device=self.device)

    def reset_state(self, mask: torch.Tensor) -> None:
        u = self.uniform(stream=1, count=self._lattice.shape[0])
        nodes = u.argsort(dim=1, stable=True)[:, : self.team_size]
        self.pos = torch.where(mask[:, None, None], self._lattice[nodes], self.pos)

    def refresh(self) -> None:
        # Team constants per pair, and the pair distances the next step's safety check reads.
        self._pair_radii = _pairs.pair_radii(self.capability("sensing radius")[..., 0])
        self.pair_distances = _pairs.pair_distances(self.pos)
        """(B, N, N): distances between robots, as of the last step or reset."""

    def observation_parts(self) -> list[torch.Tensor]:
        return [self.pos]

    def move(self, actions: torch.Tensor) -> torch.Tensor:
        """actions (B, N) long -> (B, N, 2): the step's straight-line displacement, before safety (closed form of
        the 29 sub-steps)."""
        pos = self.pos
        step = self.action_directions(actions)
        goal = torch.minimum(torch.maximum(torch.add(pos, step, alpha=GOAL_STEP), self._goal_low), self._goal_high)
        delta = goal - pos
        dist = _pairs.norm2(delta).unsqueeze(-1)
        substeps = ((dist - STOP_RADIUS) * (1 / _SUBSTEP_TRAVEL)).ceil_().clamp_(0, SUBSTEPS)
        return delta * (substeps * _SUBSTEP_TRAVEL / dist.clamp_min(1e-12))

    def _safe(self, move: torch.Tensor) -> torch.Tensor:
        """Apply the safety filter to envs where some pair could get closer than 0.17 m.

        Elsewhere no budget can bind and straight moves stay in the goal area, so the filter
        would change nothing (up to float rounding); whether an env is filtered depends only
        on its own state, so results stay independent of the batch.
        """
        near = (self.pair_distances < _NEAR).any(-1)
        index = near.nonzero().squeeze(1)
        if index.numel() == self.num_envs:
            return _pairs.safe_displacement(self.pos, move, self._goal_high, SAFETY_DISTANCE)
        if index.numel() == 0:
            return move
        sub = _pairs.safe_displacement(self.pos[index], move[index], self._goal_high, SAFETY_DISTANCE)
        return move.index_copy(0, index, sub)

    def dynamics(self, actions: torch.Tensor) -> None:
        move = self.move(actions)
        if self.safety:
            move = self._safe(move)
        self.pos = self.pos + move
        self.vel = move * (1 / _STEP_TIME)
        self.pair_distances = _pairs.pair_distances(self.pos)

    def _violations(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        collisions = (self.pair_distances < COLLISION_DISTANCE).sum(-1, dtype=torch.float32)
        outside = (self.pos.abs() > self._arena).any(-1).sum(-1, dtype=torch.float32)
        return collisions, outside, (collisions + outside).clamp_max_(1.0)

    def reward(self) -> torch.Tensor:
        reward = _pairs.reward(self.pair_distances, self._pair_radii)
        if self.variant == "reference":
            reward = reward - _pairs.norm2(self.pos).amin(-1)
            if self.eval_penalty:
                reward = reward - self._violations()[2]
        return reward

    def metrics(self) -> dict[str, torch.Tensor]:
        d, pr = self.pair_distances, self._pair_radii
        collisions, outside, violations = self._violations()
        return {
            "overlap": _pairs.overlap(d, pr),
            "connected": _pairs.connected(d, pr, self.team_size).to(torch.float32),
            "collisions": collisions,
            "boundary_violations": outside,
            "violations": violations,
        }
