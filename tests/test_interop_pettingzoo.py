"""PettingZoo adapter: the API tests, step-by-step equality with capcli.envs, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("pettingzoo", reason="optional extra: pip install 'capcli[pettingzoo]'")

from pettingzoo.test import parallel_api_test, parallel_seed_test

from capcli.envs import TeamResampler, make_env, training_teams
from capcli.interop.pettingzoo import parallel_env
from capcli.policies.features import Extra, actor_inputs


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name", ["hsn", "hmt"])
def test_parallel_api(name):
    parallel_api_test(parallel_env(name), num_cycles=200)
    parallel_api_test(parallel_env(name, flatten=True, arch="id_mlp"), num_cycles=100)


def test_parallel_seed():
    parallel_seed_test(lambda: parallel_env("hsn"), num_cycles=100)
    parallel_seed_test(lambda: parallel_env("hmt", flatten=True), num_cycles=100)


@pytest.mark.parametrize("name,arch", [("hsn", "ca_mlp"), ("hmt", "ca_cc_gnn"), ("hsn", "id_mlp")])
def test_steps_equal_capcli_env_with_training_team_redraws(name, arch):
    """Three episodes with team=None (redraw every episode) against capcli's env + TeamResampler."""
    seed = 5
    pz = parallel_env(name, seed=seed, arch=arch, resample_every=1)
    ref = make_env(name, 1, 4, seed=seed)
    res = TeamResampler(name, 1, resample_every=1, seed=seed)
    extra = Extra.ID if arch.startswith("id") else Extra.CAPABILITY
    rng = np.random.default_rng(0)
    for episode in range(3):
        obs, _ = pz.reset() if episode else pz.reset(seed=seed)
        team = res.team
        ref_obs = ref.reset(team)
        for _ in range(ref.max_steps):
            want = actor_inputs(extra, ref_obs, team, ref.cap_dim)[0]
            for i, agent in enumerate(pz.possible_agents):
                np.testing.assert_array_equal(obs[agent]["observation"], want[i].numpy())
                np.testing.assert_array_equal(obs[agent]["capability"], team.capabilities[0, i].numpy())
                assert obs[agent]["id"] == team.ids[0, i]
            np.testing.assert_array_equal(pz.state(), want.reshape(-1).numpy())
            a = rng.integers(0, 5, size=4)
            obs, rew, term, trunc, _ = pz.step({ag: int(a[i]) for i, ag in enumerate(pz.possible_agents)})
            r = ref.step(torch.as_tensor(a).view(1, 4))
            ref_obs = r.obs
            for agent in pz.possible_agents:
                assert rew[agent] == pytest.approx(float(r.reward[0]), abs=0)
                assert term[agent] == bool(r.terminated[0]) and trunc[agent] == bool(r.truncated[0])
            if bool(r.done[0]):
                assert pz.agents == []
                res.episode_done(r.done)
                break
        else:
            pytest.fail("episode did not end within max_steps")


def test_fixed_team_and_env_offset_replay_env_of_a_batch():
    """team=k fixes training team k; env_offset=b replays env b of a batched capcli env."""
    teams = training_teams("hsn")
    batch = make_env("hsn", 4, 4, seed=3)
    batch.reset(teams.select(torch.tensor([2, 2, 2, 2])))
    pz = parallel_env("hsn", team=2, seed=3, env_offset=3, flatten=True)
    obs, _ = pz.reset(seed=3)
    g = torch.Generator().manual_seed(1)
    for _ in range(20):
        a = torch.randint(0, 5, (4, 4), generator=g)
        r = batch.step(a)
        obs, rew, *_ = pz.step({f"robot_{i}": int(a[3, i]) for i in range(4)})
        x = actor_inputs(Extra.CAPABILITY, r.obs, batch.team, 1)[3]
        np.testing.assert_array_equal(np.stack([obs[f"robot_{i}"] for i in range(4)]), x.numpy())
        assert rew["robot_0"] == float(r.reward[3])


def test_capability_list_team():
    pz = parallel_env("hsn", team=[0.3, 0.3, 0.5, 0.25])
    obs, _ = pz.reset()
    assert obs["robot_2"]["capability"][0] == pytest.approx(0.5)
    assert obs["robot_2"]["id"] == -1


@pytest.mark.parametrize("kwargs,match", [
    (dict(env_name="nope"), "unknown env 'nope'"),
    (dict(team=7), "training team index"),
    (dict(team=[0.3, 0.3]), "shape"),
    (dict(team=[0.3, 0.3, 0.5, 5.0]), "capabilities must lie in"),
    (dict(team="train"), "bad team"),
    (dict(team_size=5), "training teams"),
    (dict(arch="resnet"), "unknown architecture"),
    (dict(variant="x"), "unknown variant"),
    (dict(wind=1), "unknown option"),
    (dict(arch="id_mlp", team=[0.3, 0.3, 0.5, 0.25]), "ID architectures need pool robots"),
])
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        parallel_env(**kwargs)
