"""Plugins from the user's own code (issue 19 §2): entry points and dotted paths beside a config folder are
registered, recorded in run.json, and a bad one is one message naming it, with no run folder."""

from __future__ import annotations

import json
import textwrap
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from capcli import plugins, registry
from capcli.errors import UserError
from capcli.orchestration.config import compose, user_config_override
from capcli.orchestration.sweep import train_command

TINY = ["experiment=smoke", "algo.total_steps=64", "algo.num_envs=2", "algo.num_steps=32", "algo.update_epochs=1",
        "algo.num_minibatches=1", "algo.checkpoint_every=64"]

GOOD = '''
from capcli.specs import ArchSpec, Inputs
SPEC = ArchSpec("{name}", "Mine", "#123456", Inputs.CAPABILITY, False, "capcli.policies.mlp:build_ca_mlp")
'''
WRONG_SHAPE = '''
from torch import nn
from capcli.specs import ArchSpec, Inputs
from capcli.policies.mlp import build_ca_mlp

class Three(nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner = inner
    def inputs(self, obs, team):
        return self.inner.inputs(obs, team)
    def forward_inputs(self, x, adjacency=None):
        return self.inner.forward_inputs(x)[..., :3]
    def forward(self, obs, team, adjacency=None):
        return self.forward_inputs(self.inputs(obs, team))

def build(obs_dim, cap_dim, config):
    return Three(build_ca_mlp(obs_dim, cap_dim, config))

SPEC = ArchSpec("three_logits", "Three", "#123456", Inputs.CAPABILITY, False, build)
'''


@pytest.fixture
def entry_points(monkeypatch, tmp_path):
    """Installs fake entry points (group, name, module source) and forgets them afterwards."""
    installed: list[EntryPoint] = []
    registry._LOADED.clear()  # what earlier tests loaded is looked at again, with these entry points
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(plugins, "entry_points", lambda kind: [e for e in installed if e.group == plugins.GROUPS[kind]])

    def add(kind: str, name: str, source: str | None, value: str | None = None) -> None:
        module = f"plugin_{name}"
        if source is not None:
            (tmp_path / f"{module}.py").write_text(textwrap.dedent(source))
        installed.append(EntryPoint(name, value or f"{module}:SPEC", plugins.GROUPS[kind]))

    yield add
    for e in installed:
        kind = "archs" if e.group == plugins.GROUPS["archs"] else "envs"
        if e.name not in registry.builtin_arch_names():
            registry.remove(kind, e.name)
    registry._LOADED.clear()


def _train(tmp_path: Path, *overrides: str) -> int:
    return train_command([*TINY, f"store.root={tmp_path / 'store'}", *overrides], multirun=False, force=False)


def test_an_entry_point_arch_trains_and_run_json_names_it(entry_points, tmp_path):
    entry_points("archs", "ep_arch", GOOD.format(name="ep_arch"))
    assert _train(tmp_path, "arch=ep_arch") == 0
    run = tmp_path / "store" / "smoke" / "hsn" / "ep_arch" / "seed_0"
    record = json.loads((run / "run.json").read_text())
    assert record["status"] == "done" and record["plugins"]["archs"]["module"] == "plugin_ep_arch"


@pytest.mark.parametrize("name, source, value, message", [
    ("no_import", None, "no_such_module_xyz:SPEC", "plugin capcli.archs 'no_import' .* it does not import "
                                                   "\\(ModuleNotFoundError"),
    ("half", "SPEC = {'name': 'half', 'label': 'h', 'colour': '#000', 'inputs': 'id', 'graph': False}", None,
     "plugin capcli.archs 'half' .* misses field\\(s\\) builder"),
    ("not_a_spec", "SPEC = 42", None, "it is a int, not a capcli.specs.ArchSpec"),
    ("named_other", GOOD.format(name="other_name"), None, "entry point is named 'named_other' but the spec is named "
                                                        "'other_name'"),
    ("three_logits", WRONG_SHAPE, None, "architecture 'three_logits' \\(plugin plugin_three_logits\\): its actor's "
                                        "forward returns logits of shape \\(2, 4, 3\\)"),
])
def test_a_bad_plugin_is_one_message_and_no_run_folder(entry_points, tmp_path, name, source, value, message):
    entry_points("archs", name, source, value)
    with pytest.raises(UserError, match=message):
        _train(tmp_path, f"arch={name}")
    assert not (tmp_path / "store" / "smoke").exists()


def test_a_plugin_named_like_a_builtin_is_refused(entry_points, capsys):
    """Listed with every other plugin, it is said once and left out (a command that does not use it goes on)."""
    entry_points("archs", "ca_mlp", GOOD.format(name="ca_mlp"))
    assert registry.archs()["ca_mlp"].source == "capcli"
    registry.archs()
    err = capsys.readouterr().err
    assert err.count("clashes with capcli's own architecture 'ca_mlp'") == 1


def test_a_plugin_file_beside_the_configs(tmp_path, monkeypatch):
    """plugins.yaml in a --config-dir names a spec by dotted path; the folder is on sys.path for that run."""
    conf = tmp_path / "myconf"
    conf.mkdir()
    (conf / "plugins.yaml").write_text("archs: ['beside_mod:SPEC']\n")
    (conf / "beside_mod.py").write_text(GOOD.format(name="beside_arch"))
    monkeypatch.syspath_prepend(str(conf))  # removed again afterwards (the registry adds it only once)
    try:
        override = user_config_override(conf)
        assert compose(["arch=beside_arch", override]).arch.name == "beside_arch"
        assert _train(tmp_path, "arch=beside_arch", override) == 0
        record = json.loads((tmp_path / "store/smoke/hsn/beside_arch/seed_0/run.json").read_text())
        assert len(record["plugins"]["archs"].pop("source_sha256")) == 64  # beside_mod.py's (issue 31 §3)
        assert record["plugins"]["archs"] == {"name": "beside_arch", "module": "beside_mod", "version": "",
                                              "path": "beside_mod:SPEC", "dir": str(conf.resolve())}
        (conf / "plugins.yaml").write_text("archs: ['beside_mod:NOPE']\n")
        with pytest.raises(UserError, match="plugin 'beside_mod:NOPE' .*does not import \\(AttributeError"):
            compose(["arch=beside_arch", override])
    finally:
        registry.remove("archs", "beside_arch")
