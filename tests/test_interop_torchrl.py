"""TorchRL adapter: check_env_specs, step-by-step equality with capcli.envs, a BenchMARL run, bad input."""

from __future__ import annotations

import time

import pytest
import torch

pytest.importorskip("torchrl", reason="optional extra: pip install 'capcli[torchrl]'")

from torchrl.envs.utils import check_env_specs

from capcli.envs import TeamResampler, make_env
from capcli.interop.torchrl import CapcliEnv, capcli_task
from capcli.policies.features import Extra, actor_inputs


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name,kw", [("hsn", {}), ("hmt", {"arch": "id_mlp"}), ("hsn", {"categorical_actions": False}),
                                     ("hmt", {"team": 3})])
def test_check_env_specs(name, kw):
    env = CapcliEnv(name, 4, seed=1, **kw)
    check_env_specs(env)
    assert env.batch_size == torch.Size([4])
    assert env.group_map == {"agents": ["robot_0", "robot_1", "robot_2", "robot_3"]}


@pytest.mark.parametrize("name", ["hsn", "hmt"])
def test_rollout_equals_capcli_env(name):
    """A TorchRL rollout with auto-resets (partial ones in HMT) against capcli's env driven as capcli's PPO
    drives it (TeamResampler redraws at episode ends, masked resets): same observations, rewards, dones."""
    B, seed, T = 3, 7, 200
    env = CapcliEnv(name, B, seed=seed, resample_every=1)
    td = env.rollout(T, break_when_any_done=False)  # random actions from the action spec
    ref = make_env(name, B, 4, seed=seed)
    res = TeamResampler(name, B, resample_every=1, seed=seed)
    team = res.team
    obs = ref.reset(team)
    ends = 0
    for t in range(T):
        x = actor_inputs(Extra.CAPABILITY, obs, team, ref.cap_dim)
        torch.testing.assert_close(td["agents", "observation"][:, t], x, rtol=0, atol=0)
        torch.testing.assert_close(td["state"][:, t], x.reshape(B, -1), rtol=0, atol=0)
        r = ref.step(td["agents", "action"][:, t].contiguous())
        nxt = td["next"][:, t]
        want = actor_inputs(Extra.CAPABILITY, r.obs, team, ref.cap_dim)
        torch.testing.assert_close(nxt["agents", "observation"], want, rtol=0, atol=0)
        torch.testing.assert_close(nxt["agents", "reward"], r.reward.view(B, 1, 1).expand(B, 4, 1), rtol=0, atol=0)
        assert torch.equal(nxt["done"].view(B), r.done) and torch.equal(nxt["terminated"].view(B), r.terminated)
        assert torch.equal(nxt["agents", "done"].view(B, 4), r.done.view(B, 1).expand(B, 4))
        obs = r.obs
        if bool(r.done.any()):
            ends += int(r.done.sum())
            team = res.episode_done(r.done)
            obs = ref.reset(team, mask=r.done)
    assert ends >= B  # episodes ended (and were reset) inside the rollout


def test_benchmarl_mappo_two_iterations(tmp_path):
    pytest.importorskip("benchmarl", reason="optional: pip install 'capcli[torchrl]' (BenchMARL)")
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig

    config = ExperimentConfig.get_from_yaml()
    config.max_n_iters, config.max_n_frames = 2, None
    config.on_policy_collected_frames_per_batch, config.on_policy_n_envs_per_worker = 324, 4
    config.on_policy_n_minibatch_iters, config.on_policy_minibatch_size = 2, 162
    config.loggers, config.create_json, config.evaluation, config.render = [], False, False, False
    config.checkpoint_at_end, config.save_folder = False, str(tmp_path)
    start = time.perf_counter()
    mlp = MlpConfig(num_cells=[32], activation_class=torch.nn.Tanh, layer_class=torch.nn.Linear)
    exp = Experiment(task=capcli_task("hsn"), algorithm_config=MappoConfig.get_from_yaml(), model_config=mlp,
                     critic_model_config=mlp, seed=0, config=config)
    exp.run()
    assert exp.n_iters_performed == 2 and exp.total_frames == 648
    assert time.perf_counter() - start < 60


@pytest.mark.parametrize("args,kw,match", [
    (("nope", 2), {}, "unknown env 'nope'"),
    (("hsn", 0), {}, "num_envs must be a positive int"),
    (("hsn", 2), {"team": 9}, "training team index"),
    (("hsn", 2), {"team": [0.3, 0.3, 0.5, 0.0]}, "capabilities must lie in"),
    (("hsn", 2), {"team_size": 3}, "training teams"),
    (("hsn", 2), {"arch": "resnet"}, "unknown architecture"),
])
def test_bad_input(args, kw, match):
    with pytest.raises(ValueError, match=match):
        CapcliEnv(*args, **kw)


def test_partial_reset_is_capcli_masked_reset():
    from tensordict import TensorDict

    B, seed = 3, 2
    env = CapcliEnv("hsn", B, seed=seed, team=1)
    ref = make_env("hsn", B, 4, seed=seed)
    team = env.teams.team
    env.reset()
    ref.reset(team)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        a = torch.randint(0, 5, (B, 4), generator=g)
        env.step(TensorDict({"agents": TensorDict({"action": a}, batch_size=(B, 4))}, batch_size=(B,)))
        ref.step(a)
    mask = torch.tensor([True, False, True])
    out = env.reset(TensorDict({"_reset": mask.view(B, 1)}, batch_size=(B,)))
    want = actor_inputs(Extra.CAPABILITY, ref.reset(team, mask=mask), team, 1)
    # reset rows come from capcli's masked reset; TorchRL fills the others from the caller's tensordict
    torch.testing.assert_close(out["agents", "observation"][mask], want[mask], rtol=0, atol=0)
    torch.testing.assert_close(env.env.observe(), ref.observe(), rtol=0, atol=0)  # env 1 kept its episode
