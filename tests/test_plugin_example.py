"""The worked example of docs/extending.md (``examples/capcli-plugin-example``, installed by .ci/run): its
``ca_attn`` architecture and ``hsn_speed`` env through train -> evaluate -> report -> replay at the smoke budget,
through the CLI, and ``ca_attn`` on capcli's own HSN."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capcli.cli import app

pytest.importorskip("capcli_plugin_example", reason="pip install -e examples/capcli-plugin-example")

runner = CliRunner()


@pytest.fixture(scope="module", autouse=True)
def _forget_the_plugins():
    """The plugins this module loads leave the registry with it, so later tests see capcli's own only."""
    from capcli import registry

    yield
    for kind, name in (("archs", "ca_attn"), ("envs", "hsn_speed")):
        registry.remove(kind, name)
    registry._LOADED.clear()
SMOKE = ["experiment=smoke", "algo.total_steps=128", "algo.num_envs=4", "algo.num_steps=32",
         "algo.checkpoint_every=128"]


def _ok(*args: str) -> str:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.output


def test_train_evaluate_report_replay_a_plugin_arch_on_a_plugin_env(tmp_path: Path) -> None:
    store = str(tmp_path / "runs")
    # docs/extending.md, step 3
    _ok("train", *SMOKE, "env=hsn_speed,hsn", "arch=ca_attn,ca_cc_gnn", "arch.hidden=16", "--store", store)
    run = tmp_path / "runs/smoke/hsn_speed/ca_attn/seed_0"
    record = json.loads((run / "run.json").read_text())
    assert record["status"] == "done"
    digest = record["plugins"]["archs"].pop("source_sha256")  # the package's source (issue 31 §3)
    assert len(digest) == 64 and record["plugins"]["envs"]["source_sha256"] == digest
    assert record["plugins"]["archs"] == {"name": "ca_attn", "module": "capcli_plugin_example.specs",
                                          "version": "0.1.0"}
    assert record["plugins"]["envs"]["name"] == "hsn_speed"
    for split in ("new-robots", "new-teams"):
        _ok("evaluate", "--split", split, "--teams", "2", "--episodes", "1", "--steps", "first", "--store", store)
    assert (run / "eval/new-robots.mcap").is_file()
    assert (tmp_path / "runs/smoke/hsn/ca_attn/seed_0/eval/new-teams.mcap").is_file()  # ca_attn on the built-in hsn
    _ok("report", "--store", store)
    summary = (tmp_path / "runs/smoke/report/summary.md").read_text()
    assert "HSN-speed" in summary and "CA+CC(Attn)" in summary and "pairwise overlap" in summary
    _ok("replay", str(run), "--split", "new-robots", "--out", str(tmp_path / "speed.png"))
    assert (tmp_path / "speed.png").stat().st_size > 0


def test_a_plugins_own_settings_are_checked_at_composition(tmp_path: Path) -> None:
    from capcli.orchestration.config import compose

    cfg = compose(["arch=ca_attn", "arch.heads=4", "arch.hidden=32"])
    assert type(cfg.arch).__name__ == "AttnConfig" and cfg.arch.heads == 4
    bad = runner.invoke(app, ["train", "experiment=smoke", "arch=ca_attn", "arch.heads=3",
                              "--store", str(tmp_path / "runs")])
    assert bad.exit_code == 2 and "arch.heads must be >= 1 and divide arch.hidden=64" in bad.output
    assert not (tmp_path / "runs" / "smoke").exists()


def test_the_adapters_serve_a_plugin_env_with_a_plugin_archs_observation() -> None:
    """PettingZoo and TorchRL over ``hsn_speed`` (radius and speed): the observation the ``ca_attn`` actor takes,
    a few steps with random actions, every robot inside the arena."""
    from capcli import registry

    cap_dim = registry.get_env("hsn_speed").cap_dim  # the entry point loads it
    assert cap_dim == registry.get_env("hsn").cap_dim + 1  # sensing radius, and speed
    pettingzoo = pytest.importorskip("pettingzoo", reason="optional extra: pip install 'capcli[pettingzoo]'")
    assert pettingzoo
    from capcli.interop.pettingzoo import parallel_env

    env = parallel_env("hsn_speed", arch="ca_attn", flatten=True, seed=3)
    obs, _ = env.reset(seed=3)
    assert set(obs) == set(env.agents) and len(obs) == 4
    width = env.observation_space(env.agents[0]).shape[0]
    for _ in range(5):
        obs, rewards, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert all(o.shape == (width,) for o in obs.values()) and len(set(rewards.values())) == 1
    pytest.importorskip("torchrl", reason="optional extra: pip install 'capcli[torchrl]'")
    from capcli.interop.torchrl import CapcliEnv

    env = CapcliEnv("hsn_speed", num_envs=3, arch="ca_attn", seed=3)
    rollout = env.rollout(5)
    assert rollout.batch_size == (3, 5)
    assert rollout["agents", "observation"].shape[:3] == (3, 5, 4)
    assert rollout["agents", "observation"].shape[-1] == width


def test_bench_train_times_the_plugin_arch_and_env_it_is_given() -> None:
    import json as _json

    tiny = ["algo.num_envs=2", "algo.num_steps=4", "algo.num_minibatches=1", "algo.update_epochs=1"]
    output = _ok("bench", "train", "--json", "--updates", "1", "env=hsn_speed,hsn", "arch=ca_attn", *tiny)
    rows = [_json.loads(line) for line in output.splitlines() if line.startswith("{")]
    assert {(r["env"], r["arch"]) for r in rows} == {("hsn_speed", "ca_attn"), ("hsn", "ca_attn")}
    assert all(r["num_envs"] == 2 and r["end_to_end_sps"] > 0 for r in rows)
