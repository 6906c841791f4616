"""What both envs promise: the contract, batch consistency, masked resets, checkpoints, bad input."""

import pytest
import torch

from capcli.envs import ENV_NAMES, Team, make_env
from capcli.envs.teams import sample_split

ENVS = list(ENV_NAMES)


def _actions(num_envs, n, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randint(0, 5, (num_envs, n), generator=g) for _ in range(steps)]


def _rollout(env, actions):
    out = []
    for a in actions:
        r = env.step(a)
        out.append((r.obs, r.reward, r.terminated, r.truncated, torch.stack(list(r.metrics.values()), -1)))
    return out


@pytest.mark.parametrize("name", ENVS)
def test_contract_attributes(name):
    env = make_env(name, 3, 4)
    assert env.name == name and env.num_envs == 3 and env.team_size == 4
    assert (env.obs_dim, env.cap_dim) == {"hsn": (2, 1), "hmt": (16, 2)}[name]
    assert env.max_steps == {"hsn": 81, "hmt": 100}[name]
    assert env.observe().shape == (3, 4, env.obs_dim)
    assert env.positions.shape == env.velocities.shape == (3, 4, 2)
    assert env.loads.shape == (3, 4, {"hsn": 0, "hmt": 2}[name])
    assert env.team.capabilities.shape == (3, 4, env.cap_dim) and env.step_count.tolist() == [0, 0, 0]
    adj = env.adjacency
    assert adj.dtype == torch.bool and adj.shape == (3, 4, 4)
    assert adj.sum().item() == 3 * 12 and not adj.diagonal(dim1=1, dim2=2).any()
    r = env.step(torch.zeros(3, 4, dtype=torch.long))
    assert set(r.metrics) == set(env.metric_names)
    assert all(v.shape == (3,) and v.is_floating_point() for v in r.metrics.values())
    assert r.reward.shape == r.terminated.shape == r.truncated.shape == (3,)
    assert r.terminated.dtype == r.truncated.dtype == torch.bool
    assert torch.equal(r.obs, env.observe())


def test_comm_radius_adjacency():
    env = make_env("hsn", 1, 3, comm_radius=0.5)
    state = env.state_dict()
    state["pos"] = torch.tensor([[[0.0, 0.0], [0.4, 0.0], [0.85, 0.0]]])
    env.load_state_dict(state)
    assert env.adjacency[0].tolist() == [[False, True, False], [True, False, True], [False, True, False]]


@pytest.mark.parametrize("name", ENVS)
def test_batch_consistency(name):
    """Env b of a batch of 512 equals the same env run alone (``env_offset=b``), bit for bit."""
    big = make_env(name, 512, 4, seed=11)
    teams = sample_split(name, "new-robots", 4, 512, seed=3)
    big.reset(teams)
    acts = _actions(512, 4, 25)
    ref = _rollout(big, acts)
    big.reset()
    second_start = big.positions.clone()
    for b in (0, 17, 511):
        alone = make_env(name, 1, 4, seed=11, env_offset=b)
        alone.reset(teams.select(slice(b, b + 1)))
        got = _rollout(alone, [a[b : b + 1] for a in acts])
        for step_ref, step_got in zip(ref, got):
            for x, y in zip(step_ref, step_got):
                assert torch.equal(x[b : b + 1], y)
        alone.reset()
        assert torch.equal(alone.positions, second_start[b : b + 1])


@pytest.mark.parametrize("name", ENVS)
def test_masked_reset_leaves_other_envs_untouched(name):
    env = make_env(name, 8, 4, seed=2)
    for a in _actions(8, 4, 5):
        env.step(a)
    before = env.state_dict()
    mask = torch.tensor([True, False] * 4)
    new = sample_split(name, "new-robots", 4, 8, seed=0)
    env.reset(new, mask=mask)
    after = env.state_dict()
    for k in ("pos", "vel", "caps", "ids", "steps", "episode"):
        assert torch.equal(after[k][~mask], before[k][~mask]), k
    assert torch.equal(after["caps"][mask], new.capabilities[mask])
    assert (after["steps"][mask] == 0).all() and (after["episode"][mask] == before["episode"][mask] + 1).all()
    assert not torch.equal(after["pos"][mask], before["pos"][mask])
    # a fresh env reset in full draws the same starts for the masked envs: masks do not shift streams
    other = make_env(name, 8, 4, seed=2)
    other.reset()
    assert torch.equal(other.positions[mask], env.positions[mask])


