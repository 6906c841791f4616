"""Hyper-parameter search through Hydra's Optuna sweeper (issue 20 §3): real Hydra, real Optuna, real tiny runs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.store.runs import STEP_KEY, find_runs

optuna = pytest.importorskip("optuna", reason="the search needs the tune extra: pip install 'capcli[tune]'")
pytest.importorskip("hydra_plugins.hydra_optuna_sweeper")

runner = CliRunner()
SEARCH = ["-m", "hydra/sweeper=optuna", "experiment=smoke", "env=hsn", "arch=ca_mlp",
          "algo.learning_rate=tag(log,interval(0.0001,0.01))", "hydra.sweeper.sampler.seed=0"]


def cli(*args: str):
    return runner.invoke(app, list(args))


def study_of(store: Path):
    (db,) = (store / "smoke" / "search").glob("*.db")
    (summary,) = (store / "smoke" / "search").glob("*.json")
    name = json.loads(summary.read_text())["study"]
    return optuna.load_study(study_name=name, storage=f"sqlite:///{db}"), json.loads(summary.read_text())


def test_a_search_trains_its_trials_as_runs_and_a_rerun_trains_nothing(tmp_path):
    store = tmp_path / "store"
    result = cli("train", *SEARCH, "hydra.sweeper.n_trials=3", "hydra.sweeper.n_jobs=2", f"store.root={store}")
    assert result.exit_code == 0, result.output
    study, summary = study_of(store)
    trials = study.get_trials()
    assert [t.state.name for t in trials] == ["COMPLETE"] * 3
    runs = {r.name: r for r in find_runs(store)}
    assert len(runs) == 3 and {t.user_attrs["run"] for t in trials} == set(runs)
    for trial in trials:
        run = runs[trial.user_attrs["run"]]
        assert run.setting == f"algo.learning_rate={trial.params['algo.learning_rate']}"
        assert run.config()["algo"]["learning_rate"] == trial.params["algo.learning_rate"]
        assert run.read_run_json()["setting"] == {"algo.learning_rate": trial.params["algo.learning_rate"]}
        log = run.progress_csv.read_text().splitlines()
        header = log[0].split(",")
        last = dict(zip(header, log[-1].split(",")))
        assert trial.value == pytest.approx(float(last["rollout/ep_return_mean"]))  # the objective is the store's
    assert summary["direction"] == "maximize" and summary["objective"] == "train/return"
    assert summary["best"]["value"] == max(t.value for t in trials)
    before = {name: r.final_checkpoint.stat().st_mtime_ns for name, r in runs.items()}
    again = cli("train", *SEARCH, "hydra.sweeper.n_trials=3", "hydra.sweeper.n_jobs=2", f"store.root={store}")
    assert again.exit_code == 0, again.output
    assert "3 of 3 trials complete" in again.output
    assert len(study_of(store)[0].get_trials()) == 3
    assert {name: r.final_checkpoint.stat().st_mtime_ns for name, r in runs.items()} == before

    # the report of a search: its trials, its best setting and the objective against the searched key
    out = tmp_path / "report"
    report = cli("report", "--store", str(store), "--out", str(out), "--compare", "algo.learning_rate")
    assert report.exit_code == 0, report.output
    text = (out / "REPORT.md").read_text()
    best = summary["best"]
    assert f"## Search `{summary['study']}`" in text and "3 complete" in text
    assert f"**Best setting**: `algo.learning_rate={best['params']['algo.learning_rate']}`" in text
    table = [line for line in text.splitlines() if line.startswith("| ") and "complete" in line]
    assert len(table) == 3 and all(t.user_attrs["run"] in text for t in trials)
    assert (out / f"search_{summary['study']}.png").stat().st_size > 5_000


KILL = ["algo.total_steps=2048", "algo.checkpoint_every=256", "hydra.sweeper.n_trials=4", "hydra.sweeper.n_jobs=1"]


def test_a_killed_search_resumes_to_completion_with_no_trial_trained_twice(tmp_path):
    store = tmp_path / "store"
    args = [sys.executable, "-m", "capcli", "train", *SEARCH, *KILL, f"store.root={store}"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 600
    try:  # kill it hard once two trials are done and the third has a checkpoint of its own
        while time.time() < deadline and proc.poll() is None:
            runs = find_runs(store) if store.exists() else []
            done = [r for r in runs if r.status == "done"]
            partial = [r for r in runs if r.status != "done" and r.latest_checkpoint.exists()]
            if len(done) == 2 and partial:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the search ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    (killed,) = [r for r in find_runs(store) if r.status != "done"]
    study, _ = study_of(store)
    assert sorted(t.state.name for t in study.get_trials()) == ["COMPLETE", "COMPLETE", "RUNNING"]
    finished = {r.name: r.final_checkpoint.stat().st_mtime_ns for r in find_runs(store) if r.status == "done"}

    result = subprocess.run(args, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    study, summary = study_of(store)
    trials = study.get_trials()
    assert [t.state.name for t in trials] == ["COMPLETE"] * 4  # the killed trial was told, not asked again
    runs = find_runs(store)
    assert len(runs) == 4 and {t.user_attrs["run"] for t in trials} == {r.name for r in runs}
    assert all(r.status == "done" for r in runs)
    # the two finished trials were not trained again; the killed one went on from its checkpoint
    assert {n: m for n, m in ((r.name, r.final_checkpoint.stat().st_mtime_ns) for r in runs) if n in finished} \
        == finished
    assert killed.read_run_json()["resumed"] is True
    steps = list(pd.read_csv(killed.progress_csv)[STEP_KEY])
    assert steps == sorted(set(steps)) and steps[-1] == 2048  # one row per update: nothing logged twice
    assert "4 of 4 trials complete" in result.stdout
    assert len(summary["trials"]) == 4


@pytest.mark.parametrize("args, message", [
    (["algo.no_such_key=interval(0.1,0.2)"], "no_such_key"),
    (["seed=range(0,3)"], "a search varies algo.*, arch.* or env.* keys"),
    (["algo.ent_coef=interval(0.01,0.1)", "--objective", "train/no_such_metric"], "no episode metric 'no_such_metric'"),
    (["algo.ent_coef=interval(0.01,0.1)", "--objective", "new-teams"], "give train/METRIC"),
    ([], "needs a search space"),
])
def test_bad_searches_are_refused_before_anything_trains(tmp_path, args, message):
    store = tmp_path / "store"
    result = cli("train", "-m", "hydra/sweeper=optuna", "experiment=smoke", f"store.root={store}", *args)
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert not find_runs(store) if store.exists() else True
    assert not (store / "smoke" / "search").exists()


def test_objective_without_a_search_is_refused(tmp_path):
    result = cli("train", "experiment=smoke", f"store.root={tmp_path}", "--objective", "train/return")
    assert result.exit_code == 2 and "hydra/sweeper=optuna" in result.output


def test_a_search_without_the_extra_says_how_to_install_it(tmp_path):
    code = ("import sys; sys.modules['optuna'] = None; from capcli.cli import app; "
            f"sys.argv = ['capcli', 'train', '-m', 'hydra/sweeper=optuna', 'experiment=smoke', "
            f"'algo.ent_coef=interval(0.01,0.1)', 'store.root={tmp_path}']; app()")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert result.returncode == 2, result.stderr
    assert "pip install 'capcli[tune]'" in result.stderr and "Traceback" not in result.stderr
    assert not any(tmp_path.iterdir())


def test_with_joblib_the_trials_of_a_batch_train_in_parallel(tmp_path):
    store = tmp_path / "store"
    result = cli("train", *SEARCH, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "hydra.sweeper.n_trials=2",
                 "hydra.sweeper.n_jobs=2", f"store.root={store}")
    assert result.exit_code == 0, result.output
    records = [r.read_run_json() for r in find_runs(store)]
    assert len(records) == 2 and all(r["status"] == "done" for r in records)
    pids = {r["pid"] for r in records}
    assert len(pids) == 2 and os.getpid() not in pids  # two worker processes
    a, b = (time.mktime(time.strptime(r[k][:19], "%Y-%m-%dT%H:%M:%S")) for r in records for k in ("started",))
    ends = [time.mktime(time.strptime(r["finished"][:19], "%Y-%m-%dT%H:%M:%S")) for r in records]
    assert a <= ends[1] and b <= ends[0]  # their training overlapped
    assert [t.state.name for t in study_of(store)[0].get_trials()] == ["COMPLETE"] * 2
