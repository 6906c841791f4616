"""A run records its plugin's code, and a re-run whose plugin code changed is refused (issue 31 §3): the digest of
a file plugin's source in run.json, the refusal naming the plugin and both versions, ``--force`` and
``--accept-plugin-code``, ``capcli runs`` and REPORT.md showing the code, a report that pools two codes saying so;
a run recorded before digests existed is still done."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capcli import registry
from capcli.cli import app

runner = CliRunner()
TINY = ["experiment=smoke", "env=hsn", "arch=code_arch", "algo.total_steps=64", "algo.num_envs=2",
        "algo.num_steps=32", "algo.update_epochs=1", "algo.num_minibatches=1", "algo.checkpoint_every=64",
        "arch.hidden=16"]
CODE = '''
__version__ = "{version}"
from capcli.specs import ArchSpec, Inputs
SPEC = ArchSpec("code_arch", "Code", "#123456", Inputs.CAPABILITY, False, "capcli.policies.mlp:build_ca_mlp")
'''
RUN = "smoke/hsn/code_arch/seed_0"


def forget() -> None:
    registry.remove("archs", "code_arch")
    registry._FILE_PLUGINS.pop(("archs", "code_arch"), None)
    sys.modules.pop("code_mod", None)


def write_plugin(conf: Path, version: str) -> None:
    (conf / "code_mod.py").write_text(CODE.format(version=version))


def capcli(*args: str) -> subprocess.CompletedProcess:
    """A fresh process, as a user's next command is (the plugin module imported anew)."""
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run([sys.executable, "-m", "capcli", *args], capture_output=True, text=True, env=env,
                          timeout=600)


def record(store: Path, run: str = RUN) -> dict:
    return json.loads((store / run / "run.json").read_text())


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("code")
    conf = root / "conf"
    conf.mkdir()
    (conf / "plugins.yaml").write_text("archs: ['code_mod:SPEC']\n")
    write_plugin(conf, "0.1.0")
    done = capcli("train", *TINY, "--config-dir", str(conf), "--store", str(root / "store"))
    assert done.returncode == 0, done.stderr
    yield root
    forget()


@pytest.fixture
def copy(trained, tmp_path):
    """The trained store and its plugin folder, copied (the plugin folder's path as the run recorded it)."""
    shutil.copytree(trained / "store", tmp_path / "store")
    conf = tmp_path / "conf"
    shutil.copytree(trained / "conf", conf)
    for path in (tmp_path / "store").rglob("run.json"):  # the copy's plugin folder, as if trained from there
        data = json.loads(path.read_text())
        data["plugins"]["archs"]["dir"] = str(conf)
        path.write_text(json.dumps(data))
    return tmp_path / "store", conf


def test_a_run_records_its_plugins_source_and_a_changed_one_is_refused(copy):
    store, conf = copy
    first = record(store)["plugins"]["archs"]
    assert first["version"] == "0.1.0" and len(first["source_sha256"]) == 64
    same = capcli("train", *TINY, "--config-dir", str(conf), "--store", str(store))
    assert same.returncode == 0 and "already done" in same.stdout + same.stderr
    write_plugin(conf, "0.2.0")
    refused = capcli("train", *TINY, "--config-dir", str(conf), "--store", str(store))
    text = refused.stdout + refused.stderr
    assert refused.returncode != 0, text
    assert "plugin 'code_arch' was trained with code_arch (code_mod) 0.1.0" in " ".join(text.split())
    assert "is now code_arch (code_mod) 0.2.0" in " ".join(text.split())
    assert "--force" in text and "--accept-plugin-code" in text
    assert record(store)["plugins"]["archs"]["source_sha256"] == first["source_sha256"]  # nothing changed

    accepted = capcli("train", *TINY, "--accept-plugin-code", "--config-dir", str(conf), "--store", str(store))
    assert accepted.returncode == 0 and "already done" in accepted.stdout + accepted.stderr, accepted.stderr
    now = record(store)
    assert now["status"] == "done" and now["plugins"]["archs"]["version"] == "0.2.0"
    assert now["plugins_trained"]["archs"]["source_sha256"] == first["source_sha256"]
    again = capcli("train", *TINY, "--config-dir", str(conf), "--store", str(store))
    assert again.returncode == 0 and "already done" in again.stdout + again.stderr  # accepted once is accepted


def test_force_retrains_a_run_whose_plugin_changed(copy):
    store, conf = copy
    old = record(store)["plugins"]["archs"]["source_sha256"]
    write_plugin(conf, "0.2.0")
    forced = capcli("train", *TINY, "--force", "--config-dir", str(conf), "--store", str(store))
    assert forced.returncode == 0, forced.stderr
    new = record(store)
    assert new["status"] == "done" and new["plugins"]["archs"]["source_sha256"] not in ("", old)
    assert "plugins_trained" not in new


def test_a_run_recorded_without_a_digest_is_still_done(copy):
    store, conf = copy
    path = store / RUN / "run.json"
    data = json.loads(path.read_text())
    del data["plugins"]["archs"]["source_sha256"]  # as capcli recorded plugins before digests
    path.write_text(json.dumps(data))
    write_plugin(conf, "0.2.0")
    again = capcli("train", *TINY, "--config-dir", str(conf), "--store", str(store))
    assert again.returncode == 0 and "already done" in again.stdout + again.stderr, again.stderr


def test_runs_and_the_report_show_the_plugin_code_and_say_when_it_is_pooled(copy):
    store, conf = copy
    listed = runner.invoke(app, ["runs", "--store", str(store)])
    assert listed.exit_code == 0 and "plugin code_arch (code_mod) 0.1.0, source " in listed.output
    as_json = runner.invoke(app, ["runs", "--store", str(store), "--json"]).output
    (row,) = [json.loads(line) for line in as_json.splitlines()]
    assert row["plugins"]["archs"]["version"] == "0.1.0" and len(row["plugins"]["archs"]["source_sha256"]) == 64
    write_plugin(conf, "0.2.0")
    second = capcli("train", *TINY, "seed=1", "--config-dir", str(conf), "--store", str(store))
    assert second.returncode == 0, second.stderr
    try:
        evaluated = runner.invoke(app, ["evaluate", "--split", "new-teams", "--teams", "2", "--episodes", "1",
                                        "--steps", "none", "--store", str(store)])
        assert evaluated.exit_code == 0, evaluated.output
        reported = runner.invoke(app, ["report", "--store", str(store)])
        assert reported.exit_code == 0, reported.output
    finally:
        forget()
    text = (store / "smoke/report/REPORT.md").read_text()
    assert "plugin code (version, source)" in text and "code_arch (code_mod) 0.2.0" in text
    assert "**runs from 2 versions of plugin code_arch's code**" in text
    listed = runner.invoke(app, ["runs", "--store", str(store)])
    assert "0.1.0, source" in listed.output and "0.2.0, source" in listed.output
