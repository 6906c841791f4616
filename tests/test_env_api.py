"""The public env API (issue 31 §1): capcli's own envs unchanged bit for bit, the reference in docs/extending.md
generated from the docstrings, a plugin on ``BaseEnv`` alone, and a plugin whose spec disagrees refused."""

from __future__ import annotations

import ast
import hashlib
import textwrap
from pathlib import Path

import pytest
import torch

from capcli import registry
from capcli.envs import make_env
from capcli.envs.reference import documented, reference
from capcli.envs.teams import sample_split
from capcli.errors import UserError
from capcli.orchestration.config import user_config_override
from capcli.orchestration.sweep import train_command

DOCS = Path(__file__).resolve().parents[1] / "docs" / "extending.md"
TINY = ["experiment=smoke", "algo.total_steps=64", "algo.num_envs=2", "algo.num_steps=32", "algo.update_epochs=1",
        "algo.num_minibatches=1", "algo.checkpoint_every=64"]

# sha256 of every obs, reward, flag, position, velocity, load, adjacency and metric of 120 random steps (masked
# resets on done and at step 60), then the state dict; recorded from the code before BaseEnv (commit 778c6ca).
DIGESTS = {
    ("hmt", "paper", ()): "6ea132323f16731a4adc2c2b86b7430e79480db26123ab13c9b7bda3280fe55c",
    ("hmt", "reference", ()): "261a3b3480c039bec78afc43ad6ab0cc83383ace6973158bcb5de459fc11cce4",
    ("hmt", "per_unit", ()): "f53a8ea545b1526b49b0ba8737d13e953b02e2f547eb87becb69f1b8e13aa284",
    ("hsn", "paper", ()): "4f5a986763bce299d0b23c32f881b9fd7766569c0d2cdf82f4ac77589e8fdfd3",
    ("hsn", "reference", (("eval_penalty", True),)): "e9ab014d9ee795926d1d8048bab37e68362d0afed44335635ad62f91afd8cdf5",
    ("hsn", "paper", (("comm_radius", 0.5), ("safety", False))):
        "3a14d7ccddd37418d4fd80fc63c6703b55410b451ea649b5e8fda4231366ca9d",
}


def _digest(name: str, variant: str, options: dict) -> str:
    env = make_env(name, 16, 4, variant=variant, seed=7, **options)
    h = hashlib.sha256()

    def add(t: torch.Tensor) -> None:
        h.update(t.detach().cpu().contiguous().numpy().tobytes())

    g = torch.Generator().manual_seed(5)
    add(env.reset(sample_split(name, "new-robots", 4, 16, seed=3)))
    for t in range(120):
        r = env.step(torch.randint(0, 5, (16, 4), generator=g))
        for x in (r.obs, r.reward, r.terminated, r.truncated, env.positions, env.velocities, env.loads, env.adjacency):
            add(x)
        for k in sorted(r.metrics):
            add(r.metrics[k])
        if r.done.any():
            add(env.reset(mask=r.done))
        if t == 60:
            add(env.reset(sample_split(name, "new-teams", 4, 16, seed=1), mask=torch.arange(16) % 3 == 0))
    for _, v in sorted(env.state_dict().items()):
        add(v)
    return h.hexdigest()


@pytest.mark.parametrize("case", list(DIGESTS), ids=lambda c: f"{c[0]}-{c[1]}-{len(c[2])}")
def test_builtin_envs_are_bit_identical_to_before_the_api(case):
    name, variant, options = case
    assert _digest(name, variant, dict(options)) == DIGESTS[case]


def test_the_docs_reference_is_the_docstrings():
    """A hook (or field) added to BaseEnv without a docstring fails ``reference()``; one whose docstring is not in
    docs/extending.md fails the comparison."""
    assert documented(DOCS.read_text()) == reference(), (
        "docs/extending.md's env reference is stale: paste `python -m capcli.envs.reference` between its markers")
    for hook in ("make_world", "reset_state", "refresh", "dynamics", "reward", "terminated", "metrics",
                 "observation_parts"):
        assert f"hook `{hook}(" in reference()


def test_an_undocumented_hook_fails_the_reference(tmp_path, monkeypatch):
    from capcli.envs import reference as ref

    source = Path(ref.__file__).with_name("base.py").read_text()
    patched = source.replace("    # --- what the base does", "    def charge(self) -> None:\n        pass\n\n"
                             "    # --- what the base does", 1)
    (tmp_path / "base.py").write_text(patched)
    monkeypatch.setattr(ref, "_SOURCE", tmp_path / "base.py")
    with pytest.raises(ValueError, match=r"BaseEnv has public members without a docstring: \['charge\(\) -> None'\]"):
        ref.reference()


