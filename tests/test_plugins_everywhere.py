"""Every command sees a plugin (issue 31 §2): a file plugin's arch and env (beside a ``--config-dir``) through
evaluate (``--jobs 2``, ``--arch``, ``--env``), bench train, report ``--compare`` of the arch's own keys, the
help texts and Hydra's options; a broken installed plugin said once while the other commands go on; a report of
plugin runs only lists none of the paper's claims; a spec's own default variant."""

from __future__ import annotations

import json
import textwrap
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capcli import plugins, registry
from capcli.cli import app

runner = CliRunner()
TINY = ["algo.total_steps=64", "algo.num_envs=2", "algo.num_steps=32", "algo.update_epochs=1",
        "algo.num_minibatches=1", "algo.checkpoint_every=64", "arch.hidden=16"]
EVAL = ["--split", "new-teams", "--teams", "2", "--episodes", "1", "--steps", "none"]

FILM = '''
from dataclasses import dataclass
from capcli.schema import ArchConfig
from capcli.specs import ArchSpec, Inputs

@dataclass
class FilmConfig(ArchConfig):
    emb: int = 8
    pool: str = "mean"

SPEC = ArchSpec("ca_film", "CA(FiLM)", "#123456", Inputs.CAPABILITY, False, "capcli.policies.mlp:build_ca_mlp",
                config=FilmConfig)
'''
FILE_ENV = '''
import dataclasses
from capcli.registry import HSN
SPEC = dataclasses.replace(HSN, name="hsn_file", title="HSN-file", default_variant="reference")
'''


def forget() -> None:
    """What a new process knows: capcli's own, and the installed plugins' (the file plugins not yet)."""
    for kind, name in (("archs", "ca_film"), ("envs", "hsn_file")):
        registry.remove(kind, name)
        registry._FILE_PLUGINS.pop((kind, name), None)


def make_conf(root: Path) -> Path:
    conf = root / "conf"
    conf.mkdir(parents=True)
    (conf / "plugins.yaml").write_text("archs: ['film_arch:SPEC']\nenvs: ['film_env:SPEC']\n")
    (conf / "film_arch.py").write_text(FILM)
    (conf / "film_env.py").write_text(FILE_ENV)
    return conf


def ok(*args: str) -> str:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A sweep of the file arch's own key on the file env (experiment cmp) and one run of each (solo), evaluated."""
    root = tmp_path_factory.mktemp("everywhere")
    conf, store = make_conf(root), root / "store"
    try:
        ok("train", "experiment=smoke", "experiment.name=cmp", "env=hsn_file", "arch=ca_film", "arch.emb=4,8",
           *TINY, "--config-dir", str(conf), "--store", str(store))
        ok("train", "experiment=smoke", "experiment.name=solo", "env=hsn_file", "arch=ca_film", *TINY,
           "--config-dir", str(conf), "--store", str(store))
    finally:
        forget()
    yield conf, store
    forget()


