"""Fault injection: Ctrl-C and SIGTERM (issue 18), on real processes; resume after them."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faults_common import (
    SPLIT,
    cli,
    flat_text,
    the_run,
    train_in_process,
)
from typer.testing import CliRunner

from capcli.errors import UserError
from capcli.orchestration.config import compose
from capcli.orchestration.sweep import train_run
from capcli.store.runs import RunDir

runner = CliRunner()


# --- Ctrl-C, resume, TensorBoard -------------------------------------------------------------


def _tensorboard_steps(folder: Path) -> list[int]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return [e.step for e in events.Scalars("time/total_timesteps")]


def test_ctrl_c_prints_one_line_then_resume_logs_each_step_once(tmp_path):
    root = tmp_path / "store"
    overrides = ["experiment=smoke", f"store.root={root}", "algo.total_steps=8192", "algo.checkpoint_every=1024"]
    # A shell that starts jobs in the background hands them SIGINT ignored, and Python keeps an
    # ignored SIGINT ignored: give the trainer the default disposition, as a terminal would.
    proc = subprocess.Popen([sys.executable, "-m", "capcli", "train", *overrides], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    run = RunDir.of(root, "smoke", "hsn", "ca_cc_gnn", 0)
    deadline = time.time() + 240  # a loaded 2-core machine takes a while to get there
    while True:  # past a checkpoint, with updates logged after it
        if time.time() > deadline:
            proc.kill()
            pytest.fail("no checkpoint with updates logged after it within 240 s")
        try:
            checkpointed = run.read_run_json().get("steps", 0) if run.latest_checkpoint.exists() else 0
            lines = run.progress_csv.read_text().splitlines() if run.progress_csv.exists() else []
        except (OSError, UserError):
            checkpointed, lines = 0, []
        if checkpointed and len(lines) - 1 > checkpointed // 256:
            break
        if proc.poll() is not None:
            pytest.fail("training finished before it could be interrupted: " + proc.stdout.read())
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, output
    assert "Traceback" not in output and "Exception in thread" not in output, output
    steps = run.read_run_json()["steps"]
    assert steps >= 1024
    assert f"interrupted at step {steps}; run the same command again to resume" in output
    listing = cli("runs", "--store", str(root))
    assert "interrupted" in listing.output and f"{steps:,}" in listing.output
    outcome = train_run(compose(overrides))
    assert outcome["status"] == "done"
    logged = _tensorboard_steps(run.train_dir)
    assert len(logged) == len(set(logged)) == 8192 // 256


# --- preemption: SIGTERM is what clusters send (issue 18) ------------------------------------


def _logged_updates(run: RunDir) -> int:
    try:
        return max(len(run.progress_csv.read_text().splitlines()) - 1, 0)
    except OSError:
        return 0


def _wait_for(predicate, proc: subprocess.Popen, timeout: float = 240.0, what: str = "") -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the process ended (rc {proc.returncode}) before {what}: {out}{err}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail(f"timed out waiting for {what}")


def _popen(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "capcli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _sigterm_lines(err: str) -> list[str]:
    assert "Traceback" not in err and "Exception in thread" not in err, err
    return [line for line in err.splitlines() if "SIGTERM" in line]


def _same_weights(a: Path, b: Path) -> None:
    import torch

    want, got = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
    for key in ("actor", "critic", "target_critic"):
        assert want[key].keys() == got[key].keys()
        assert all(torch.equal(want[key][k], got[key][k]) for k in want[key]), key
    assert torch.equal(want["obs"], got["obs"]) and want["counters"] == got["counters"]


SIGTERM_BUDGET = ["experiment=smoke", "algo.total_steps=4096", f"algo.checkpoint_every={10**9}"]


def test_sigterm_checkpoints_at_the_next_update_then_resumes_bit_for_bit(tmp_path):
    """No periodic checkpoint in the budget: the only one the resume can start from is the SIGTERM one."""
    root, twin = tmp_path / "store", tmp_path / "twin"
    proc = _popen("train", *SIGTERM_BUDGET, f"store.root={root}")
    run = RunDir.of(root, "smoke", "hsn", "ca_cc_gnn", 0)
    _wait_for(lambda: _logged_updates(run) >= 2, proc, what="two logged updates")
    logged_at_signal = _logged_updates(run)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 143, err
    record = run.read_run_json()
    steps = record["steps"]
    assert record["status"] == "interrupted" and run.status == "interrupted"
    assert logged_at_signal * 256 <= steps <= (logged_at_signal + 2) * 256 < 4096  # the next boundary, not the end
    assert _sigterm_lines(err) == [f"stopped by SIGTERM: {run.name} at step {steps:,} (status interrupted); run the "
                                   "same command again to resume"]
    import torch

    ckpt = torch.load(run.latest_checkpoint, weights_only=True)
    assert ckpt["counters"]["steps"] == ckpt["identity"]["steps"] == steps
    assert not run.final_checkpoint.exists()
    listing = cli("runs", "--store", str(root))
    assert "interrupted" in listing.output and f"resumesfromitscheckpoint(step{steps:,})" in flat_text(listing.output)
    assert train_run(compose([*SIGTERM_BUDGET, f"store.root={root}"]))["status"] == "done"
    assert run.read_run_json()["resumed"] is True
    assert train_run(compose([*SIGTERM_BUDGET, f"store.root={twin}"]))["status"] == "done"
    _same_weights(RunDir.of(twin, "smoke", "hsn", "ca_cc_gnn", 0).final_checkpoint, run.final_checkpoint)
    logged = _tensorboard_steps(run.train_dir)
    assert len(logged) == len(set(logged)) == 4096 // 256


def test_runs_never_claims_a_checkpoint_that_does_not_exist(tmp_path):
    root = tmp_path / "store"
    run = RunDir.of(root, "smoke", "hsn", "ca_cc_gnn", 0)
    run.path.mkdir(parents=True)
    run.write_status("running", steps=0)  # a trainer killed before its first checkpoint
    listing = cli("runs", "--store", str(root))
    assert listing.exit_code == 0 and "interrupted" in listing.output
    assert "resumes" not in listing.output and "nocheckpointyet" in flat_text(listing.output)


def test_every_preset_checkpoints_well_within_its_budget():
    from capcli.orchestration.config import group_options
    from capcli.ppo.train import CHECKPOINT_MAX_INTERVAL_S

    assert CHECKPOINT_MAX_INTERVAL_S <= 300  # whatever checkpoint_every says, SIGKILL loses at most 5 minutes
    for name in group_options("experiment"):
        algo = compose([f"experiment={name}"]).algo
        assert algo.checkpoint_every * 5 <= algo.total_steps or name == "smoke", (name, algo.checkpoint_every)
    default = compose(["experiment=default"]).algo
    assert default.checkpoint_every <= default.total_steps // 10


def test_when_checkpoints_are_written_changes_nothing(tmp_path, monkeypatch):
    """checkpoint_every is incidental: a done run is not refused for it, and any checkpoint cadence (even one
    written at every update by the wall-clock bound) trains the same weights."""
    ppo_train = sys.modules["capcli.ppo.train"]
    a, b = tmp_path / "a", tmp_path / "b"
    assert train_in_process(a)["status"] == "done"
    monkeypatch.setattr(ppo_train, "CHECKPOINT_MAX_INTERVAL_S", 0.0)
    assert train_in_process(b, f"algo.checkpoint_every={10**9}")["status"] == "done"
    _same_weights(the_run(a).final_checkpoint, the_run(b).final_checkpoint)
    again = train_in_process(a, "algo.checkpoint_every=256")
    assert again["status"] == "skipped", again


def test_sigterm_during_evaluate_leaves_no_partial_file(store):
    run = the_run(store)
    path = run.eval_path(SPLIT)
    before = path.read_bytes()
    proc = _popen("evaluate", "--store", str(store), "--split", SPLIT, "--teams", "60", "--episodes", "10",
                  "--scene", "all", "--force")
    _wait_for(lambda: any(run.eval_dir.glob(f".{SPLIT}.mcap.*.tmp")), proc, what="the temporary episode file")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 143, err
    assert _sigterm_lines(err) == ["stopped by SIGTERM; the episode file being written was removed (finished ones "
                                   "are kept); run the same command again to finish"]
    assert not list(run.eval_dir.glob("*.tmp"))
    assert path.read_bytes() == before


def test_sigterm_during_report_leaves_the_old_report_whole(store, tmp_path):
    out = tmp_path / "report"
    assert cli("report", "--store", str(store), "--out", str(out)).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = _popen("report", "--store", str(store), "--out", str(out))
    building = lambda: [p for p in tmp_path.glob(".report.building-*") if any(p.iterdir())]  # noqa: E731
    _wait_for(lambda: bool(building()), proc, what="the report's first file")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 143, err
    assert _sigterm_lines(err) == ["stopped by SIGTERM; no report was written (the --out folder is as it was); run "
                                   "the same command again"]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report", "store"]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.slow
def test_sigterm_to_a_joblib_sweep_stops_its_workers_with_checkpoints(tmp_path):
    root = tmp_path / "store"
    sweep = ["-m", "experiment=smoke", "seed=0,1", "algo.total_steps=16384", f"algo.checkpoint_every={10**9}",
             "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", f"store.root={root}"]
    proc = _popen("train", *sweep)
    runs = [RunDir.of(root, "smoke", "hsn", "ca_cc_gnn", seed) for seed in (0, 1)]
    _wait_for(lambda: all(_logged_updates(r) >= 1 for r in runs), proc, timeout=180, what="both runs training")
    workers = [r.read_run_json()["pid"] for r in runs]
    assert proc.pid not in workers
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    (line,) = _sigterm_lines(err)
    assert line.startswith("stopped by SIGTERM: 2 run(s) left interrupted (")
    deadline = time.time() + 30
    while any(_alive(pid) for pid in workers) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in workers), "a loky worker outlived its sweep"
    for run in runs:
        record = run.read_run_json()
        assert record["status"] == "interrupted" and 0 < record["steps"] < 16384, record
        assert f"{run.name} at step {record['steps']:,}" in line
        assert run.latest_checkpoint.is_file() and not run.is_locked()
    again = subprocess.run([sys.executable, "-m", "capcli", "train", *sweep], capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert all(r.status == "done" and r.read_run_json()["resumed"] for r in runs)



# --- Ctrl-C during report (issue 18 §4) -------------------------------------------------------


def test_ctrl_c_during_report_is_exit_130_and_one_line(store, tmp_path):
    out = tmp_path / "report"
    proc = subprocess.Popen([sys.executable, "-m", "capcli", "report", "--store", str(store), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    building = lambda: [p for p in tmp_path.glob(".report.building-*") if any(p.iterdir())]  # noqa: E731
    _wait_for(lambda: bool(building()), proc, timeout=900, what="the report's first file")  # a loaded machine
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Error" not in err, err  # ("ValueError: Invalid bounding box")
    assert [line for line in err.splitlines() if "interrupted" in line] == [
        "interrupted; no report was written (the --out folder is as it was); run the same command again"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def _sigterm_inside(monkeypatch, module_function: str, after: bool = True) -> None:
    """Make ``module_function`` deliver a real SIGTERM to this process as it returns (``after``) or as it
    starts: the moment a signal is most likely to land when a sender waits for a temporary file to appear."""
    import importlib
    import os

    from capcli import stopping

    monkeypatch.setattr(stopping, "_signals", [])  # a process sees its first signal once; each test is one
    module_name, name = module_function.rsplit(".", 1)
    module = importlib.import_module(module_name)
    real = getattr(module, name)

    def with_signal(*args, **kwargs):
        if not after:
            os.kill(os.getpid(), signal.SIGTERM)
        result = real(*args, **kwargs)
        if after:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)  # the handler runs here, before the caller has the temporary file's name
        return result

    monkeypatch.setattr(module, name, with_signal)


@pytest.mark.parametrize("landing", ["tempfile.mkstemp", "capcli.store.episodes.write.publish"])
def test_a_sigterm_at_any_point_of_an_episode_file_leaves_no_temporary_file(tmp_path, monkeypatch, landing):
    """CI once found a `.new-teams.mcap.<host>~<pid>.*.tmp` left by a SIGTERM sent as soon as the file
    appeared: the signal landed between mkstemp and the writer keeping the name."""
    from capcli import stopping
    from capcli.store.episodes import EpisodeWriter, read_summaries

    path = tmp_path / "eval" / "new-teams.mcap"
    _sigterm_inside(monkeypatch, landing)
    with stopping.raising(), pytest.raises(stopping.Terminated):
        with EpisodeWriter(path, {"env": "hsn"}) as writer:
            writer.write_batch([{"steps": 0}])
    assert not list(path.parent.glob("*.tmp"))
    if landing.endswith("publish"):  # a signal after the file was finished keeps it, whole
        assert read_summaries(path) == [{"steps": 0, "episode_index": 0, "log_time_start": 0, "log_time_end": 0}]
    else:
        assert not path.exists()


def test_a_sigterm_inside_mkstemp_leaves_no_temporary_file_of_an_atomic_write(tmp_path, monkeypatch):
    from capcli import stopping
    from capcli.store.atomic import atomic_write_bytes

    target = tmp_path / "run.json"
    target.write_bytes(b"old")
    _sigterm_inside(monkeypatch, "tempfile.mkstemp")
    with stopping.raising(), pytest.raises(stopping.Terminated):
        atomic_write_bytes(target, b"new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.json"] and target.read_bytes() == b"old"
