"""HMT: MPE motion, the scripted reward sequence in both variants, quotas, flags."""

import pytest
import torch

from capcli.envs import Team, make_env
from capcli.envs.hmt import CONCRETE_DEPOT, LUMBER_DEPOT, SITE

STOP = torch.zeros(1, 2, dtype=torch.long)


def _scripted_env(variant):
    """Robot 0 carries lumber only (1.0), robot 1 concrete only (0.5); quotas lumber 1, concrete 1."""
    env = make_env("hmt", 1, 2, variant=variant)
    env.reset(Team(torch.tensor([[[1.0, 0.0], [0.0, 0.5]]]), torch.tensor([[0, 1]])))
    state = env.state_dict()
    state["quotas"] = torch.tensor([[1.0, 1.0]])
    env.load_state_dict(state)
    return env


def _teleport(env, p0, p1):
    state = env.state_dict()
    state["pos"] = torch.tensor([[p0, p1]], dtype=torch.float32)
    state["vel"] = torch.zeros(1, 2, 2)
    env.load_state_dict(state)
    return env.step(STOP)  # at rest with "stop": the robots stay where they were put


def test_mpe_step_sizes_from_rest():
    env = make_env("hmt", 1, 1)
    steps = []
    for _ in range(4):
        before = env.positions[0, 0, 0].item()
        env.step(torch.tensor([[2]]))
        steps.append(env.positions[0, 0, 0].item() - before)
    assert steps == pytest.approx([0.05, 0.0875, 0.115625, 0.13671875], abs=1e-6)
    assert env.velocities[0, 0, 1].item() == 0.0


def test_positions_clipped_to_world():
    env = make_env("hmt", 1, 1)
    for _ in range(30):
        env.step(torch.tensor([[4]]))
    assert env.positions[0, 0, 1].item() == 1.0


def test_scripted_episode_paper():
    env = _scripted_env("paper")
    rewards, flags = [], []
    for p0, p1 in [(LUMBER_DEPOT, CONCRETE_DEPOT), (SITE, SITE), (LUMBER_DEPOT, CONCRETE_DEPOT), (SITE, SITE)]:
        r = _teleport(env, p0, p1)
        rewards.append(r.reward.item())
        flags.append(r.terminated.item())
    # 1: two pickups (+0.25 each), time -0.005 x 2
    # 2: two useful drops (+0.75 each), concrete still short -> time penalty
    # 3: robot 1 picks concrete (+0.25); robot 0 loads lumber but that quota is met (no reward)
    # 4: robot 0 overshoots lumber by 1.0 (-0.10), robot 1 fills concrete (+0.75); done, no time penalty
    assert rewards == pytest.approx([0.49, 1.49, 0.24, 0.65], abs=1e-6)
    assert flags == [False, False, False, True]
    last = env.step(STOP)
    assert env.delivered.tolist() == [[2.0, 1.0]]
    assert last.metrics["lumber_remaining"].item() == pytest.approx(-1.0)
    assert last.metrics["concrete_remaining"].item() == pytest.approx(0.0)
    assert last.metrics["quota_met"].item() == 1.0 and last.metrics["surplus"].item() == pytest.approx(1.0)
    assert last.reward.item() == 0.0  # nothing happens once done: no time penalty


def test_scripted_episode_reference():
    env = _scripted_env("reference")
    rewards, flags = [], []
    script = [(LUMBER_DEPOT, CONCRETE_DEPOT), (SITE, SITE), (LUMBER_DEPOT, CONCRETE_DEPOT), (SITE, SITE),
              ((0.0, 0.0), CONCRETE_DEPOT), ((0.0, 0.0), SITE)]
    for p0, p1 in script:
        r = _teleport(env, p0, p1)
        rewards.append(r.reward.item())
        flags.append(r.terminated.item())
    # 1: pickups +0.5, time -0.01; 2: no dropoff reward in the code, exact fills are not "met"
    # 3: both pick up (lumber 1.0 delivered of quota 1 is not yet met): +0.5 - 0.01
    # 4: robot 0's lumber drop overshoots: -0.10 x its whole load 1.0; concrete at 1.0, not met
    # 5: robot 1 picks concrete again; 6: its drop overshoots (-0.10 x 0.5) and finishes:
    #    +0.25 x (1 + 1), no time penalty
    assert rewards == pytest.approx([0.49, -0.01, 0.49, -0.11, 0.24, 0.45], abs=1e-6)
    assert flags == [False] * 5 + [True]


def test_simultaneous_drops_count_in_robot_order():
    env = make_env("hmt", 1, 2)
    env.reset(Team(torch.tensor([[[1.0, 0.0], [1.0, 0.0]]]), torch.tensor([[0, 0]])))
    state = env.state_dict()
    state["quotas"] = torch.tensor([[1.0, 2.0]])
    state["load"] = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    env.load_state_dict(state)
    r = _teleport(env, SITE, SITE)
    # robot 0 fills lumber (+0.75), robot 1 delivers 1.0 surplus (-0.10); concrete unmet: -0.01
    assert r.reward.item() == pytest.approx(0.64, abs=1e-6)
    assert env.loads.abs().sum().item() == 0.0


def test_zero_capacity_loads_nothing():
    env = make_env("hmt", 1, 2)
    env.reset(Team(torch.tensor([[[0.0, 1.0], [0.0, 1.0]]]), torch.tensor([[0, 0]])))
    r = _teleport(env, LUMBER_DEPOT, LUMBER_DEPOT)
    assert env.loads.abs().sum().item() == 0.0
    assert r.reward.item() == pytest.approx(-0.01)


@pytest.mark.parametrize("n", [1, 3, 4, 10])
def test_quotas_range(n):
    env = make_env("hmt", 2048, n, seed=n)
    low, high = int(0.5 * n), int(2 * n)
    q = env.quotas
    assert q.min().item() == low and q.max().item() == high - 1
    assert torch.equal(q, q.round())
    assert set(q.flatten().long().tolist()) == set(range(low, high))


def test_truncation_at_100_and_start_state():
    env = make_env("hmt", 4, 3, seed=1)
    assert (env.positions - torch.tensor(SITE)).abs().max().item() <= 0.2
    assert env.velocities.abs().max().item() == 0.0 and env.loads.abs().max().item() == 0.0
    obs = env.observe()
    assert obs.shape == (4, 3, 16)
    assert torch.allclose(obs[..., 0:2], env.positions)
    assert torch.allclose(obs[..., 8:10], env.positions - torch.tensor(SITE))
    assert torch.allclose(obs[..., 10], env.quotas[:, None, 0].expand(4, 3) / 6)
    for t in range(1, 101):
        r = env.step(torch.zeros(4, 3, dtype=torch.long))
        assert not r.terminated.any()
        assert r.truncated.all().item() == (t == 100)


def test_random_rollout_stays_in_world():
    env = make_env("hmt", 32, 4, seed=2)
    g = torch.Generator().manual_seed(1)
    for _ in range(100):
        r = env.step(torch.randint(0, 5, (32, 4), generator=g))
        assert env.positions.abs().max().item() <= 1.0
        assert r.obs.shape == (32, 4, 16) and torch.isfinite(r.obs).all()
        # a robot carries at most one material, never more than its capacity
        assert ((env.loads > 0).sum(-1) <= 1).all() and (env.loads <= env.team.capabilities).all()