PLUGIN = '''
"""A plugin env on capcli's public base alone: robots drive to the centre at their own reach, draining energy."""
import torch

from capcli.envs import BaseEnv, RobotState
from capcli.specs import EnvSpec, Metric


class Gather(BaseEnv):
    obs_dim = 3
    reads = ("reach",)
    metric_names = ("distance",)
    energy = RobotState(1, reset=1.0, shown=True)

    def reset_state(self, mask):
        u = self.uniform(stream=11, count=2 * self.team_size).view(-1, self.team_size, 2)
        self.pos = torch.where(mask[:, None, None], 2 * u - 1, self.pos)

    def dynamics(self, actions):
        move = self.action_directions(actions) * self.capability("reach") * 0.2 * (self.energy > 0)
        self.pos = (self.pos + move).clamp(-1.0, 1.0)
        self.vel = move
        self.energy = (self.energy - 0.1 * move.norm(dim=-1, keepdim=True)).clamp_min(0.0)

    def reward(self):
        return -self.pos.norm(dim=-1).mean(-1)

    def metrics(self):
        return {"distance": self.pos.norm(dim=-1).mean(-1)}

    def observation_parts(self):
        return [self.pos, self.energy]


def new_robots(u):
    return (0.5 + 0.5 * u).unsqueeze(-1)


SPEC = EnvSpec(name="{name}", title="Gather", capabilities={caps}, episode_steps=20,
               env_class="{module}:{cls}", pool={pool}, new_robots="{module}:new_robots",
               metrics=(Metric("distance", "distance", False),))
'''
GOOD = dict(caps=("reach",), cls="Gather", pool=[[0.5 + 0.025 * k] for k in range(20)])


def _plugin(tmp_path: Path, monkeypatch, name: str, **fields) -> str:
    """A --config-dir holding the plugin ``name``; returns the override that loads it."""
    conf = tmp_path / f"conf_{name}"
    conf.mkdir()
    module = f"gather_{name}"
    source = textwrap.dedent(PLUGIN)
    for key, value in {"name": name, "module": module, **GOOD, **fields}.items():
        source = source.replace("{" + key + "}", str(value))
    (conf / f"{module}.py").write_text(source)
    (conf / "plugins.yaml").write_text(f"envs: ['{module}:SPEC']\n")
    monkeypatch.syspath_prepend(str(conf))
    return user_config_override(conf)


def _private_attributes(source: str) -> list[str]:
    """Every ``x._name`` the source reads or writes (dunders aside): what a plugin must not need."""
    return sorted({node.attr for node in ast.walk(ast.parse(source)) if isinstance(node, ast.Attribute)
                   and node.attr.startswith("_") and not node.attr.startswith("__")})


@pytest.fixture
def forget():
    names: list[str] = []
    yield names
    for name in names:
        registry.remove("envs", name)


def test_a_plugin_on_the_public_base_alone_trains_checkpoints_and_resets(tmp_path, monkeypatch, forget):
    assert _private_attributes(PLUGIN) == []
    forget.append("gather")
    override = _plugin(tmp_path, monkeypatch, "gather")
    assert train_command([*TINY, "env=gather", "arch=ca_mlp", f"store.root={tmp_path / 'store'}", override],
                         multirun=False, force=False) == 0
    assert (tmp_path / "store/smoke/gather/ca_mlp/seed_0/checkpoints/final.pt").is_file()
    env = make_env("gather", 3, 4, seed=1)
    assert env.name == "gather" and env.cap_dim == 1 and env.max_steps == 20 and env.obs_dim == 3
    for _ in range(5):
        r = env.step(torch.full((3, 4), 2))
    assert torch.equal(env.loads, env.state["energy"]) and bool((env.loads < 1).all())  # shown: episode files
    saved = env.state_dict()
    assert saved["energy"].shape == (3, 4, 1)
    env.reset(mask=torch.tensor([True, False, True]))
    assert env.loads[[0, 2]].eq(1).all() and torch.equal(env.loads[1], saved["energy"][1])  # reset by mask only
    env.load_state_dict(saved)
    stopped = env.step(torch.zeros(3, 4, dtype=torch.long))
    assert torch.equal(stopped.obs[..., 2:], saved["energy"])  # the checkpoint's energy, observed
    assert set(r.metrics) == {"distance"}


@pytest.mark.parametrize("name, fields, message", [
    ("gather_pool", dict(pool=[[0.5, 0.5]] * 20), r"env 'gather_pool' \(plugin gather_gather_pool\): its field pool "
                                                 r"gives shape \(20, 2\), but its 1 capabilities \('reach',\)"),
    ("gather_width", dict(caps=("reach", "speed")), r"env 'gather_width' .*: its field pool gives shape \(20, 1\), "
                                                    r"but its 2 capabilities \('reach', 'speed'\) need \(20, 2\)"),
    ("gather_reads", dict(caps=("range",)), r"env 'gather_reads' .*: its env_class Gather reads capabilities "
                                            r"\['reach'\], which its field capabilities \('range',\) does not name"),
])
def test_a_plugin_env_that_disagrees_with_its_spec_is_refused_at_composition(tmp_path, monkeypatch, forget, name,
                                                                             fields, message):
    forget.append(name)
    override = _plugin(tmp_path, monkeypatch, name, **fields)
    with pytest.raises(UserError, match=message) as err:
        train_command([*TINY, f"env={name}", "arch=ca_mlp", f"store.root={tmp_path / 'store'}", override],
                      multirun=False, force=False)
    assert "architecture" not in str(err.value)
    assert not (tmp_path / "store" / "smoke").exists()
