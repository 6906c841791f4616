"""The battery HMT of the plugin example (issue 31 §1): public API only, its declared charge, and it learns."""

from __future__ import annotations

import ast
import inspect

import pytest
import torch

pytest.importorskip("capcli_plugin_example", reason="pip install -e examples/capcli-plugin-example")

from capcli_plugin_example import battery

from capcli import registry
from capcli.envs import make_env
from capcli.envs.teams import training_teams


@pytest.fixture(scope="module", autouse=True)
def _forget_the_plugin():
    yield
    registry.remove("envs", "hmt_battery")
    registry._LOADED.clear()


def test_the_battery_env_uses_no_private_attribute():
    tree = ast.parse(inspect.getsource(battery))
    private = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr.startswith("_")
               and not n.attr.startswith("__")}
    assert private == set()


def test_the_charge_drains_strands_recharges_and_is_checkpointed():
    env = make_env("hmt_battery", 2, 4, seed=0)
    assert env.cap_dim == 3 and env.obs_dim == 17 and env.loads.shape == (2, 4, 3)
    assert torch.equal(env.loads[..., 2:], env.charge) and bool((env.charge == 1).all())
    for _ in range(60):  # +y, away from the site: the short batteries run flat
        result = env.step(torch.full((2, 4), 4))
    assert bool((env.charge < 1).all()) and float(result.metrics["stranded"].max()) > 0
    saved = env.state_dict()
    assert saved["charge"].shape == (2, 4, 1)
    env.reset(mask=torch.tensor([True, False]))
    assert bool((env.charge[0] == 1).all()) and torch.equal(env.charge[1], saved["charge"][1])
    env.load_state_dict(saved)
    assert torch.equal(env.charge, saved["charge"])


def _team_return(actor, episodes: int = 4, seed: int = 99) -> float:
    from capcli.policies import act

    teams = training_teams("hmt_battery").repeat_interleave(episodes)
    env = make_env("hmt_battery", teams.num_envs, 4, seed=seed)
    obs, g = env.reset(teams), torch.Generator().manual_seed(seed)
    total, alive = torch.zeros(teams.num_envs), torch.ones(teams.num_envs, dtype=torch.bool)
    for _ in range(env.max_steps):
        actions = (torch.randint(0, 5, (teams.num_envs, 4), generator=g) if actor is None
                   else act(actor, obs, env.team, env.adjacency))
        result = env.step(actions)
        total += result.reward * alive
        alive &= ~result.done
        obs = result.obs
    return float(total.mean())


def test_the_battery_env_learns_at_a_small_budget(tmp_path):
    from capcli.orchestration.config import compose
    from capcli.policies import load_actor
    from capcli.ppo import train
    from capcli.store.runs import RunDir

    torch.set_num_threads(1)
    cfg = compose(["env=hmt_battery", "arch=ca_mlp", "seed=0", "algo.total_steps=64000", "algo.num_envs=32",
                   "algo.num_steps=50", "algo.num_minibatches=4", "algo.update_epochs=4",
                   "algo.learning_rate=0.003", "algo.checkpoint_every=1000000000"])
    train(cfg, RunDir(tmp_path))
    actor, _ = load_actor(tmp_path / "checkpoints" / "final.pt")
    random_return, trained_return = _team_return(None), _team_return(actor)
    # Measured (seeds 0, 1, 2): random -1.90, trained -1.41, -1.22, -1.04 after 64k steps (60-100 s on 2 busy cores).
    assert trained_return > random_return + 0.25, (random_return, trained_return)
