"""Hyper-parameter search, hydra/sweeper=optuna (issue 20 §3, issue 30): real Hydra, real Optuna, real tiny runs.

capcli owns the sweeper's config node and its override -> distribution rule, so the tune extra is Optuna alone
(>= 4); a study file written by Optuna 2.10 (tests/data/optuna-2.10.1.db) is upgraded and resumed."""

from __future__ import annotations

import json
import os
import shutil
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


@pytest.mark.parametrize("override, spelled", [
    # what Hydra's Optuna sweeper 1.3 made of each under Optuna 2.10 (its repr then): a study's name and identity
    ("interval(0.1,0.5)", "UniformDistribution(high=0.5, low=0.1)"),
    ("tag(log,interval(0.0001,0.01))", "LogUniformDistribution(high=0.01, low=0.0001)"),
    ("interval(1,10)", "UniformDistribution(high=10.0, low=1.0)"),  # Hydra reads interval bounds as floats
    ("range(0.1,0.5,0.1)", "DiscreteUniformDistribution(high=0.5, low=0.1, q=0.1)"),
    ("range(0,9,2)", "IntUniformDistribution(high=8, low=0, step=2)"),  # high trimmed to the step, as Optuna does
    ("range(1,5)", "IntUniformDistribution(high=5, low=1, step=1)"),  # the sweeper's range includes its stop
    ("choice(32,64,128)", "CategoricalDistribution(choices=(32, 64, 128))"),
    ("32,64", "CategoricalDistribution(choices=(32, 64))"),
    ("choice(a,true,1.5)", "CategoricalDistribution(choices=('a', True, 1.5))"),
])
def test_overrides_become_the_distributions_hydras_sweeper_made(override, spelled):
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from capcli.orchestration.search import described, distribution_of

    dist = distribution_of(OverridesParser.create().parse_override(f"algo.x={override}"))
    assert type(dist).__name__ in ("FloatDistribution", "IntDistribution", "CategoricalDistribution")
    assert described(dist) == spelled


def test_log_intervals_are_sampled_on_a_log_scale_and_bad_spaces_are_one_line(tmp_path):
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from capcli.errors import UserError
    from capcli.orchestration.search import _suggest, distribution_of

    parse = OverridesParser.create().parse_override
    dist = distribution_of(parse("algo.learning_rate=tag(log,interval(0.0001,0.01))"))
    assert dist.log and (dist.low, dist.high) == (0.0001, 0.01)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    values = []
    for _ in range(40):
        trial = study.ask()
        values.append(_suggest(trial, "lr", dist))
        study.tell(trial, 0.0)
    assert sum(v < 0.001 for v in values) > 10  # a uniform draw would put about 4 of 40 below 0.001
    step = distribution_of(parse("arch.hidden=range(32,129,32)"))
    trial = study.ask()
    assert _suggest(trial, "hidden", step) in (32, 64, 96, 128)
    for bad in ("algo.x=tag(log,interval(0.0,1.0))", "algo.x=interval(5.0,1.0)"):
        with pytest.raises(UserError, match="not a search space Optuna accepts"):
            distribution_of(parse(bad))


def test_capclis_sweeper_node_and_its_samplers_instantiate():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    conf = Path(__file__).resolve().parents[1] / "conf" / "hydra" / "sweeper"
    node = OmegaConf.load(conf / "optuna.yaml")
    assert "optuna" in node._target_.lower()  # what marks a search (orchestration.search.is_search)
    assert node.n_trials == 20 and node.direction is None and list(node.defaults) == [{"sampler": "tpe"}]
    for path in sorted((conf / "sampler").glob("*.yaml")):
        sampler = instantiate(OmegaConf.merge(OmegaConf.load(path), {"seed": 3}))
        assert isinstance(sampler, optuna.samplers.BaseSampler), path.name


