"""HSN: rewards and metrics by hand, motion, safety, starts."""

import math

import pytest
import torch

from capcli.envs import Team, make_env
from capcli.envs.hsn import (
    COLLISION_DISTANCE,
    SAFETY_DISTANCE,
    connected,
    overlap_area,
    pairwise_reward,
    safe_displacement,
)

SAFETY_TOL = 1e-5  # float rounding only; the filter is exact for straight-line steps


def _team(radii, num_envs=1):
    caps = torch.tensor(radii, dtype=torch.float32).view(1, -1, 1).expand(num_envs, -1, -1).clone()
    return Team(caps, torch.full(caps.shape[:2], -1, dtype=torch.long))


def _place(env, positions):
    state = env.state_dict()
    state["pos"] = torch.as_tensor(positions, dtype=torch.float32).expand_as(state["pos"]).clone()
    env.load_state_dict(state)


def test_pairwise_reward_two_robots_by_hand():
    radii = torch.tensor([0.3, 0.2])
    # d = 0.4, D = 0.4 - 0.5 = -0.1 -> -0.9 * 0.1 + 0.05 = -0.04
    assert pairwise_reward(torch.tensor([[0.0, 0.0], [0.4, 0.0]]), radii).item() == pytest.approx(-0.04, abs=1e-6)
    # d = 1.0, D = 0.5 -> -1.1 * 0.5 - 0.05 = -0.60
    assert pairwise_reward(torch.tensor([[0.0, 0.0], [0.6, 0.8]]), radii).item() == pytest.approx(-0.60, abs=1e-6)


def test_pairwise_reward_three_robots_by_hand():
    pos = torch.tensor([[0.0, 0.0], [0.4, 0.0], [1.0, 0.0]])
    radii = torch.tensor([0.3, 0.2, 0.3])
    # (0,1): D=-0.1 -> -0.04; (0,2): D=0.4 -> -0.49; (1,2): D=0.1 -> -0.16
    assert pairwise_reward(pos, radii).item() == pytest.approx(-0.69, abs=1e-6)
    # batched leading dims give the same per-item answer
    batch = pairwise_reward(pos.expand(2, 3, 3, 2), radii.expand(2, 3, 3))
    assert batch.shape == (2, 3) and torch.allclose(batch, torch.full((2, 3), -0.69), atol=1e-6)


def test_lens_area_closed_forms():
    r, d = 0.3, 0.3
    closed = 2 * r * r * math.acos(d / (2 * r)) - d / 2 * math.sqrt(4 * r * r - d * d)
    equal = overlap_area(torch.tensor([[0.0, 0.0], [d, 0.0]]), torch.tensor([r, r]))
    assert equal.item() == pytest.approx(closed, rel=1e-5)
    inside = overlap_area(torch.tensor([[0.0, 0.0], [0.05, 0.0]]), torch.tensor([0.5, 0.2]))
    assert inside.item() == pytest.approx(math.pi * 0.04, rel=1e-6)
    apart = overlap_area(torch.tensor([[0.0, 0.0], [0.71, 0.0]]), torch.tensor([0.5, 0.2]))
    assert apart.item() == 0.0


def test_lens_area_monte_carlo():
    g = torch.Generator().manual_seed(0)
    r1, r2, d = 0.45, 0.25, 0.5
    pts = torch.rand(400_000, 2, generator=g) * torch.tensor([1.4, 0.9]) - torch.tensor([0.45, 0.45])
    box = 1.4 * 0.9
    hit = ((pts.norm(dim=1) < r1) & ((pts - torch.tensor([d, 0.0])).norm(dim=1) < r2)).float()
    estimate, stderr = hit.mean().item() * box, hit.std().item() * box / math.sqrt(len(hit))
    area = overlap_area(torch.tensor([[0.0, 0.0], [d, 0.0]]), torch.tensor([r1, r2])).item()
    assert abs(area - estimate) < 4 * stderr
    # three robots: the sum over pairs
    pos = torch.tensor([[0.0, 0.0], [d, 0.0], [5.0, 5.0]])
    assert overlap_area(pos, torch.tensor([r1, r2, 0.3])).item() == pytest.approx(area, rel=1e-6)


