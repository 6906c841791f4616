"""Fault injection (issue 11): each test reproduces one way capcli could record nonsense, write outside
its store or crash, on real files and real processes, and checks it no longer does.

The store, its files and the walls; test_faults_signals.py (Ctrl-C, SIGTERM), test_faults_identity.py
(identity, links) and test_faults_inputs.py (broken configs and files) hold the rest; faults_common.py builds
the store they all break.
Read-only stores use a read-only bind mount when root (else permissions); full disks use a small tmpfs.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from faults_common import (
    HOLD_EVAL_LOCK,
    SMOKE,
    SPLIT,
    bind_read_only,
    cli,
    evaluate,
    flip_checkpoint_bit,
    flip_episode_bit,
    no_traceback,
    the_run,
    train_in_process,
)
from typer.testing import CliRunner

from capcli.errors import UserError
from capcli.orchestration.config import compose
from capcli.store.runs import RunDir

runner = CliRunner()


@pytest.mark.parametrize("override", ["experiment.name=../../x", "experiment.name=/tmp/capcli-abs",
                                      "experiment.name=a/b/c", "env.name=../../e", "arch.name=../../a",
                                      "experiment.name=.hidden"])
def test_unsafe_names_are_rejected_before_any_file(tmp_path, override):
    root = tmp_path / "deep" / "store"
    result = cli("train", *SMOKE, f"store.root={root}", override)
    assert result.exit_code == 2, result.output
    assert "cannot name a store folder" in result.output
    no_traceback(result)
    assert not (tmp_path / "deep").exists()  # not even the store root or a lock
    assert not Path("/tmp/capcli-abs").exists()


def test_run_dir_refuses_unsafe_parts(tmp_path):
    for parts in (("../x", "hsn", "ca_mlp", 0), ("e", "a/b", "ca_mlp", 0), ("e", "hsn", "..", 0),
                  ("e", "hsn", "ca_mlp", -1)):
        with pytest.raises(ValueError):
            RunDir.of(tmp_path, *parts)


# --- a bad run is never done -----------------------------------------------------------------


@pytest.mark.parametrize("override", [
    "algo.total_steps=-5", "algo.total_steps=0", "seed=-1", "seed=4294967296", "algo.gamma=0", "algo.gamma=1.5",
    "algo.gae_lambda=2", "algo.clip_coef=0", "algo.learning_rate=nan", "algo.learning_rate=inf",
    "algo.learning_rate=0", "algo.ent_coef=nan", "algo.ent_coef=-1", "algo.vf_coef=-0.5", "algo.max_grad_norm=nan",
    "algo.max_grad_norm=0", "env.team_size=0", "algo.num_envs=0",
])
def test_bad_values_fail_at_composition(tmp_path, override):
    with pytest.raises(UserError, match=override.split("=")[0].replace(".", r"\.")):
        compose(["experiment=smoke", f"store.root={tmp_path / 'store'}", override])
    assert not (tmp_path / "store").exists()


def test_bad_values_fail_in_python_too():
    from capcli.orchestration.schema import AlgoConfig, TrainConfig

    with pytest.raises(ValueError, match="seed"):
        TrainConfig(seed=-1)
    with pytest.raises(ValueError, match="algo.total_steps"):
        AlgoConfig(total_steps=-5)


def test_cli_rejects_bad_values_before_the_store_exists(tmp_path):
    root = tmp_path / "store"
    result = cli("train", *SMOKE, f"store.root={root}", "seed=-1")
    assert result.exit_code == 2 and "seed must be" in result.output
    assert not root.exists()


def test_nan_weights_fail_the_run_and_do_not_block_a_valid_config(tmp_path):
    root = tmp_path / "store"
    outcome = train_in_process(root, "algo.learning_rate=1e12")
    run = the_run(root)
    record = run.read_run_json()
    assert outcome["status"] == "failed" and record["status"] == "failed"
    assert "non-finite" in record["error"] and "at step 256" in record["error"] and "weights" in record["error"]
    assert not run.final_checkpoint.exists()
    result = evaluate(root)  # never reaches evaluate
    assert "written" not in result.output
    assert train_in_process(root)["status"] == "done"  # the valid config is not refused


def test_run_json_is_validated(store):
    run = the_run(store)
    good = run.read_run_json()
    for bad in ({"steps": "abc"}, {"status": "dome"}, {"return": "x"}, {"steps": -3}):
        run.run_json_path.write_text(json.dumps({**good, **bad}))
        assert run.status == "corrupt"
        result = cli("runs", "--store", str(store))
        assert result.exit_code == 0, result.output
        assert "corrupt" in result.output
        no_traceback(result)
        outcome = train_in_process(store)  # never resumed over
        assert outcome["status"] == "failed" and "run.json" in outcome["error"]
        assert run.final_checkpoint.exists()


# --- corruption is detected and named --------------------------------------------------------


def test_checkpoint_bit_flip_is_caught_on_evaluate_and_listed(store):
    run = the_run(store)
    assert (run.checkpoints_dir / "final.pt.sha256").is_file()
    flip_checkpoint_bit(run.final_checkpoint)
    result = evaluate(store, "--force")
    assert result.exit_code == 1
    assert str(run.final_checkpoint) in result.output.replace("\n", "").replace("│", "").replace(" ", "") or \
        "final.pt" in result.output
    assert "written" not in result.output
    no_traceback(result)
    assert run.status == "corrupt"
    assert "corrupt" in cli("runs", "--store", str(store)).output


def test_checkpoint_bit_flip_is_caught_on_resume(store):
    run = the_run(store)
    flip_checkpoint_bit(run.latest_checkpoint)
    record = run.read_run_json()
    run.run_json_path.write_text(json.dumps({**record, "status": "running"}))
    outcome = train_in_process(store)
    assert outcome["status"] == "failed"
    assert "latest.pt" in outcome["error"] and "checksum" in outcome["error"]


def test_truncated_final_checkpoint_is_corrupt(store):
    run = the_run(store)
    data = run.final_checkpoint.read_bytes()
    run.final_checkpoint.write_bytes(data[: len(data) // 3])
    listing = cli("runs", "--store", str(store), "--json")
    (row,) = [json.loads(line) for line in listing.output.splitlines() if line.startswith("{")]
    assert row["status"] != "done" and "corrupt" in (row["note"] or "") + row["status"], row
    outcome = train_in_process(store)
    assert outcome["status"] == "failed" and "final.pt" in outcome["error"]
    result = evaluate(store, "--force")
    assert result.exit_code == 1 and "final.pt" in result.output
    no_traceback(result)


def test_episode_file_bit_flip_is_caught_by_the_chunk_crc(store):
    from capcli.report.load import load_store
    from capcli.store.episodes import EpisodeFileError, read_summaries

    run = the_run(store)
    path = run.eval_path(SPLIT)
    flip_episode_bit(path)
    with pytest.raises(EpisodeFileError, match="chunk at byte"):
        read_summaries(path)
    data = load_store(store, "smoke")
    assert data.episodes.empty
    assert any(str(path) in w and "chunk" in w for w in data.warnings)
    result = cli("replay", str(run.path), "--split", SPLIT, "--out", str(store.parent / "ep.png"))
    assert result.exit_code == 2 and "chunk at byte" in result.output
    no_traceback(result)


# --- read-only stores, full disks, files where folders should be -----------------------------


def test_read_only_store_serves_readers(store, tmp_path):
    run = the_run(store)
    record = run.read_run_json()
    run.run_json_path.write_text(json.dumps({**record, "status": "running"}))  # makes readers ask is_locked()
    run.lock_path.touch()
    undo = bind_read_only(store)
    try:
        listing = cli("runs", "--store", str(store))
        assert listing.exit_code == 0, listing.output
        assert "interrupted" in listing.output
        no_traceback(listing)
        result = evaluate(store, "--force")
        no_traceback(result)
        report = cli("report", "--store", str(store))
        assert report.exit_code == 2 and "read-only" in report.output and "--out" in report.output
        no_traceback(report)
        out = tmp_path / "elsewhere"
        report = cli("report", "--store", str(store), "--out", str(out))
        assert report.exit_code == 2 and "not done" in report.output  # the run reads as interrupted
        report = cli("report", "--store", str(store), "--out", str(out), "--allow-unfinished")
        assert report.exit_code == 0, report.output
        assert (out / "REPORT.md").is_file()
    finally:
        undo()


def test_evaluate_in_read_only_store_fails_with_a_message(store):
    undo = bind_read_only(store)
    try:
        result = evaluate(store, "--force")
        assert result.exit_code == 1
        assert "cannot write" in result.output or "Read-only" in result.output or "Permission" in result.output
        no_traceback(result)
    finally:
        undo()


@pytest.fixture
def tiny_tmpfs(tmp_path):
    """A 96 KiB tmpfs, filled to the brim."""
    if os.geteuid() != 0:
        pytest.skip("a full disk needs a small tmpfs, and mounting one needs root")
    mount = tmp_path / "full"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()})")
    try:
        try:
            with open(mount / "filler", "wb") as f:
                while True:
                    f.write(b"\0" * 4096)
                    f.flush()
        except OSError:
            pass
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)


def test_report_on_a_full_disk_leaves_no_partial_folder(store, tiny_tmpfs):
    out = tiny_tmpfs / "report"
    result = cli("report", "--store", str(store), "--out", str(out))
    assert result.exit_code == 2
    assert str(out) in result.output.replace("\n", "") and "No space left" in result.output
    no_traceback(result)
    assert not out.exists()


def test_report_out_pointing_at_a_file(store, tmp_path):
    target = tmp_path / "a_file"
    target.write_text("keep me")
    result = cli("report", "--store", str(store), "--out", str(target))
    assert result.exit_code == 2 and str(target) in result.output.replace("\n", "") and "is a file" in result.output
    no_traceback(result)
    assert target.read_text() == "keep me"


def test_replay_out_in_a_read_only_folder(store, tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    undo = bind_read_only(folder)
    try:
        out = folder / "episode.png"
        result = cli("replay", str(the_run(store).path), "--split", SPLIT, "--out", str(out))
        assert result.exit_code == 2 and str(out) in result.output.replace("\n", "")
        no_traceback(result)
        assert not out.exists()
    finally:
        undo()


def test_train_result_json_on_a_full_disk(tiny_tmpfs):
    result = cli("train", *SMOKE, f"store.root={tiny_tmpfs / 'store'}")
    assert result.exit_code == 1, result.output
    no_traceback(result)
    assert "no run was started" not in result.output
    assert "No space left" in result.output


# --- concurrency and leftovers ---------------------------------------------------------------


def test_evaluate_takes_a_lock_per_run_and_split(store):
    run = the_run(store)
    before = run.eval_path(SPLIT).stat().st_mtime_ns
    holder = subprocess.Popen([sys.executable, "-c", HOLD_EVAL_LOCK, str(run.path), SPLIT], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        result = evaluate(store, "--force")  # a second evaluate of the same split does not do the work
        assert "being evaluated by another process" in result.output
        assert run.eval_path(SPLIT).stat().st_mtime_ns == before
        outcome = train_in_process(store, "force=true")  # cannot pull the files from under the evaluate
        assert outcome["status"] == "locked"
        assert run.final_checkpoint.is_file() and run.eval_path(SPLIT).is_file()
    finally:
        holder.kill()
        holder.wait()


def test_stale_temp_files_of_dead_writers_are_removed(store):
    from capcli.store.atomic import atomic_write_bytes
    from capcli.store.episodes import EpisodeWriter

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = socket.gethostname()
    run = the_run(store)
    dead_ckpt = run.checkpoints_dir / f".latest.pt.{host}~{dead.pid}.abc123.tmp"
    live_ckpt = run.checkpoints_dir / f".latest.pt.{host}~{os.getpid()}.def456.tmp"
    dead_eval = run.eval_dir / f".{SPLIT}.mcap.{host}~{dead.pid}.xyz789.tmp"
    for p in (dead_ckpt, live_ckpt, dead_eval):
        p.write_bytes(b"half a file")
    atomic_write_bytes(run.latest_checkpoint, run.latest_checkpoint.read_bytes())
    assert not dead_ckpt.exists() and live_ckpt.exists()
    with EpisodeWriter(run.eval_dir / f"{SPLIT}.mcap", {"env": "hsn"}):
        pass
    assert not dead_eval.exists()


def test_retried_run_drops_the_old_traceback(tmp_path):
    root = tmp_path / "store"
    run = RunDir.of(root, "smoke", "hsn", "ca_cc_gnn", 0)
    run.path.mkdir(parents=True)
    run.write_status("failed", error="RuntimeError: boom", traceback="Traceback (most recent call last): boom")
    assert train_in_process(root)["status"] == "done"
    record = run.read_run_json()
    assert record["status"] == "done" and "traceback" not in record and record["error"] == ""


def test_stored_config_does_not_leak_the_readers_environment(store, monkeypatch):
    from capcli.store.episodes import read_metadata

    run = the_run(store)
    assert "${" not in run.config_path.read_text()  # stored resolved
    text = run.config_path.read_text().replace("description: tiny budget for plumbing checks",
                                               "description: ${oc.env:CAPCLI_FAULT_SECRET}")
    run.config_path.write_text(text)
    monkeypatch.setenv("CAPCLI_FAULT_SECRET", "hunter2")
    result = evaluate(store, "--force")
    assert result.exit_code == 0, result.output
    meta = read_metadata(run.eval_path(SPLIT))
    assert meta["config"]["experiment"]["description"] == "${oc.env:CAPCLI_FAULT_SECRET}"
    assert b"hunter2" not in run.eval_path(SPLIT).read_bytes()