OLD_STUDY = Path(__file__).resolve().parent / "data" / "optuna-2.10.1.db"
"""Made by ``capcli train -m hydra/sweeper=optuna experiment=smoke env=hsn arch=ca_mlp
'algo.learning_rate=tag(log,interval(0.0001,0.01))' 'arch.hidden=choice(32,64)' hydra.sweeper.sampler.seed=0
hydra.sweeper.n_trials=2 hydra.sweeper.n_jobs=1`` at c0a9779, under optuna 2.10.1, SQLAlchemy 1.4.54 and
hydra-optuna-sweeper 1.3.0: two complete trials of study hsn.ca_mlp.be22b8a8 (schema v2.6.0.a)."""
OLD_SEARCH = ["-m", "hydra/sweeper=optuna", "experiment=smoke", "env=hsn", "arch=ca_mlp",
              "algo.learning_rate=tag(log,interval(0.0001,0.01))", "arch.hidden=choice(32,64)",
              "hydra.sweeper.sampler.seed=0", "hydra.sweeper.n_jobs=1"]


def test_a_study_searched_with_optuna_2_10_is_upgraded_once_and_resumed(tmp_path):
    store = tmp_path / "store"
    folder = store / "smoke" / "search"
    folder.mkdir(parents=True)
    shutil.copy(OLD_STUDY, folder / "optuna.db")
    result = cli("train", *OLD_SEARCH, "hydra.sweeper.n_trials=3", f"store.root={store}")
    assert result.exit_code == 0, result.output
    assert result.output.count("was written by an older Optuna (schema v2.6.0.a)") == 1, result.output
    assert "its 2 trials kept" in result.output and "INFO" not in result.output and "Traceback" not in result.output
    assert (folder / "optuna.db.v2.6.0.a.bak").read_bytes() == OLD_STUDY.read_bytes()
    # the same command found the same study (its name is a digest of what it searches) and went on from 2 to 3
    study, summary = study_of(store)
    assert study.study_name == summary["study"] == "hsn.ca_mlp.be22b8a8"
    trials = study.get_trials()
    assert [t.state.name for t in trials] == ["COMPLETE"] * 3
    assert [round(t.value, 4) for t in trials[:2]] == [-312.7832, -312.4262]  # Optuna 2.10's trials, kept
    assert trials[0].params == {"algo.learning_rate": 0.0012520653814999472, "arch.hidden": 32}
    assert [r.name for r in find_runs(store)] == [trials[2].user_attrs["run"]]  # only the new trial trained
    assert summary["space"]["algo.learning_rate"] == {"distribution": "LogUniformDistribution", "low": 0.0001,
                                                      "high": 0.01, "log": True, "step": None}
    again = cli("train", *OLD_SEARCH, "hydra.sweeper.n_trials=3", f"store.root={store}")
    assert again.exit_code == 0 and "older Optuna" not in again.output and "3 of 3 trials complete" in again.output

    # the report's search section (`report --compare` draws it; here one run only, so nothing to compare by run)
    from capcli.report.search import read_searches, render_search

    (search,), unreadable = read_searches(store, "smoke")
    text = "\n".join(render_search(search, tmp_path))
    assert not unreadable and "## Search `hsn.ca_mlp.be22b8a8`" in text and "3 complete" in text
    assert "loguniform [0.0001, 0.01]" in text and (tmp_path / "search_hsn.ca_mlp.be22b8a8.png").stat().st_size > 5_000
    # and in the formats `report --format` asks for (it was always a 120-dpi PNG)
    from capcli.report import figures_base

    with figures_base.output(("pdf", "svg")):
        text = "\n".join(render_search(search, tmp_path / "vector"))
    assert (tmp_path / "vector" / "search_hsn.ca_mlp.be22b8a8.pdf").read_bytes().startswith(b"%PDF")
    assert "(search_hsn.ca_mlp.be22b8a8.svg)" in text and "(search_hsn.ca_mlp.be22b8a8.pdf)" in text


def test_a_storage_the_user_named_is_not_upgraded_behind_their_back(tmp_path):
    db = tmp_path / "mine.db"
    shutil.copy(OLD_STUDY, db)
    result = cli("train", *OLD_SEARCH, "hydra.sweeper.n_trials=3", f"hydra.sweeper.storage=sqlite:///{db}",
                 f"store.root={tmp_path / 'store'}")
    assert result.exit_code == 2, result.output
    assert f"optuna storage upgrade --storage 'sqlite:///{db}'" in result.output and "Traceback" not in result.output
    assert db.read_bytes() == OLD_STUDY.read_bytes() and not find_runs(tmp_path / "store")
