"""Every verdict says what produced it, and runs of different setups are never pooled: checked on a
real smoke store (capcli train -> evaluate -> report, as a user runs them)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from capcli.errors import UserError
from capcli.report.setup import check_evaluations, check_setups, eval_settings

CLI = [sys.executable, "-m", "capcli"]


def _capcli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=300)
    if check and result.returncode != 0:
        raise AssertionError(f"capcli {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}")
    return result


@pytest.fixture(scope="module")
def smoke_store(tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("smoke")
    _capcli("train", "-m", "env=hmt", "arch=ca_mlp,id_mlp", "seed=0", "experiment=smoke", f"store.root={store}")
    _capcli("evaluate", "--store", str(store), "--split", "new-teams", "--sizes", "4", "--teams", "2",
            "--episodes", "1")
    _capcli("report", "--store", str(store))
    return store


def test_report_states_budget_algorithm_variant_and_revision(smoke_store):
    report = (smoke_store / "smoke" / "report" / "REPORT.md").read_text()
    # 1024 env steps of the paper's 40M: 0.00256%
    assert "1.024k env steps per run = 0.0026% of the paper's 40M (**preliminary**)" in report
    assert "| advantage estimator | GAE(lambda=0.95) |" in report
    assert "| epochs x minibatches | 4 x 4 |" in report
    assert "| batch (num_envs x num_steps) | 8 x 32 |" in report
    assert "| advantage normalisation | per minibatch |" in report
    assert "| env rules (variant) | `paper` |" in report
    assert "| seeds | 0 |" in report
    assert "| capcli version, git revision | 0.1.0, " in report
    assert "sizes 4; 2 teams x 1 episodes; split seed 2023; greedy actions" in report


def test_verdicts_are_labelled_preliminary_in_glance_and_claims(smoke_store):
    out = smoke_store / "smoke" / "report"
    report = (out / "REPORT.md").read_text()
    glance = report.split("## Verdicts at a glance")[1].split("##")[0]
    assert "C1, C2, C3, C4 — preliminary (0.0026% of the paper's budget)" in glance
    claims = (out / "claims.md").read_text()
    assert "| C1 | **inconclusive**, preliminary (0.0026% of the paper's budget) |" in claims
    assert "## C2: inconclusive, preliminary (0.0026% of the paper's budget)" in claims
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary["budget_steps"]) == {1024} and summary["preliminary"].all()
    assert set(summary["variant"]) == {"paper"}
    assert "## What produced these numbers" in (out / "summary.md").read_text()


def test_mixed_setups_are_refused_with_the_keys_that_differ(smoke_store, tmp_path):
    store = tmp_path / "mixed"
    subprocess.run(["cp", "-r", str(smoke_store), str(store)], check=True)
    _capcli("train", "env=hmt", "arch=ca_gnn", "seed=0", "experiment=smoke", "algo.learning_rate=0.001",
            "env.variant=reference", f"store.root={store}")
    result = _capcli("report", "--store", str(store), "--out", str(tmp_path / "out"), check=False)
    assert result.returncode != 0
    assert "mixes training setups" in result.stderr
    assert "algo.learning_rate: 0.0005 (2 runs), 0.001 (1 run)" in result.stderr
    assert "env.variant: paper (2 runs), reference (1 run)" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out" / "REPORT.md").exists()


def test_mixed_evaluation_settings_are_refused(smoke_store, tmp_path):
    store = tmp_path / "mixed_eval"
    subprocess.run(["cp", "-r", str(smoke_store), str(store)], check=True)
    _capcli("evaluate", "--store", str(store), "--split", "new-teams", "--sizes", "4", "--teams", "2",
            "--episodes", "2", "--arch", "ca_mlp", "--force")
    result = _capcli("report", "--store", str(store), "--out", str(tmp_path / "out"), check=False)
    assert result.returncode != 0
    assert "hmt/new-teams: episodes_per_team: 1 (1 file), 2 (1 file)" in result.stderr


def test_check_setups_passes_one_setup_and_ignores_seed_and_arch():
    frame = pd.DataFrame({"env": ["hmt"] * 3, "arch": ["ca_mlp", "id_mlp", "ca_mlp"], "seed": [0, 0, 1],
                          "algo.total_steps": [10, 10, 10], "env.variant": ["paper"] * 3})
    check_setups(frame, "x")
    frame.loc[2, "algo.total_steps"] = 20
    with pytest.raises(UserError, match=r"hmt: algo.total_steps: 10 \(2 runs\), 20 \(1 run\)"):
        check_setups(frame, "x")


def test_eval_settings_from_metadata_and_stochastic_files_are_not_pooled():
    meta = {"split_seed": 7, "sizes": [3, 4], "episodes_per_team": 5, "stochastic": False,
            "teams": {"3": {"ids": [[0, 1, 2]] * 4}, "4": {"ids": [[0, 1, 2, 3]] * 4}}}
    assert eval_settings(meta) == {"split_seed": 7, "sizes": (3, 4), "teams_per_size": 4, "episodes_per_team": 5,
                                   "stochastic": False}
    rows = [dict(env="hsn", split="train", **eval_settings(meta)), dict(env="hsn", split="train",
                                                                       **eval_settings({**meta, "stochastic": True}))]
    with pytest.raises(UserError, match="stochastic: False"):
        check_evaluations(pd.DataFrame(rows), "x")
