"""Where the robots of a trained HMT policy go, for docs/hmt_reward.md's stuck seeds.

    python scripts/hmt_where_robots_go.py CHECKPOINT [CHECKPOINT ...]

Greedy, the 5 training teams x 40 episodes each (per_unit rules, env seed 7). For robots grouped
by their concrete share of capacity, prints the mean closest approach to the concrete depot and
the mean steps spent in the lumber depot, the concrete depot and the site per episode.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from capcli.envs import make_env, training_teams
from capcli.envs.hmt import CONCRETE_DEPOT, LUMBER_DEPOT, SITE, ZONE_RADIUS
from capcli.policies.acting import act, load_actor

EPISODES = 200
GROUPS = ((0.0, 0.35), (0.35, 0.65), (0.65, 1.01))


def main() -> None:
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    zones = torch.tensor([LUMBER_DEPOT, CONCRETE_DEPOT, SITE])
    for path in sys.argv[1:]:
        if not Path(path).is_file():
            raise SystemExit(f"no checkpoint at {path}; pass a run's checkpoints/final.pt")
        actor, _ = load_actor(path)
        teams = training_teams("hmt").select(torch.arange(EPISODES) % 5)
        env = make_env("hmt", EPISODES, 4, variant="per_unit", seed=7)
        obs = env.reset(teams)
        closest = torch.full((EPISODES, 4), float("inf"))
        in_zone = torch.zeros(EPISODES, 4, 3)
        for _ in range(env.max_steps):  # episodes that finish early restart; their later steps still count
            obs = env.step(act(actor, obs, env.team, env.adjacency)).obs
            distance = (env.positions.unsqueeze(2) - zones).norm(dim=-1)
            closest = torch.minimum(closest, distance[..., 1])
            in_zone += (distance < ZONE_RADIUS).float()
        concrete = teams.capabilities[..., 1]
        print(path)
        for low, high in GROUPS:
            m = (concrete >= low) & (concrete < high)
            lumber, conc, site = in_zone[m].mean(0).tolist()
            print(f"  concrete share [{low:.2f}, {min(high, 1.0):.2f}): {int(m.sum())} robots, closest to the concrete "
                  f"depot {closest[m].mean():.2f}, steps at lumber {lumber:.1f}, concrete {conc:.1f}, site {site:.1f}")


if __name__ == "__main__":
    main()
