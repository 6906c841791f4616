"""A user's own config folder (``capcli train --config-dir DIR``), ``--store`` on train, the train help."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from capcli.cli import app
from capcli.errors import UserError
from capcli.orchestration.config import compose, user_config_override
from capcli.store.runs import find_runs

runner = CliRunner()

MINE = """\
# @package _global_
defaults:
  - override /arch: tiny_mlp
experiment:
  name: mine
algo:
  total_steps: 256
  num_envs: 4
  num_steps: 32
  checkpoint_every: 256
"""


@pytest.fixture
def myconf(tmp_path: Path) -> Path:
    """The README's example folder: an experiment and an arch option of the user's own."""
    root = tmp_path / "myconf"
    (root / "experiment").mkdir(parents=True)
    (root / "arch").mkdir()
    (root / "experiment" / "mine.yaml").write_text(MINE)
    (root / "arch" / "tiny_mlp.yaml").write_text("name: ca_mlp\nhidden: 16\n")
    return root


def test_user_options_compose_like_capcli_s_own(myconf: Path) -> None:
    cfg = compose(["experiment=mine", "env=hmt", user_config_override(myconf)])
    assert (cfg.experiment.name, cfg.arch.name, cfg.arch.hidden, cfg.algo.total_steps) == ("mine", "ca_mlp", 16, 256)
    assert cfg.env.name == "hmt" and cfg.algo.learning_rate == 5e-4  # capcli's groups and defaults still apply


def test_train_from_a_user_folder_with_store_option(myconf: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    shown = runner.invoke(app, ["train", "--config-dir", "myconf", "experiment=mine", "--cfg", "job"])
    assert shown.exit_code == 0, shown.output
    job = yaml.safe_load(shown.stdout)
    assert job["experiment"]["name"] == "mine" and job["arch"]["hidden"] == 16
    # validation is the same: a wrong key or type in the user's experiment is refused before anything runs
    bad = runner.invoke(app, ["train", "--config-dir", "myconf", "experiment=mine", "algo.total_steps=many"])
    assert bad.exit_code == 2 and "algo.total_steps" in bad.output and not (tmp_path / "runs").exists()
    missing = runner.invoke(app, ["train", "--config-dir", "myconf", "experiment=theirs"])
    assert missing.exit_code == 2 and "hour_hsn, mine," in missing.output  # the user's options listed
    # --store is store.root
    result = runner.invoke(app, ["train", "--config-dir", "myconf", "experiment=mine", "--store", "mystore"])
    assert result.exit_code == 0, result.output
    (run,) = find_runs(tmp_path / "mystore")
    assert run.name == "mine/hsn/ca_mlp/seed_0" and run.status == "done"
    assert run.config()["arch"]["hidden"] == 16
    again = runner.invoke(app, ["train", "--config-dir", "myconf", "experiment=mine", "store.root=mystore"])
    assert again.exit_code == 0 and "skipped" in again.output
    clash = runner.invoke(app, ["train", "experiment=smoke", "--store", "a", "store.root=b"])
    assert clash.exit_code == 2 and "disagree" in clash.output


def test_bad_config_folders_name_the_file(myconf: Path, tmp_path: Path) -> None:
    with pytest.raises(UserError, match="nowhere does not exist"):
        user_config_override(tmp_path / "nowhere")
    broken = myconf / "env" / "windy.yaml"
    broken.parent.mkdir()
    broken.write_text("name: hsn\n  comm_radius: [0.5\n")
    result = runner.invoke(app, ["train", "--config-dir", str(myconf), "experiment=mine", "--cfg", "job"])
    assert result.exit_code == 2
    assert f"{broken} is not valid YAML (line 2" in result.output.replace("\n", "")
    assert "Traceback" not in result.output and result.output.count("error:") == 1
    broken.write_text("name: hsn\n")
    (myconf / "arch" / "ca_mlp.yaml").write_text("name: ca_mlp\n")
    with pytest.raises(UserError, match=r"ca_mlp\.yaml: arch=ca_mlp is one of capcli's own options"):
        user_config_override(myconf)


def test_train_help_lists_groups_keys_and_flags() -> None:
    result = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "140"})
    assert result.exit_code == 0
    text = result.output
    # installed plugins (the example package, in CI) are listed among capcli's own options
    lines = {group: re.search(rf"{group}: ([\w, ]+)", text) for group in ("arch", "env")}
    listed = {group: {name.strip() for name in m[1].split(",")} for group, m in lines.items() if m}
    assert {"ca_cc_gnn", "ca_gnn", "ca_mlp", "id_gnn", "id_mlp"} <= listed["arch"], text
    assert {"hmt", "hsn"} <= listed["env"], text
    assert "experiment: converged_hmt, converged_hsn, default, hour_hmt, hour_hsn, paper, quick" in text
    assert "algo.total_steps=2000000" in text and "seed=0" in text and "--config-dir" in text and "--store" in text
    assert "<bool>" not in text and re.search(r"--force\s+Retrain", text)
    assert "<bool>" not in runner.invoke(app, ["evaluate", "--help"], env={"COLUMNS": "140"}).output


def test_bench_env_says_how_long_it_runs() -> None:
    result = runner.invoke(app, ["bench", "env", "--quick", "--seconds", "0.05", "--json"])
    assert result.exit_code == 0, result.output
    assert re.search(r"bench env: 4 rows .* about \d+ s", result.stderr)
    full = runner.invoke(app, ["bench", "env", "--seconds", "0.01", "--batch-sizes", "1", "--json"])
    assert "--quick gives a reading in about 10 s" in full.stderr
