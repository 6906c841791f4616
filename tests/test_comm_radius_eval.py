"""`capcli evaluate --comm-radius R`: a policy trained on one communication graph, tested on another (issue 20
§5), into eval/<split>@comm_radius=R.mcap beside the split's own file, and shown by `report --compare`."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.store.episodes import read_episode_table, read_metadata
from capcli.store.runs import RunDir, eval_name, parse_eval_name

runner = CliRunner()
EVAL = ["--split", "new-teams", "--teams", "3", "--episodes", "2", "--sizes", "3,4", "--steps", "none", "--stochastic"]
"""Sampled actions: a smoke-budget policy's greedy action is nearly constant, whatever its messages say."""


def cli(*args: str):
    return runner.invoke(app, list(args))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("radius") / "store"
    for extra in ([], ["env.comm_radius=choice(0.6)"]):  # full graph, and a sweep's setting at 0.6 m
        result = cli("train", "-m", "experiment=smoke", "env=hsn", "arch=ca_mlp,ca_cc_gnn", "seed=0,1",
                     *extra, f"store.root={root}")
        assert result.exit_code == 0, result.output
    for radius in ([], ["--comm-radius", "0.01"], ["--comm-radius", "full"]):
        result = cli("evaluate", "--store", str(root), *EVAL, *radius)
        assert result.exit_code == 0, result.output
    return root


def _returns(run: RunDir, name: str) -> list[float]:
    return read_episode_table(run.eval_path(name)).column("return").to_pylist()


def test_names_round_trip():
    assert eval_name("new-teams") == "new-teams"
    assert eval_name("new-teams", 0.6) == "new-teams@comm_radius=0.6"
    assert eval_name("new-robots", None) == "new-robots@comm_radius=full"
    assert eval_name("new-teams", 2) == "new-teams@comm_radius=2.0"
    for name in ("new-teams", "new-teams@comm_radius=0.6", "new-robots@comm_radius=full", "train@comm_radius=2.0"):
        split, overrides = parse_eval_name(name)
        assert eval_name(split, overrides.get("env.comm_radius", "as-trained")) == name
    for odd in ("new-teams@comm_radius=0.60", "new-teams@comm_radius=-1.0", "new-teams@speed=1", "x@comm_radius"):
        assert parse_eval_name(odd) is None


def test_a_gnn_hears_fewer_teammates_and_an_mlp_does_not_care(store):
    gnn = RunDir.of(store, "smoke", "hsn", "ca_cc_gnn", 0)
    mlp = RunDir.of(store, "smoke", "hsn", "ca_mlp", 0)
    thin = "new-teams@comm_radius=0.01"
    assert gnn.eval_variants("new-teams") == sorted([thin, "new-teams@comm_radius=full"])
    metadata = read_metadata(gnn.eval_path(thin))
    assert metadata["split"] == "new-teams"
    assert "0.01" in str(metadata["eval_overrides"])
    # 1 cm: nobody hears anybody, so the messages (and with them the actions) change
    assert _returns(gnn, thin) != _returns(gnn, "new-teams")
    # the run was trained on all pairs: evaluating at 'full' is its own evaluation, episode for episode
    assert _returns(gnn, "new-teams@comm_radius=full") == _returns(gnn, "new-teams")
    # CA(MLP) reads no graph at all: the same episodes at any radius
    assert _returns(mlp, thin) == _returns(mlp, "new-teams")


def test_compare_shows_each_radius_beside_its_split_and_the_plain_report_says_where_they_are(store, tmp_path):
    out = tmp_path / "compare"
    result = cli("report", "--store", str(store), "--compare", "env.comm_radius", "--out", str(out), "--format", "svg")
    assert result.exit_code == 0, result.output
    summary = pd.read_csv(out / "summary.csv", keep_default_na=False)
    assert {"new-teams", "new-teams@comm_radius=0.01", "new-teams@comm_radius=full"} <= set(summary["split"])
    assert set(summary["env.comm_radius"].astype(str)) == {"0.6", "null"}
    text = (out / "REPORT.md").read_text()
    assert "new teams, evaluated at comm radius 0.01 m" in text
    # --format svg alone: the radius figure is an SVG, and REPORT.md shows that file (it once named a .png)
    assert (out / "hsn_comm_radius.svg").is_file() and not list(out.glob("*.png"))
    assert "(hsn_comm_radius.svg)" in text

    # the plain report is the paper's: the variants are left out, and it says how to see them
    plain = tmp_path / "plain"
    shutil.copytree(store, tmp_path / "one", ignore=shutil.ignore_patterns("env.comm_radius=*"))
    result = cli("report", "--store", str(tmp_path / "one"), "--out", str(plain), "--allow-unfinished")
    assert result.exit_code == 0, result.output
    assert set(pd.read_csv(plain / "summary.csv")["split"]) == {"new-teams"}
    assert "report --compare env.comm_radius" in (plain / "REPORT.md").read_text()


def test_a_renamed_variant_file_is_refused(store, tmp_path):
    copy = tmp_path / "store"
    shutil.copytree(store, copy)
    run = RunDir.of(copy, "smoke", "hsn", "ca_cc_gnn", 1)
    run.eval_path("new-teams@comm_radius=0.01").replace(run.eval_path("new-teams@comm_radius=0.5"))
    result = cli("report", "--store", str(copy), "--compare", "env.comm_radius", "--out", str(tmp_path / "r"))
    assert result.exit_code == 2
    assert "new-teams@comm_radius=0.5" in result.output and "0.01" in result.output


@pytest.mark.parametrize("bad", ["0", "-1", "wide", "nan"])
def test_a_bad_radius_is_one_message(store, bad):
    result = cli("evaluate", "--store", str(store), *EVAL, "--comm-radius", bad)
    assert result.exit_code == 2
    assert f"--comm-radius {bad}" in result.output and "'full'" in result.output
    assert "Traceback" not in result.output


def test_fewer_tested_metrics_make_a_smaller_holm_family(store, tmp_path):
    out = tmp_path / "compare"
    result = cli("report", "--store", str(store), "--compare", "env.comm_radius", "--test-metrics", "return",
                 "--out", str(out))
    assert result.exit_code == 0, result.output
    tested = pd.read_csv(out / "comparisons.csv")
    assert set(tested["metric"]) == {"return"} and len(tested) > 0
    assert {"return", "overlap"} <= set(pd.read_csv(out / "summary.csv")["metric"])  # all still shown
    assert f"over all {2 * len(tested)} tests" in (out / "REPORT.md").read_text()
    result = cli("report", "--store", str(store), "--compare", "env.comm_radius", "--test-metrics", "quota_met",
                 "--out", str(tmp_path / "bad"))
    assert result.exit_code == 2 and "--test-metrics quota_met" in result.output and "return" in result.output
    result = cli("report", "--store", str(store), "--test-metrics", "return", "--out", str(tmp_path / "bad"))
    assert result.exit_code == 2 and "give --compare KEY too" in result.output