def test_connected_hand_layouts():
    radii = torch.tensor([0.2, 0.2, 0.2])
    chain = torch.tensor([[0.0, 0.0], [0.35, 0.0], [0.7, 0.0]])  # 0-1, 1-2 overlap, 0-2 do not
    assert connected(chain, radii).item()
    split = torch.tensor([[0.0, 0.0], [0.35, 0.0], [1.0, 0.0]])
    assert not connected(split, radii).item()
    touching = torch.tensor([[0.0, 0.0], [0.4, 0.0], [0.8, 0.0]])  # D = 0 exactly is no edge
    assert not connected(touching, radii).item()
    # two overlapping pairs far apart: every robot has a neighbour, still two components
    pairs = torch.tensor([[0.0, 0.0], [0.3, 0.0], [2.0, 0.0], [2.3, 0.0]])
    assert not connected(pairs, torch.full((4,), 0.2)).item()


@pytest.mark.parametrize("n", [2, 3, 4, 5, 9, 10, 15])
def test_connected_long_paths(n):
    # a path whose hops visit the robots in a scrambled index order needs all n - 1 hops
    order = torch.randperm(n, generator=torch.Generator().manual_seed(n))
    pos = torch.zeros(n, 2)
    pos[order, 0] = torch.arange(n, dtype=torch.float32) * 0.35
    radii = torch.full((n,), 0.2)
    assert connected(pos, radii).item()
    pos[order[n // 2 :], 0] += 0.2  # cut the path in the middle
    assert not connected(pos, radii).item()


def test_step_moves_at_most_0_14_and_goal_is_clipped():
    env = make_env("hsn", 1, 2, safety=False)
    _place(env, [[[0.0, 0.0], [1.35, 0.0]]])
    env.step(torch.tensor([[2, 2]]))
    # robot 0: 29 sub-steps x 0.15 m/s x 0.033 s; robot 1: goal clipped to x=1.4, stops within 0.02
    assert env.positions[0, 0, 0].item() == pytest.approx(29 * 0.15 * 0.033, abs=1e-6)
    assert 1.38 <= env.positions[0, 1, 0].item() <= 1.4
    assert env.velocities[0, 0, 0].item() == pytest.approx(0.15, abs=1e-6)
    env.step(torch.tensor([[0, 0]]))
    assert env.velocities.abs().max().item() == 0.0


def test_random_rollout_invariants_with_safety():
    env = make_env("hsn", 64, 6, seed=3)
    starts = env.positions
    d0 = torch.cdist(starts, starts) + torch.eye(6) * 10
    assert d0.min().item() >= 0.3 - 1e-5
    assert (starts.abs() <= torch.tensor([1.4, 0.9]) + 1e-6).all()
    g = torch.Generator().manual_seed(0)
    for _ in range(env.max_steps):
        before = env.positions.clone()
        result = env.step(torch.randint(0, 5, (64, 6), generator=g))
        moved = (env.positions - before).norm(dim=-1)
        assert moved.max().item() <= 29 * 0.15 * 0.033 + 1e-6
        d = torch.cdist(env.positions, env.positions) + torch.eye(6) * 10
        assert d.min().item() >= SAFETY_DISTANCE - SAFETY_TOL
        assert (env.positions.abs() <= torch.tensor([1.4, 0.9]) + 1e-6).all()  # inside the goal area
        assert result.metrics["violations"].sum().item() == 0


def test_head_on_pair_stops_at_safety_distance_and_collides_without_it():
    for safety in (True, False):
        env = make_env("hsn", 1, 2, safety=safety)
        _place(env, [[[-0.15, 0.0], [0.15, 0.0]]])
        result = None
        for _ in range(3):
            result = env.step(torch.tensor([[2, 1]]))
        gap = (env.positions[0, 0] - env.positions[0, 1]).norm().item()
        if safety:
            assert gap == pytest.approx(SAFETY_DISTANCE, abs=SAFETY_TOL)
            assert result.metrics["collisions"].item() == 0
        else:
            assert gap > 0.3  # they passed through each other
    # without safety, stopping on top of each other counts a collision and a violation
    env = make_env("hsn", 1, 2, safety=False)
    _place(env, [[[-0.0718, 0.0], [0.0718, 0.0]]])
    result = env.step(torch.tensor([[2, 0]]))
    assert (env.positions[0, 0] - env.positions[0, 1]).norm().item() < COLLISION_DISTANCE
    assert result.metrics["collisions"].item() == 1 and result.metrics["violations"].item() == 1


def test_safety_filter_slides_past_a_neighbour():
    pos = torch.tensor([[[0.0, 0.0], [0.2, 0.02]]])
    want = torch.tensor([[[0.1436, 0.0], [0.0, 0.0]]])
    out = safe_displacement(pos, want)
    gap = (pos[0, 1] - (pos[0, 0] + out[0, 0])).norm().item()
    assert gap >= SAFETY_DISTANCE - SAFETY_TOL
    assert out[0, 0].norm().item() <= want[0, 0].norm().item() + 1e-7
    assert out[0, 0, 1].item() < 0  # slid sideways, away from the neighbour


def test_env_reward_matches_pure_function_and_reference_adds_centre_term():
    team = _team([0.3, 0.2, 0.5], num_envs=4)
    paper = make_env("hsn", 4, 3, seed=5)
    ref = make_env("hsn", 4, 3, seed=5, variant="reference")
    ref_eval = make_env("hsn", 4, 3, seed=5, variant="reference", eval_penalty=True, safety=False)
    for env in (paper, ref, ref_eval):
        env.reset(team)
    a = torch.tensor([[2, 1, 4]]).expand(4, 3).contiguous()
    rp, rr = paper.step(a), ref.step(a)
    expect = pairwise_reward(paper.positions, team.capabilities[..., 0])
    assert torch.allclose(rp.reward, expect, atol=1e-6)
    assert torch.allclose(rr.reward, expect - paper.positions.norm(dim=-1).amin(-1), atol=1e-6)
    assert torch.allclose(rp.metrics["overlap"], overlap_area(paper.positions, team.capabilities[..., 0]))
    # eval penalty: -1 on a violating step (a robot placed far outside drives back in, still outside)
    _place(ref_eval, [[[1.8, 0.0], [0.0, 0.5], [0.0, -0.5]]])
    r = ref_eval.step(torch.zeros(4, 3, dtype=torch.long))
    base = pairwise_reward(ref_eval.positions, team.capabilities[..., 0]) - ref_eval.positions.norm(dim=-1).amin(-1)
    assert r.metrics["boundary_violations"][0].item() == 1
    assert torch.allclose(r.reward, base - 1.0, atol=1e-6)


def test_truncation_at_81_and_no_termination():
    env = make_env("hsn", 3, 4)
    for t in range(1, 82):
        result = env.step(torch.zeros(3, 4, dtype=torch.long))
        assert not result.terminated.any()
        assert result.truncated.all().item() == (t == 81)
    assert env.step_count.tolist() == [81, 81, 81]


def _bfs_connected(pos, radii):
    n = len(radii)
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in range(n):
            if j not in seen and (pos[i] - pos[j]).norm() < radii[i] + radii[j]:
                seen.add(j)
                todo.append(j)
    return len(seen) == n


@pytest.mark.parametrize("n", [3, 5, 6, 7, 8])
def test_connected_matches_breadth_first_search(n):
    # n <= 6 uses a lookup table of edge patterns, larger teams repeated squaring
    g = torch.Generator().manual_seed(n)
    pos = torch.rand(300, n, 2, generator=g) * 2.0
    radii = 0.2 + 0.4 * torch.rand(300, n, generator=g)
    got = connected(pos, radii)
    want = torch.tensor([_bfs_connected(p, r) for p, r in zip(pos, radii)])
    assert torch.equal(got, want)
    assert 0 < want.sum() < 300  # both answers occur


def test_safety_filter_on_crowded_random_layouts():
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(4000, 6, 2, generator=g) * 0.8 - 0.4
    d = torch.cdist(pos, pos) + torch.eye(6) * 10
    pos = pos[d.amin((1, 2)) >= SAFETY_DISTANCE]  # valid starts only
    assert len(pos) > 100
    pos[:, 0] += torch.tensor([1.0, 0.5])  # some robots start near the goal-area edge
    move = torch.randn(pos.shape, generator=g)
    move = move / move.norm(dim=-1, keepdim=True) * 0.1436
    out = safe_displacement(pos, move)
    assert (out.norm(dim=-1) <= 0.1436 + 1e-6).all()
    for t in (0.25, 0.5, 0.75, 1.0):  # the guarantee holds along the whole straight path
        mid = pos + t * out
        dm = torch.cdist(mid, mid) + torch.eye(6) * 10
        assert dm.min().item() >= SAFETY_DISTANCE - SAFETY_TOL
    assert ((pos + out).abs() <= torch.tensor([1.4, 0.9]) + 1e-6).all()
    assert (out.norm(dim=-1) > 0.05).float().mean() > 0.3  # the filter does not just freeze everyone


@pytest.mark.parametrize("name", ["hsn", "hmt"])
def test_single_robot_team(name):
    env = make_env(name, 2, 1)
    result = env.step(torch.tensor([[2], [3]]))
    assert result.obs.shape == (2, 1, env.obs_dim) and torch.isfinite(result.reward).all()
    if name == "hsn":
        assert result.reward.tolist() == [0.0, 0.0] and result.metrics["connected"].tolist() == [1.0, 1.0]
