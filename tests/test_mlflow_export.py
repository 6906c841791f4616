"""``capcli export mlflow`` (issue 20 §4, issue 30, issue 29's cause 13): real tiny runs exported through
mlflow-skinny (in capcli[dev], so this runs in CI), read back through ``mlflow.MlflowClient``."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.report.mlflow_export import default_uri, eval_metric, evaluation_means, flatten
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
        for size in (3, 4):  # the team size in the metric's name; MLflow's step is the env steps trained
            assert eval_metric("new-teams", "return", size) == f"eval/new-teams/return/size_{size}"
            (point,) = client.get_metric_history(exported.info.run_id, eval_metric("new-teams", "return", size))
            assert point.value == pytest.approx(means[("return", size)])
            assert point.step == run.read_run_json()["steps"] == 1024
        assert not client.get_metric_history(exported.info.run_id, "eval/new-teams/return")
        assert exported.data.tags["capcli.seed"] == str(run.seed)
        # artifacts: the run's config, record and training log; its episode file linked by a tag, not copied
        artifacts = {a.path for a in client.list_artifacts(exported.info.run_id)}
        assert artifacts == {"config.yaml", "run.json", "train"}
        assert [a.path for a in client.list_artifacts(exported.info.run_id, "train")] == ["train/progress.csv"]
        local = Path(client.download_artifacts(exported.info.run_id, "config.yaml", str(tmp_path / run.name)))
        assert local.read_bytes() == run.config_path.read_bytes()
        assert exported.data.tags["capcli.episodes.new-teams"] == (run.eval_dir / "new-teams.mcap").resolve().as_uri()

    again = cli("export", "mlflow", "--store", str(store))
    assert again.exit_code == 0 and "2 unchanged" in again.output
    assert {n: r.info.run_id for n, r in active_runs(client, experiment.experiment_id).items()} == \
        {n: r.info.run_id for n, r in runs.items()}

    assert cli(*TRAIN, "seed=2", f"store.root={store}").exit_code == 0
    more = cli("export", "mlflow", "--store", str(store))
    assert "1 created" in more.output and "2 unchanged" in more.output
    assert len(active_runs(client, experiment.experiment_id)) == 3

    # --with-episodes copies the episode files in (a changed export: the evaluated runs are replaced)
    copied = cli("export", "mlflow", "--store", str(store), "--with-episodes")
    assert copied.exit_code == 0 and "2 replaced" in copied.output and "1 unchanged" in copied.output, copied.output
    for run in find_runs(store):
        exported = active_runs(client, experiment.experiment_id)[run.name]
        episodes = [a.path for a in client.list_artifacts(exported.info.run_id, "episodes")]
        assert episodes == (["episodes/new-teams.mcap"] if run.seed in (0, 1) else [])


def test_the_experiments_report_is_one_more_mlflow_run_with_its_files(tmp_path):
    store = tmp_path / "store"
    assert cli(*TRAIN, "seed=0", f"store.root={store}").exit_code == 0
    report = store / "smoke" / "report"  # what `capcli report` leaves there (its files, not its numbers, matter here)
    report.mkdir()
    (report / "REPORT.md").write_text("# capcli report\n")
    (report / "claims.md").write_text("C1 ...\n")
    (report / "training_curves.png").write_bytes(b"\x89PNG fake")
    (report / "summary.csv").write_text("a,b\n")
    result = cli("export", "mlflow", "--store", str(store))
    assert result.exit_code == 0 and "2 created" in result.output, result.output
    client = mlflow.MlflowClient(tracking_uri=default_uri(store, "smoke"))
    runs = active_runs(client, client.get_experiment_by_name("smoke").experiment_id)
    made = runs["smoke/report"]
    assert made.data.tags["capcli.kind"] == "report" and made.info.status == "FINISHED"
    assert {a.path for a in client.list_artifacts(made.info.run_id)} == {"REPORT.md", "claims.md", "figures"}
    assert [a.path for a in client.list_artifacts(made.info.run_id, "figures")] == ["figures/training_curves.png"]
    assert "2 unchanged" in cli("export", "mlflow", "--store", str(store)).output
    (report / "REPORT.md").write_text("# capcli report, rebuilt\n")
    again = cli("export", "mlflow", "--store", str(store))
    assert "1 replaced" in again.output and "1 unchanged" in again.output, again.output


# an export killed in the middle of a run (issue 29, cause 13): SIGKILL at the first batch of metrics
KILLED_EXPORT = ("import os, signal, sys\n"
                 "import mlflow\n"
                 "original = mlflow.MlflowClient.log_batch\n"
                 "def log_batch(self, run_id, metrics=(), **kw):\n"
                 "    if metrics:\n"
                 "        os.kill(os.getpid(), signal.SIGKILL)\n"
                 "    return original(self, run_id, metrics=metrics, **kw)\n"
                 "mlflow.MlflowClient.log_batch = log_batch\n"
                 "from capcli.cli import app\n"
                 "sys.argv = ['capcli', 'export', 'mlflow', '--store', sys.argv[1]]\n"
                 "app()\n")


def test_an_export_that_did_not_finish_is_redone_by_the_next(tmp_path):
    store = tmp_path / "store"
    assert cli(*TRAIN, "seed=0", f"store.root={store}").exit_code == 0
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    killed = subprocess.run([sys.executable, "-c", KILLED_EXPORT, str(store)], capture_output=True, text=True,
                            timeout=300, env=env)
    assert killed.returncode == -9, killed.stderr
    client = mlflow.MlflowClient(tracking_uri=default_uri(store, "smoke"))
    experiment_id = client.get_experiment_by_name("smoke").experiment_id
    (half,) = active_runs(client, experiment_id).values()  # what the issue saw: RUNNING, params but no metrics
    assert half.info.status == "RUNNING" and not half.data.metrics and half.data.params
    assert "capcli.fingerprint" not in half.data.tags

    result = subprocess.run([sys.executable, "-m", "capcli", "export", "mlflow", "--store", str(store)],
                            capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    assert "1 redone" in result.stdout and "unchanged" not in result.stdout, result.stdout
    (whole,) = active_runs(client, experiment_id).values()
    assert whole.info.run_id != half.info.run_id and whole.info.status == "FINISHED"
    assert whole.data.metrics and whole.data.tags["capcli.fingerprint"]
    assert client.get_run(half.info.run_id).info.lifecycle_stage == "deleted"
    assert "1 unchanged" in cli("export", "mlflow", "--store", str(store)).output


def test_the_export_without_a_store_says_so(tmp_path):
    result = cli("export", "mlflow", "--store", str(tmp_path / "nope"))
    assert result.exit_code == 2 and "no store" in result.output and "Traceback" not in result.output


def test_the_export_without_the_extra_says_how_to_install_it(tmp_path):
    (tmp_path / "smoke" / "hsn" / "ca_mlp" / "seed_0").mkdir(parents=True)
    code = ("import sys; sys.modules['mlflow'] = None; from capcli.cli import app; "
            f"sys.argv = ['capcli', 'export', 'mlflow', '--store', '{tmp_path}']; app()")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert result.returncode == 2, result.stderr
    assert "pip install 'capcli[mlflow]'" in result.stderr and "Traceback" not in result.stderr
