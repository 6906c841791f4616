"""``capcli train``: real Hydra composition, real launchers, real (tiny) training runs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from capcli.cli import app
from capcli.store.runs import RunDir, find_runs

runner = CliRunner()
SMOKE = ["experiment=smoke"]


def train(store: Path, *overrides: str, force: bool = False):
    args = ["train", *SMOKE, f"store.root={store}", *overrides] + (["--force"] if force else [])
    return runner.invoke(app, args)


def _statuses(output: str) -> list[str]:
    """The status column of a piped closing table's rows (plain columns: run, status, steps, ...), sorted."""
    return sorted(line.split()[1] for line in output.splitlines() if line.startswith("smoke/"))


def actor_weights(run: RunDir) -> dict[str, torch.Tensor]:
    return torch.load(run.final_checkpoint, weights_only=True)["actor"]


def assert_complete(run: RunDir) -> None:
    assert run.status == "done", run.read_run_json()
    assert run.config_path.is_file()
    assert run.final_checkpoint.is_file()
    assert (run.train_dir / "progress.csv").stat().st_size > 0
    record = run.read_run_json()
    assert record["steps"] >= 1024 and record["torch"] and record["git_rev"]


def test_single_run_creates_a_complete_run(store, tmp_path, monkeypatch):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)  # where Hydra would put outputs/ or multirun/ if it escaped the store
    result = train(store)
    assert result.exit_code == 0, result.output
    (run,) = find_runs(store)
    assert run.name == "smoke/hsn/ca_cc_gnn/seed_0"
    assert_complete(run)
    assert "done" in result.output
    # nothing of the run lands outside the store
    assert not (cwd / "outputs").exists() and not (cwd / "multirun").exists() and not any(cwd.iterdir())


def test_sweep_creates_every_combination_and_rerun_skips(store):
    result = train(store, "env=hsn,hmt", "arch=ca_mlp,id_gnn")
    assert result.exit_code == 0, result.output
    runs = find_runs(store)
    assert sorted(r.name for r in runs) == sorted(
        f"smoke/{e}/{a}/seed_0" for e in ("hsn", "hmt") for a in ("ca_mlp", "id_gnn"))
    for run in runs:
        assert_complete(run)
    before = {r.name: r.final_checkpoint.stat().st_mtime_ns for r in runs}
    logs = {r.name: (r.progress_csv.stat().st_mtime_ns, r.progress_csv.read_bytes()) for r in runs}
    earlier = set((store / ".hydra").iterdir())
    again = train(store, "env=hsn,hmt", "arch=ca_mlp,id_gnn")
    assert again.exit_code == 0, again.output
    # through a pipe the closing table is plain columns: run, status, ...
    assert _statuses(again.output) == ["skipped"] * 4
    assert not set("│┃━─┏┗╇┡└┘") & set(again.output), again.output
    # decided before the launcher: the re-run's Hydra folder holds no job (no job folder, no result.json)
    (latest,) = set((store / ".hydra").iterdir()) - earlier
    assert not list(latest.glob("**/result.json")) and not list(latest.glob("**/.hydra"))
    # no training happened: no checkpoint rewritten, no log row added
    assert {r.name: r.final_checkpoint.stat().st_mtime_ns for r in runs} == before
    assert {r.name: (r.progress_csv.stat().st_mtime_ns, r.progress_csv.read_bytes()) for r in runs} == logs


def test_force_retrains(store):
    assert train(store).exit_code == 0
    (run,) = find_runs(store)
    first = run.final_checkpoint.stat().st_mtime_ns
    result = train(store, force=True)
    assert result.exit_code == 0, result.output
    assert run.final_checkpoint.stat().st_mtime_ns != first
    assert_complete(run)


def test_failing_job_leaves_others_done_and_exits_nonzero(store):
    # seed 1 cannot write its checkpoints (a file sits where its folder should be): a real
    # failure inside one job of the sweep
    blocker = store / "smoke/hsn/ca_cc_gnn/seed_1/checkpoints"
    blocker.parent.mkdir(parents=True)
    blocker.write_text("in the way")
    result = train(store, "seed=0,1,2")
    assert result.exit_code == 1, result.output
    status = {r.seed: r.status for r in find_runs(store)}
    assert status == {0: "done", 1: "failed", 2: "done"}
    assert "failed" in result.output
    assert RunDir(store / "smoke/hsn/ca_cc_gnn/seed_1").read_run_json()["error"]


def test_failing_seed_among_good_ones(store):
    result = train(store, "seed=0,1", "algo.learning_rate=1e12")  # passes the schema, diverges in training
    assert result.exit_code == 1
    assert all(r.status == "failed" for r in find_runs(store))
    record = find_runs(store)[0].read_run_json()
    assert "non-finite" in record["error"] and "learning_rate" in record["error"]
    good = train(store, "seed=2")
    assert good.exit_code == 0
    assert RunDir(store / "smoke/hsn/ca_cc_gnn/seed_2").status == "done"


@pytest.mark.parametrize(
    "override, needle",
    [("env=nope", "env"), ("arch=transformer", "arch"), ("experiment=huge", "experiment"),
     ("algo.lerning_rate=1e-3", "lerning_rate"), ("seed=abc", "abc"), ("algo.total_steps=many", "many"),
     ("env=", "env"), ("hydra/launcher=nope", "hydra/launcher")],
)
def test_bad_overrides_give_one_message_and_no_traceback(store, override, needle):
    result = runner.invoke(app, ["train", f"store.root={store}", override])
    assert result.exit_code != 0
    text = result.output
    assert "Traceback" not in text
    assert needle in text
    assert "valid group options" in text
    assert not find_runs(store)


