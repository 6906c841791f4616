"""``capcli export mlflow`` (issue 20 §4): real tiny runs exported, read back through ``mlflow.MlflowClient``."""

from __future__ import annotations

import math

import pandas as pd
import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.report.mlflow_export import default_uri, evaluation_means, flatten
from capcli.store.runs import STEP_KEY, find_runs

mlflow = pytest.importorskip("mlflow", reason="the export needs the mlflow extra: pip install 'capcli[mlflow]'")

runner = CliRunner()
TRAIN = ["train", "-m", "experiment=smoke", "env=hsn", "arch=ca_mlp"]


def cli(*args: str):
    return runner.invoke(app, list(args))


def active_runs(client, experiment_id):
    return {r.data.tags["capcli.run"]: r for r in client.search_runs([experiment_id])}


def test_runs_appear_in_mlflow_with_the_stores_numbers_and_a_rerun_duplicates_nothing(tmp_path):
    store = tmp_path / "store"
    assert cli(*TRAIN, "seed=0,1", f"store.root={store}").exit_code == 0
    evaluated = cli("evaluate", "--store", str(store), "--split", "new-teams", "--teams", "2", "--episodes", "2",
                    "--sizes", "3,4")
    assert evaluated.exit_code == 0, evaluated.output
    result = cli("export", "mlflow", "--store", str(store))
    assert result.exit_code == 0, result.output
    assert "2 created" in result.output
    client = mlflow.MlflowClient(tracking_uri=default_uri(store, "smoke"))
    experiment = client.get_experiment_by_name("smoke")  # one MLflow experiment per capcli experiment
    assert experiment.artifact_location.startswith((store / "smoke" / "mlflow").resolve().as_uri())
    runs = active_runs(client, experiment.experiment_id)
    assert set(runs) == {r.name for r in find_runs(store)}
    for run in find_runs(store):
        exported = runs[run.name]
        assert exported.info.status == "FINISHED"
        params = exported.data.params
        assert params == {k: str(v) for k, v in flatten(run.config()).items()}
        assert params["algo.total_steps"] == "1024" and params["arch.name"] == "ca_mlp"
        log = pd.read_csv(run.progress_csv)
        history = client.get_metric_history(exported.info.run_id, "rollout/ep_return_mean")
        expected = [(int(s), v) for s, v in zip(log[STEP_KEY], log["rollout/ep_return_mean"]) if math.isfinite(v)]
        assert [m.step for m in history] == [s for s, _ in expected] and len(expected) >= 1
        assert [m.value for m in history] == pytest.approx([v for _, v in expected])
        means = evaluation_means(run.eval_dir / "new-teams.mcap")
        for size in (3, 4):
            (point,) = [m for m in client.get_metric_history(exported.info.run_id, "eval/new-teams/return")
                        if m.step == size]
            assert point.value == pytest.approx(means[("return", size)])
        assert exported.data.tags["capcli.seed"] == str(run.seed)

    again = cli("export", "mlflow", "--store", str(store))
    assert again.exit_code == 0 and "2 unchanged" in again.output
    assert {n: r.info.run_id for n, r in active_runs(client, experiment.experiment_id).items()} == \
        {n: r.info.run_id for n, r in runs.items()}

    assert cli(*TRAIN, "seed=2", f"store.root={store}").exit_code == 0
    more = cli("export", "mlflow", "--store", str(store))
    assert "1 created" in more.output and "2 unchanged" in more.output
    assert len(active_runs(client, experiment.experiment_id)) == 3


def test_the_export_without_a_store_says_so(tmp_path):
    result = cli("export", "mlflow", "--store", str(tmp_path / "nope"))
    assert result.exit_code == 2 and "no store" in result.output and "Traceback" not in result.output


def test_the_export_without_the_extra_says_how_to_install_it(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "smoke" / "hsn" / "ca_mlp" / "seed_0").mkdir(parents=True)
    code = ("import sys; sys.modules['mlflow'] = None; from capcli.cli import app; "
            f"sys.argv = ['capcli', 'export', 'mlflow', '--store', '{tmp_path}']; app()")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert result.returncode == 2, result.stderr
    assert "pip install 'capcli[mlflow]'" in result.stderr and "Traceback" not in result.stderr
