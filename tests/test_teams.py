"""Pools, training teams, evaluation splits, the training-team resampler."""

import pytest
import torch

from capcli.envs.teams import (
    DEFAULT_SIZES,
    POOLS,
    SPLITS,
    TeamResampler,
    pool,
    sample_split,
    training_teams,
)


def test_pools_hold_the_paper_tables():
    assert POOLS["hsn"].shape == (20, 1) and POOLS["hmt"].shape == (20, 2)
    assert POOLS["hsn"][0, 0].item() == pytest.approx(0.2191)
    assert POOLS["hsn"][19, 0].item() == pytest.approx(0.58343)
    assert POOLS["hsn"][5, 0].item() == pytest.approx(0.2746)  # team 2, robot 2
    # HMT table lists (concrete, lumber); capcli's order is (lumber, concrete)
    assert POOLS["hmt"][0].tolist() == pytest.approx([0.1, 0.9])
    assert POOLS["hmt"][3].tolist() == pytest.approx([1.0, 0.0])
    assert POOLS["hmt"][15].tolist() == pytest.approx([0.7, 0.3])  # team 4, robot 4: (0.3, 0.7) in the table
    assert torch.allclose(POOLS["hmt"].sum(-1), torch.ones(20))
    p = pool("hmt")
    assert p.capabilities.shape == (1, 20, 2) and p.ids.tolist() == [list(range(20))]


def test_training_teams():
    for env in ("hsn", "hmt"):
        t = training_teams(env)
        assert t.capabilities.shape[:2] == (5, 4)
        assert t.ids.tolist() == [[4 * k + j for j in range(4)] for k in range(5)]
        assert torch.equal(t.capabilities, POOLS[env][t.ids])
    assert training_teams("hsn").capabilities[2, :, 0].tolist() == pytest.approx([0.3178, 0.3467, 0.5317, 0.6073])


@pytest.mark.parametrize("env", ["hsn", "hmt"])
@pytest.mark.parametrize("split", SPLITS)
def test_splits_deterministic_and_shaped(env, split):
    size = DEFAULT_SIZES[split][-1]
    a = sample_split(env, split, size, 100, seed=7)
    b = sample_split(env, split, size, 100, seed=7)
    assert a.capabilities.shape == (100, size, POOLS[env].shape[1]) and a.ids.shape == (100, size)
    assert torch.equal(a.capabilities, b.capabilities) and torch.equal(a.ids, b.ids)
    # the first teams do not depend on how many are asked for
    assert torch.equal(sample_split(env, split, size, 10, seed=7).capabilities, a.capabilities[:10])
    if split != "train":
        c = sample_split(env, split, size, 100, seed=8)
        assert not torch.equal(a.capabilities, c.capabilities)


def test_train_split_is_the_training_teams():
    t = sample_split("hmt", "train", 4, 10, seed=0)
    assert torch.equal(t.capabilities[:5], training_teams("hmt").capabilities)
    assert torch.equal(t.ids[5:], training_teams("hmt").ids)
    with pytest.raises(ValueError, match="4 robots only"):
        sample_split("hmt", "train", 3, 5, seed=0)


@pytest.mark.parametrize("split", ["new-teams", "large-teams"])
def test_pool_splits_use_pool_robots(split):
    for env in ("hsn", "hmt"):
        t = sample_split(env, split, 10, 200, seed=1)
        assert t.ids.min().item() >= 0 and t.ids.max().item() <= 19
        assert torch.equal(t.capabilities, POOLS[env][t.ids])
        assert len(set(t.ids.flatten().tolist())) == 20  # every pool robot shows up
        assert (t.ids.unsqueeze(-1) == t.ids.unsqueeze(-2)).sum() > 200 * 10  # with replacement


def test_new_robots_ranges():
    hsn = sample_split("hsn", "new-robots", 5, 200, seed=0)
    r = hsn.capabilities[..., 0]
    assert r.min().item() >= 0.2 and r.max().item() <= 0.6 and r.std().item() > 0.1
    assert (hsn.ids == -1).all()
    hmt = sample_split("hmt", "new-robots", 5, 200, seed=0)
    lumber, concrete = hmt.capabilities.unbind(-1)
    assert lumber.min().item() >= 0.0 and lumber.max().item() <= 1.0 and lumber.std().item() > 0.2
    assert torch.allclose(lumber + concrete, torch.ones_like(lumber))
    # sizes draw from separate streams: size 3 is not a prefix of size 5
    assert not torch.equal(sample_split("hsn", "new-robots", 3, 200, seed=0).capabilities, r[:, :3, None])


def test_split_bad_input():
    with pytest.raises(ValueError, match="unknown split"):
        sample_split("hsn", "new-worlds", 4, 10, seed=0)
    with pytest.raises(ValueError, match="unknown env"):
        sample_split("mpe", "new-teams", 4, 10, seed=0)
    with pytest.raises(ValueError, match="n_teams"):
        sample_split("hsn", "new-teams", 4, 0, seed=0)


def test_resampler_switches_every_k_episodes_per_env():
    rs = TeamResampler("hsn", 1000, resample_every=3, seed=0)
    start = rs.team_index.clone()
    assert start.bincount(minlength=5).min() > 150  # uniform over the 5 teams
    everyone = torch.ones(1000, dtype=torch.bool)
    half = torch.arange(1000) < 500
    rs.episode_done(everyone)
    rs.episode_done(half)
    assert torch.equal(rs.team_index, start)
    team = rs.episode_done(everyone)  # envs < 500 reach 3 episodes, the rest 2
    changed = rs.team_index != start
    assert not changed[500:].any() and changed[:500].float().mean() > 0.6
    assert torch.equal(team.capabilities, training_teams("hsn").capabilities[rs.team_index])
    assert team.ids.shape == (1000, 4)


def test_resampler_deterministic_and_round_trip():
    a = TeamResampler("hmt", 64, resample_every=2, seed=5)
    b = TeamResampler("hmt", 64, resample_every=2, seed=5)
    g = torch.Generator().manual_seed(0)
    dones = [torch.rand(64, generator=g) < 0.5 for _ in range(20)]
    for d in dones[:10]:
        a.episode_done(d)
        b.episode_done(d)
    assert torch.equal(a.team_index, b.team_index)
    c = TeamResampler("hmt", 64, resample_every=2, seed=99)
    c.load_state_dict(a.state_dict())
    for d in dones[10:]:
        assert torch.equal(a.episode_done(d).capabilities, c.episode_done(d).capabilities)
    # env b's sequence does not depend on the batch size
    small = TeamResampler("hmt", 8, resample_every=2, seed=5)
    for d in dones:
        small.episode_done(d[:8])
    big = TeamResampler("hmt", 64, resample_every=2, seed=5)
    for d in dones:
        big.episode_done(d)
    assert torch.equal(small.team_index, big.team_index[:8])


def test_split_streams_are_pinned():
    """Evaluation teams must not drift between versions: pin a few draws of the split stream."""
    assert sample_split("hsn", "new-teams", 4, 2, seed=0).ids.tolist() == [[11, 12, 19, 15], [12, 16, 12, 16]]
    lumber = sample_split("hmt", "new-robots", 3, 1, seed=0).capabilities[0, :, 0]
    assert lumber.tolist() == pytest.approx([0.06711024, 0.91559792, 0.41505051], abs=1e-7)