@pytest.fixture
def installed(monkeypatch, tmp_path):
    """Fake installed entry points: a good arch and a broken env; forgotten afterwards."""
    (tmp_path / "ep_good_mod.py").write_text(textwrap.dedent('''
        from capcli.specs import ArchSpec, Inputs
        SPEC = ArchSpec("ep_listed", "Listed", "#123456", Inputs.CAPABILITY, False, "capcli.policies.mlp:build_ca_mlp")
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    eps = [EntryPoint("ep_listed", "ep_good_mod:SPEC", plugins.GROUPS["archs"]),
           EntryPoint("ep_broken", "no_such_module_xyz:SPEC", plugins.GROUPS["envs"])]
    monkeypatch.setattr(plugins, "entry_points", lambda kind: [e for e in eps if e.group == plugins.GROUPS[kind]])
    registry._LOADED.clear()
    registry._BROKEN.clear()
    yield
    registry.remove("archs", "ep_listed")
    registry._LOADED.clear()
    registry._BROKEN.clear()


def test_evaluate_jobs_2_and_arch_env_of_a_file_plugin(trained):
    _, store = trained
    out = ok("evaluate", *EVAL, "--jobs", "2", "--experiment", "cmp", "--arch", "ca_film", "--env", "hsn_file",
             "--store", str(store))
    assert out.count("written") == 2 and "unknown" not in out, out
    forget()
    ok("evaluate", *EVAL, "--experiment", "solo", "--env", "hsn_file", "--store", str(store))


def test_report_compares_a_plugin_archs_own_keys(trained):
    _, store = trained
    refused = runner.invoke(app, ["report", "--store", str(store), "--experiment", "cmp"])
    assert refused.exit_code == 2 and "arch.emb" in refused.output
    ok("report", "--store", str(store), "--experiment", "cmp", "--compare", "arch.emb")
    text = (store / "cmp/report/REPORT.md").read_text()
    assert "arch.emb=4" in text and "arch.emb=8" in text
    same = runner.invoke(app, ["report", "--store", str(store), "--experiment", "cmp", "--compare", "arch.pool"])
    assert same.exit_code == 2 and "every run has arch.pool=mean" in same.output and "arch.emb" in same.output


def test_a_report_of_plugin_runs_only_lists_no_paper_claim(trained):
    _, store = trained
    ok("report", "--store", str(store), "--experiment", "solo")
    report = (store / "solo/report/REPORT.md").read_text()
    assert "no run of them" in report
    assert not any(f"| C{k} |" in report or f"## C{k}:" in report or f"### C{k}:" in report for k in range(1, 8))
    # nor does it miss the paper's envs and archs, which it never meant to have
    assert "no runs of hmt" not in report and "no runs of hsn_file/id_mlp" not in report, report


def test_bench_train_takes_a_config_dir(trained):
    conf, _ = trained
    try:
        out = ok("bench", "train", "--json", "--updates", "1", "--config-dir", str(conf), "env=hsn_file",
                 "arch=ca_film", "algo.num_envs=2", "algo.num_steps=4", "algo.num_minibatches=1",
                 "algo.update_epochs=1")
    finally:
        forget()
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert [(r["env"], r["arch"]) for r in rows] == [("hsn_file", "ca_film")]


def test_help_and_hydras_options_name_the_plugins(trained, installed):
    conf, store = trained
    try:
        train_help = ok("train", "--config-dir", str(conf), "--help")
        assert all(name in train_help for name in ("ca_film", "hsn_file", "ep_listed"))
        missing = runner.invoke(app, ["train", "experiment=smoke", "arch=nope", "--config-dir", str(conf),
                                      "--store", str(store)])
        assert missing.exit_code == 2
        options = missing.output.split("Available options in 'arch':")[1].split("\n")[0]
        assert "ca_film" in options and "ep_listed" in options, missing.output
        evaluate_help = ok("evaluate", "--store", str(store), "--help")
        assert "hsn_file" in evaluate_help and "ca_film" in evaluate_help and "ep_listed" in evaluate_help
    finally:
        forget()


def test_a_broken_installed_plugin_is_said_once_and_others_go_on(trained, installed):
    _, store = trained
    out = ok("evaluate", *EVAL, "--experiment", "solo", "--env", "hsn_file", "--force", "--store", str(store))
    assert "written" in out and "ep_broken" not in out  # never loaded: this command does not use it
    listed = ok("train", "experiment=smoke", "env=hsn", "arch=ep_listed", "--cfg", "job", "--store", str(store))
    assert listed.count("plugin capcli.envs 'ep_broken'") == 1 and "name: ep_listed" in listed
    unknown = runner.invoke(app, ["evaluate", *EVAL, "--env", "nope_env", "--store", str(store)])
    assert unknown.exit_code == 2 and "unknown env 'nope_env'" in unknown.output and "hsn_file" in unknown.output
    asked = runner.invoke(app, ["evaluate", *EVAL, "--env", "ep_broken", "--store", str(store)])
    assert asked.exit_code == 2 and "it does not import (ModuleNotFoundError" in asked.output
    forget()


def test_a_spec_sets_its_own_default_variant(trained, tmp_path):
    _, store = trained
    assert "variant: reference" in (store / "solo/hsn_file/ca_film/seed_0/config.yaml").read_text()
    from capcli.plugins import PluginError, check_spec
    from capcli.specs import EnvSpec

    spec = check_spec(EnvSpec, {**vars(registry.HMT), "name": "hmt_own", "default_variant": "per_unit"}, "test")
    assert spec.variants == ("per_unit", "paper", "reference")
    with pytest.raises(PluginError, match="default_variant 'nope' is not one of its variants"):
        check_spec(EnvSpec, {**vars(registry.HMT), "name": "hmt_own", "default_variant": "nope"}, "test")