def test_cfg_prints_the_resolved_job_config():
    result = runner.invoke(app, ["train", "--cfg", "job", "experiment=paper", "env=hmt"])
    assert result.exit_code == 0, result.output
    assert "total_steps: 40000000" in result.output and "advantage: nstep" in result.output
    bad = runner.invoke(app, ["train", "--cfg", "everything"])
    assert bad.exit_code == 2 and "job, hydra or all" in bad.output


def test_store_that_is_a_file(tmp_path):
    file_store = tmp_path / "afile"
    file_store.write_text("x")
    result = runner.invoke(app, ["train", *SMOKE, f"store.root={file_store}"])
    assert result.exit_code == 2 and "is a file" in result.output and "Traceback" not in result.output


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write into a mode-0500 folder: no unwritable store to test")
def test_store_that_is_unwritable(tmp_path):
    locked = tmp_path / "ro"
    locked.mkdir(mode=0o500)
    result = runner.invoke(app, ["train", *SMOKE, f"store.root={locked}"])
    assert result.exit_code == 2 and "not writable" in result.output


def test_corrupt_run_json_is_reported_not_retrained(store):
    assert train(store).exit_code == 0
    (run,) = find_runs(store)
    run.run_json_path.write_text("{not json")
    weights = actor_weights(run)
    result = train(store)
    assert result.exit_code == 1
    assert "run.json" in result.output and "--force" in result.output
    assert run.status == "corrupt"
    assert all(torch.equal(weights[k], v) for k, v in actor_weights(run).items())
    assert train(store, force=True).exit_code == 0
    assert run.status == "done"


def test_corrupt_checkpoint_fails_the_run_with_its_reason(store):
    assert train(store, "algo.total_steps=2048").exit_code == 0
    (run,) = find_runs(store)
    record = run.read_run_json()
    record["status"] = "running"  # as if killed mid-run
    run.run_json_path.write_text(json.dumps(record))
    run.latest_checkpoint.write_bytes(b"garbage")
    result = train(store, "algo.total_steps=2048")
    assert result.exit_code == 1
    assert run.status == "failed"
    assert "latest.pt" in run.read_run_json()["error"]


def test_changed_config_is_refused(store):
    assert train(store).exit_code == 0
    result = train(store, "algo.ent_coef=0.05")
    assert result.exit_code == 1
    assert "different config" in result.output and "ent_coef" in result.output


def test_runs_table(store):
    assert train(store, "seed=0,1").exit_code == 0
    result = runner.invoke(app, ["runs", "--store", str(store)])
    assert result.exit_code == 0
    assert result.output.count("done") == 2 and "ca_cc_gnn" in result.output
    missing = runner.invoke(app, ["runs", "--store", str(store / "nope")])
    assert missing.exit_code == 2 and "no store" in missing.output


def _cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "capcli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


KILL_BUDGET = ["algo.total_steps=8192", "algo.checkpoint_every=1024"]


@pytest.mark.slow
def test_sigkill_then_rerun_matches_uninterrupted(tmp_path):
    ref_store, kill_store = tmp_path / "ref", tmp_path / "kill"
    ref = _cli("train", *SMOKE, *KILL_BUDGET, f"store.root={ref_store}")
    assert ref.wait(timeout=300) == 0, ref.stdout.read()
    victim = _cli("train", *SMOKE, *KILL_BUDGET, f"store.root={kill_store}")
    run = RunDir(kill_store / "smoke/hsn/ca_cc_gnn/seed_0")
    deadline = time.time() + 120
    while not run.latest_checkpoint.exists() and time.time() < deadline and victim.poll() is None:
        time.sleep(0.02)
    assert victim.poll() is None, "training finished before it could be killed; raise the budget"
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    assert run.status == "interrupted"
    assert not run.final_checkpoint.exists()
    resumed = _cli("train", *SMOKE, *KILL_BUDGET, f"store.root={kill_store}")
    out = resumed.communicate(timeout=300)[0]
    assert resumed.returncode == 0, out
    assert run.read_run_json()["resumed"] is True
    want = actor_weights(RunDir(ref_store / "smoke/hsn/ca_cc_gnn/seed_0"))
    got = actor_weights(run)
    assert want.keys() == got.keys()
    assert all(torch.equal(want[k], got[k]) for k in want)


@pytest.mark.slow
def test_concurrent_trains_on_one_run_do_not_corrupt_it(tmp_path):
    store = tmp_path / "s"
    procs = [_cli("train", *SMOKE, "algo.total_steps=4096", f"store.root={store}") for _ in range(2)]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    codes = sorted(p.returncode for p in procs)
    (run,) = find_runs(store)
    assert run.status == "done"
    torch.load(run.final_checkpoint, weights_only=True)
    joined = "\n".join(outputs)
    # either the second waited its turn and skipped the finished run, or it was refused by the lock
    waited = _statuses(joined) == ["done", "skipped"] and codes == [0, 0]
    assert ("being trained by" in joined and codes == [0, 1]) or waited


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_launchers_run_a_two_job_sweep(tmp_path, launcher):
    store = tmp_path / "s"
    extra = ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else ["hydra.launcher.timeout_min=5"]
    proc = _cli("train", *SMOKE, "seed=0,1", f"hydra/launcher={launcher}", *extra, f"store.root={store}")
    out = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, out
    runs = find_runs(store)
    assert [r.seed for r in runs] == [0, 1]
    for run in runs:
        assert_complete(run)