@pytest.mark.parametrize("name", ENVS)
def test_state_dict_round_trip_continues_identically(name):
    env = make_env(name, 16, 4, seed=4)
    acts = _actions(16, 4, 30, seed=1)
    _rollout(env, acts[:10])
    state = env.state_dict()
    tail = _rollout(env, acts[10:20])
    env.reset()
    tail += _rollout(env, acts[20:])
    other = make_env(name, 16, 4, seed=999)
    other.load_state_dict(state)
    again = _rollout(other, acts[10:20])
    other.reset()
    again += _rollout(other, acts[20:])
    for x, y in zip(tail, again):
        for a, b in zip(x, y):
            assert torch.equal(a, b)


@pytest.mark.parametrize("name", ENVS)
def test_bad_actions(name):
    env = make_env(name, 2, 3)
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(2, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="long"):
        env.step(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="0..4"):
        env.step(torch.full((2, 3), 5))
    with pytest.raises(ValueError, match="0..4"):
        env.step(torch.full((2, 3), -1))


@pytest.mark.parametrize("name", ENVS)
def test_bad_teams(name):
    env = make_env(name, 2, 3)
    c = env.cap_dim
    ok = env.team
    with pytest.raises(ValueError, match="shape"):
        env.reset(Team(torch.full((2, 4, c), 0.3), torch.zeros(2, 4, dtype=torch.long)))
    with pytest.raises(ValueError, match="shape"):
        env.reset(Team(torch.full((2, 3, c + 1), 0.3), ok.ids))
    with pytest.raises(ValueError, match="float"):
        env.reset(Team(torch.ones(2, 3, c, dtype=torch.long), ok.ids))
    with pytest.raises(ValueError, match="ids"):
        env.reset(Team(ok.capabilities, ok.ids.float()))
    bad_value = 0.0 if name == "hsn" else -0.1
    with pytest.raises(ValueError, match="capabilities must lie in"):
        env.reset(Team(torch.full((2, 3, c), bad_value), ok.ids))
    with pytest.raises(ValueError, match="capabilities must lie in"):
        env.reset(Team(torch.full((2, 3, c), 1.2), ok.ids))
    with pytest.raises(ValueError, match="mask"):
        env.reset(mask=torch.ones(3, dtype=torch.bool))


def test_bad_make_env():
    with pytest.raises(ValueError, match="expected one of"):
        make_env("mpe", 1, 4)
    with pytest.raises(ValueError, match="variant"):
        make_env("hsn", 1, 4, variant="robotarium")
    with pytest.raises(ValueError, match="valid options"):
        make_env("hmt", 1, 4, safty=False)
    with pytest.raises(ValueError, match="team_size"):
        make_env("hsn", 1, 0)
    make_env("hmt", 1, 4, safety=False, comm_radius=0.5)  # a config may pass HSN options to HMT


@pytest.mark.parametrize("name", ENVS)
def test_seed_determinism(name):
    a, b, c = (make_env(name, 16, 4, seed=s) for s in (1, 1, 2))
    assert torch.equal(a.positions, b.positions) and not torch.equal(a.positions, c.positions)


def test_random_starts_are_uniform():
    hsn = make_env("hsn", 4096, 4, seed=0)
    nodes = ((hsn.positions + torch.tensor([1.35, 0.9])) / 0.3).round().long()
    counts = torch.bincount((nodes[..., 0] * 7 + nodes[..., 1]).flatten(), minlength=70)
    assert counts.shape == (70,) and counts.min() > 150 and counts.max() < 330  # mean 234
    hmt = make_env("hmt", 4096, 4, seed=0)
    offset = hmt.positions - torch.tensor([0.0, -0.5])
    assert offset.abs().max() <= 0.2 and offset.mean((0, 1)).abs().max() < 0.005
    # neighbouring envs and robots draw independently
    x = offset[..., 0]
    assert abs(torch.corrcoef(torch.stack([x[:-1, 0], x[1:, 0]]))[0, 1]) < 0.05
    assert abs(torch.corrcoef(torch.stack([x[:, 0], x[:, 1]]))[0, 1]) < 0.05
