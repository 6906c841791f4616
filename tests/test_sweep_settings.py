"""Sweeps over any key (issue 20 §1) and `capcli report --compare` (§2), on real smoke runs."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.orchestration.sweep import swept_keys
from capcli.store.runs import RunDir, find_runs, setting_name

runner = CliRunner()
SWEEP = ["-m", "experiment=smoke", "env=hsn", "arch=ca_mlp", "seed=0,1,2", "algo.ent_coef=0.01,0.05"]


def cli(*args: str):
    return runner.invoke(app, list(args))


@pytest.fixture(scope="module")
def swept(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("swept") / "store"
    result = cli("train", *SWEEP, f"store.root={root}")
    assert result.exit_code == 0, result.output
    result = cli("evaluate", "--store", str(root), "--split", "new-teams", "--teams", "2", "--episodes", "2",
                 "--sizes", "3,4")
    assert result.exit_code == 0, result.output
    return root


def test_setting_names_are_readable_or_a_digest():
    assert setting_name({}) == ""
    assert setting_name({"env.variant": "reference", "algo.ent_coef": 0.05}) == \
        "algo.ent_coef=0.05,env.variant=reference"
    assert setting_name({"env.comm_radius": None, "algo.norm_adv": False}) == \
        "algo.norm_adv=false,env.comm_radius=null"
    odd = setting_name({"store.note": "a/b"})
    assert odd.startswith("setting=") and len(odd) == len("setting=") + 12 and "/" not in odd
    assert setting_name({"store.note": "a/b"}) == odd  # stable


def test_the_layout_reads_back_with_and_without_a_setting(tmp_path):
    plain = RunDir.of(tmp_path, "e", "hsn", "ca_mlp", 3)
    swept = RunDir.of(tmp_path, "e", "hsn", "ca_mlp", 3, "algo.ent_coef=0.05")
    assert (plain.experiment, plain.env, plain.arch, plain.setting, plain.seed) == ("e", "hsn", "ca_mlp", "", 3)
    assert (swept.experiment, swept.env, swept.arch, swept.setting, swept.seed) == \
        ("e", "hsn", "ca_mlp", "algo.ent_coef=0.05", 3)
    assert swept.name == "e/hsn/ca_mlp/algo.ent_coef=0.05/seed_3"
    for run in (plain, swept):
        run.path.mkdir(parents=True)
    (tmp_path / "e" / "hsn" / "ca_mlp" / "notes").mkdir()  # neither a seed nor a setting: not a run
    assert [r.name for r in find_runs(tmp_path)] == [plain.name, swept.name]
    assert [r.name for r in find_runs(tmp_path, arch="ca_mlp")] == [plain.name, swept.name]
    with pytest.raises(ValueError, match="setting"):
        RunDir.of(tmp_path, "e", "hsn", "ca_mlp", 3, "../x")


def test_swept_keys_are_the_swept_keys_that_do_not_already_name_a_run():
    assert swept_keys(["env=hsn,hmt", "arch=ca_mlp", "seed=0,1", "algo.ent_coef=0.01,0.05",
                       "env.variant=paper,reference", "hydra/launcher=joblib", "algo.lr=1"]) == \
        ["algo.ent_coef", "env.variant"]
    assert swept_keys(["algo.ent_coef=0.01", "seed=range(3)"]) == []


def test_a_sweep_over_any_key_trains_every_setting_and_a_rerun_skips_them(swept):
    runs = find_runs(swept)
    assert sorted((r.setting, r.seed) for r in runs) == [
        (f"algo.ent_coef={v}", s) for v in ("0.01", "0.05") for s in (0, 1, 2)]
    for run in runs:
        record = json.loads(run.run_json_path.read_text())
        assert record["status"] == "done"
        assert record["setting"] == {"algo.ent_coef": float(run.setting.split("=")[1])}
        assert run.config()["algo"]["ent_coef"] == record["setting"]["algo.ent_coef"]
    result = cli("train", *SWEEP, f"store.root={swept}")
    assert result.exit_code == 0
    assert result.output.count("skipped (already done)") == 6
    listing = cli("runs", "--store", str(swept))
    assert "setting" in listing.output and listing.output.count("algo.ent_coef=0.05") == 3


def test_a_change_the_sweep_does_not_name_is_still_refused(swept, tmp_path):
    result = cli("train", *SWEEP[:-2], "seed=0", "algo.ent_coef=0.01,0.05", "algo.learning_rate=0.001",
                 f"store.root={swept}")
    assert result.exit_code == 1
    assert "algo.learning_rate: 0.0005 -> 0.001" in result.output


def test_report_refuses_mixed_settings_and_names_compare(swept, tmp_path):
    result = cli("report", "--store", str(swept), "--out", str(tmp_path / "r"))
    assert result.exit_code == 2
    assert "capcli report --compare algo.ent_coef" in result.output
    assert not (tmp_path / "r").exists()


def test_report_compare_puts_the_settings_side_by_side(swept, tmp_path):
    out = tmp_path / "r"
    result = cli("report", "--store", str(swept), "--out", str(out), "--compare", "algo.ent_coef")
    assert result.exit_code == 0, result.output
    summary = pd.read_csv(out / "summary.csv")
    returns = summary[(summary["metric"] == "return") & (summary["team_size"] == 4)]
    assert sorted(returns["algo.ent_coef"]) == [0.01, 0.05]
    assert set(returns["n_seeds"]) == {3}
    episodes = pd.read_parquet(out / "episodes.parquet")
    for value, part in summary.groupby("algo.ent_coef"):
        mine = episodes[(episodes["run"].str.contains(f"algo.ent_coef={value}/")) & (episodes["team_size"] == 4)]
        seed_means = mine.groupby("run")["return"].mean()
        row = part[(part["metric"] == "return") & (part["team_size"] == 4)]
        assert row["mean"].iloc[0] == pytest.approx(seed_means.mean())  # the mean over seeds of seed means
    table = pd.read_csv(out / "comparisons.csv")
    ret = table[(table["metric"] == "return")].iloc[0]
    assert ret["sizes"] == "3,4" and (ret["seeds_a"], ret["seeds_b"]) == (3, 3)
    assert 0.0 <= ret["p_improvement"] <= 1.0 and 0.0 < ret["p_a_better"] <= 1.0
    assert ret["p_a_better_holm"] >= ret["p_a_better"]
    report = (out / "REPORT.md").read_text()
    assert "CA(MLP) · algo.ent_coef=0.01" in report and "CA(MLP) · algo.ent_coef=0.05" in report
    assert "P(A better)" in report and (out / "training_curves.png").stat().st_size > 10_000


@pytest.mark.parametrize("key, message", [
    ("algo.no_such_key", "no run's config has that key"),
    ("algo.learning_rate", "every run has algo.learning_rate=0.0005"),
])
def test_report_compare_refuses_keys_it_cannot_compare(swept, tmp_path, key, message):
    result = cli("report", "--store", str(swept), "--out", str(tmp_path / "r"), "--compare", key)
    assert result.exit_code == 2
    assert message in result.output and "algo.ent_coef" in result.output  # names what does differ
