"""Fault injection (issue 11): each test reproduces one way capcli could record nonsense, write outside
its store or crash, on real files and real processes, and checks it no longer does.

A trained-and-evaluated smoke run is built once per module and copied into each test's folder.
Read-only stores use a read-only bind mount when root (else permissions); full disks use a small tmpfs.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.errors import UserError
from capcli.orchestration.config import compose
from capcli.orchestration.sweep import train_run
from capcli.store.runs import RunDir, find_runs

runner = CliRunner()
SMOKE = ["experiment=smoke", "hydra/job_logging=none", "hydra/hydra_logging=none"]
SPLIT = "new-teams"
EVAL_ARGS = ["--split", SPLIT, "--teams", "2", "--episodes", "2", "--sizes", "4"]


def cli(*args: str):
    return runner.invoke(app, list(args))


def train_in_process(root: Path, *overrides: str) -> dict:
    return train_run(compose(["experiment=smoke", f"store.root={root}", *overrides]))


def evaluate(root: Path, *extra: str):
    return cli("evaluate", "--store", str(root), *EVAL_ARGS, *extra)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A store with one done, evaluated smoke run (built once)."""
    root = tmp_path_factory.mktemp("trained") / "store"
    assert train_in_process(root)["status"] == "done"
    result = evaluate(root)
    assert result.exit_code == 0, result.output
    return root


@pytest.fixture
def store(trained, tmp_path) -> Path:
    root = tmp_path / "store"
    shutil.copytree(trained, root)
    return root


def the_run(root: Path) -> RunDir:
    (run,) = find_runs(root)
    return run


def flip_checkpoint_bit(path: Path) -> int:
    """Flip an exponent bit of the output head's bias (storage data/9) in a real checkpoint; returns the offset."""
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if i.filename.endswith("/data/9"))
    raw = bytearray(path.read_bytes())
    name_len = int.from_bytes(raw[info.header_offset + 26:info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28:info.header_offset + 30], "little")
    offset = info.header_offset + 30 + name_len + extra_len + 3
    raw[offset] ^= 0x40
    path.write_bytes(bytes(raw))
    return offset


def flip_episode_bit(path: Path) -> int:
    """Flip bit 0 of the byte 70 bytes into the compressed data of the ``/episode`` chunk; returns the offset."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ids = {c.id for c in summary.channels.values() if c.topic == "/episode"}
    index = next(i for i in summary.chunk_indexes if not ids.isdisjoint(i.message_index_offsets))
    # opcode, length, start, end, uncompressed size, crc, compression string, records length
    offset = index.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(index.compression) + 8 + 70
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x01
    path.write_bytes(bytes(raw))
    return offset


def no_traceback(result) -> None:
    assert "Traceback" not in result.output, result.output


# --- nothing outside the store ---------------------------------------------------------------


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
    listing = cli("runs", "--store", str(store))
    assert "corrupt" in listing.output and "done" not in listing.output.split("note")[-1].split("│")[5]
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


def _bind_read_only(path: Path):
    """Make ``path`` read-only: a read-only bind mount when root, else permissions. Returns an undo function."""
    if os.geteuid() == 0:
        try:
            subprocess.run(["mount", "--bind", str(path), str(path)], check=True, capture_output=True)
        except (OSError, subprocess.CalledProcessError) as err:
            pytest.skip(f"root, but cannot bind-mount here ({err}); a read-only store cannot be made")
        try:
            subprocess.run(["mount", "-o", "remount,ro,bind", str(path)], check=True, capture_output=True)
        except subprocess.CalledProcessError as err:
            subprocess.run(["umount", str(path)], check=False)
            pytest.skip(f"cannot remount read-only ({err.stderr!r})")
        return lambda: subprocess.run(["umount", str(path)], check=False)
    modes = {}
    for p in [path, *path.rglob("*")]:
        modes[p] = p.stat().st_mode
        p.chmod(modes[p] & ~0o222)
    return lambda: [p.chmod(m) for p, m in modes.items()]


def test_read_only_store_serves_readers(store, tmp_path):
    run = the_run(store)
    record = run.read_run_json()
    run.run_json_path.write_text(json.dumps({**record, "status": "running"}))  # makes readers ask is_locked()
    run.lock_path.touch()
    undo = _bind_read_only(store)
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
    undo = _bind_read_only(store)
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
    undo = _bind_read_only(folder)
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


HOLD_EVAL_LOCK = """
import sys, time
from capcli.store.runs import RunDir
with RunDir(__import__('pathlib').Path(sys.argv[1])).eval_lock(sys.argv[2]):
    print('held', flush=True)
    time.sleep(60)
"""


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
    deadline = time.time() + 60
    while time.time() < deadline:  # past a checkpoint, with updates logged after it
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


def _flat(text: str) -> str:
    """Table output without its borders and wrapping."""
    return "".join(ch for ch in text if not ch.isspace() and ch not in "│┃")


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
    assert "interrupted" in listing.output and f"resumesfromitscheckpoint(step{steps:,})" in _flat(listing.output)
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
    assert "resumes" not in listing.output and "nocheckpointyet" in _flat(listing.output)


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


# --- identity: what a file says it is must match where it is (issue 18) ----------------------


def _copy_run(run: RunDir, root: Path, experiment: str, env: str, arch: str, seed: int) -> RunDir:
    other = RunDir.of(root, experiment, env, arch, seed)
    shutil.copytree(run.path, other.path)
    (other.path / ".lock").unlink(missing_ok=True)
    return other


def _put_checkpoint(source: Path, target: Path) -> None:
    """Copy a checkpoint and its sidecar, as a user would."""
    from capcli.store.checksum import sidecar

    shutil.copy2(source, target)
    shutil.copy2(sidecar(source), sidecar(target))


def test_a_checkpoint_carries_its_runs_identity(store):
    import torch

    from capcli.store.identity import config_digest

    run = the_run(store)
    ckpt = torch.load(run.final_checkpoint, weights_only=True)
    assert ckpt["identity"] == {"experiment": "smoke", "env": "hsn", "arch": "ca_cc_gnn", "seed": 0, "steps": 1024,
                                "config_sha256": config_digest(run.config())}
    assert all(isinstance(v, (str, int)) for v in ckpt["identity"].values())


def test_evaluate_refuses_a_run_folder_copied_under_another_arch(store):
    """The whole CA+CC(GNN) folder copied to ca_mlp/: never evaluated and labelled CA(MLP)."""
    fake = _copy_run(the_run(store), store, "smoke", "hsn", "ca_mlp", 0)
    fake.eval_path(SPLIT).unlink()
    result = evaluate(store, "--arch", "ca_mlp")
    assert result.exit_code == 1, result.output
    flat = _flat(result.output)
    assert "smoke/hsn/ca_cc_gnn/seed_0" in flat and "smoke/hsn/ca_mlp/seed_0" in flat and "differinarch" in flat
    assert "written" not in result.output
    no_traceback(result)
    assert not fake.eval_path(SPLIT).exists()


def test_evaluate_refuses_another_runs_checkpoint_with_its_sidecar(store, tmp_path):
    """A 2048-step seed-5 checkpoint (and its sidecar) copied over a 1024-step seed-0 one."""
    other_root = tmp_path / "other"
    assert train_in_process(other_root, "seed=5", "algo.total_steps=2048")["status"] == "done"
    other = the_run(other_root)
    run = the_run(store)
    before = run.eval_path(SPLIT).read_bytes()
    _put_checkpoint(other.final_checkpoint, run.final_checkpoint)
    result = evaluate(store, "--force")
    assert result.exit_code == 1, result.output
    flat = _flat(result.output)
    assert "smoke/hsn/ca_cc_gnn/seed_5(2,048steps" in flat and "smoke/hsn/ca_cc_gnn/seed_0(1,024steps" in flat
    assert "differinseed,steps,config_sha256" in flat
    no_traceback(result)
    assert run.eval_path(SPLIT).read_bytes() == before


def test_resume_refuses_another_runs_checkpoint(store, tmp_path):
    other_root = tmp_path / "other"
    assert train_in_process(other_root, "seed=5", "algo.total_steps=512")["status"] == "done"
    run = the_run(store)
    run.final_checkpoint.unlink()
    run.write_status("running", steps=512)  # a run interrupted at its first checkpoint
    _put_checkpoint(the_run(other_root).latest_checkpoint, run.latest_checkpoint)
    copied = run.latest_checkpoint.read_bytes()
    outcome = train_in_process(store)
    assert outcome["status"] == "failed"
    assert "seed_5" in outcome["error"] and "seed_0" in outcome["error"] and "differ in seed" in outcome["error"]
    assert run.latest_checkpoint.read_bytes() == copied and not run.final_checkpoint.exists()


def test_a_missing_sidecar_is_a_refusal_not_a_weaker_check(store):
    from capcli.store.checksum import sidecar

    run = the_run(store)
    sidecar(run.final_checkpoint).unlink()
    result = evaluate(store, "--force")
    assert result.exit_code == 1 and "written" not in result.output
    assert "nochecksumfilefinal.pt.sha256" in _flat(result.output)
    no_traceback(result)
    assert run.status == "corrupt" and "corrupt" in cli("runs", "--store", str(store)).output
    sidecar(run.latest_checkpoint).unlink()
    run.write_status("running", steps=512)
    run.final_checkpoint.unlink()
    outcome = train_in_process(store)
    assert outcome["status"] == "failed" and "no checksum file latest.pt.sha256" in outcome["error"]


def test_an_episode_file_carries_its_run_and_checkpoint(store):
    from capcli.store.episodes import read_metadata
    from capcli.store.identity import config_digest, episode_file_problem, file_sha256

    run = the_run(store)
    meta = read_metadata(run.eval_path(SPLIT))
    assert {k: meta[k] for k in ("experiment", "env", "arch", "seed")} == {
        "experiment": "smoke", "env": "hsn", "arch": "ca_cc_gnn", "seed": 0}
    assert meta["checkpoint_sha256"] == file_sha256(run.final_checkpoint)
    assert meta["checkpoint_steps"] == 1024 and meta["config_sha256"] == config_digest(run.config())
    assert episode_file_problem(run.path, meta) is None


def test_an_episode_file_in_another_runs_folder_is_flagged(store):
    from capcli.store.episodes import read_metadata
    from capcli.store.identity import episode_file_problem

    run = the_run(store)
    other = _copy_run(run, store, "smoke", "hsn", "ca_cc_gnn", 1)
    meta = read_metadata(other.eval_path(SPLIT))
    problem = episode_file_problem(other.path, meta)
    assert problem is not None and "seed_0" in problem and "smoke/hsn/ca_cc_gnn/seed_1" in problem
    assert "differ in seed" in problem
    elsewhere = _copy_run(run, store, "smoke", "hsn", "ca_mlp", 0)
    assert "differ in arch" in episode_file_problem(elsewhere.path, read_metadata(elsewhere.eval_path(SPLIT)))
    old_style = {k: v for k, v in meta.items() if k not in ("checkpoint_sha256", "checkpoint_steps", "config_sha256")}
    assert "no checkpoint digest" in episode_file_problem(run.path, old_style)


def test_old_episodes_never_pass_as_a_retrained_models(store, tmp_path):
    """train --force with another learning rate; the old episode file put back (as a symlinked eval/ kept it):
    flagged for the report, and evaluate re-evaluates it instead of keeping it."""
    from capcli.store.episodes import read_metadata
    from capcli.store.identity import episode_file_problem, file_sha256

    run = the_run(store)
    saved = tmp_path / "old.mcap"
    shutil.copy2(run.eval_path(SPLIT), saved)
    assert train_in_process(store, "force=true", "algo.learning_rate=0.002")["status"] == "done"
    assert not run.eval_path(SPLIT).exists()
    run.eval_dir.mkdir(exist_ok=True)
    shutil.copy2(saved, run.eval_path(SPLIT))
    problem = episode_file_problem(run.path, read_metadata(run.eval_path(SPLIT)))
    assert problem is not None and "retrained" in problem
    result = evaluate(store)
    assert result.exit_code == 0, result.output
    assert f"re-evaluate {run.name}" in result.output and "keep" not in result.output
    meta = read_metadata(run.eval_path(SPLIT))
    assert meta["checkpoint_sha256"] == file_sha256(run.final_checkpoint)
    assert meta["config"]["algo"]["learning_rate"] == 0.002
    assert episode_file_problem(run.path, meta) is None
    kept = evaluate(store)
    assert "keep" in kept.output and f"re-evaluate {run.name}" not in kept.output


def test_config_digest_ignores_only_what_cannot_change_a_result():
    from capcli.store.identity import config_digest

    base = compose(["experiment=smoke"])
    config = json.loads(json.dumps(dataclasses.asdict(base)))
    same = json.loads(json.dumps(config))
    same.update(device="cuda", torch_threads=4, force=True, store={"root": "/elsewhere"})
    same["algo"]["checkpoint_every"] = 7
    same["experiment"]["description"] = "renamed"
    same["env"]["paper_total_steps"] = float(same["env"]["paper_total_steps"])  # YAML may spell it 2.0e7
    assert config_digest(same) == config_digest(config)
    for path, value in (("algo.learning_rate", 0.002), ("seed", 1), ("env.variant", "reference"),
                        ("experiment.name", "other"), ("experiment.revision", "abc")):
        changed = json.loads(json.dumps(config))
        *groups, key = path.split(".")
        (changed[groups[0]] if groups else changed)[key] = value
        assert config_digest(changed) != config_digest(config), path


# --- symlinks: the store's walls hold against links (issue 18) -------------------------------


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _link_out(path: Path, outside: Path) -> Path:
    """Move ``path`` to ``outside`` and leave a symbolic link to it in its place."""
    shutil.move(str(path), str(outside))
    path.symlink_to(outside, target_is_directory=True)
    return outside


def test_a_run_folder_linked_outside_the_store_is_left_alone(store, tmp_path):
    run = the_run(store)
    outside = _link_out(run.path, tmp_path / "outside")
    before = _files(outside)
    result = evaluate(store, "--force")
    assert result.exit_code == 1, result.output
    assert "symboliclink" in _flat(result.output) and str(run.path) in _flat(result.output)
    no_traceback(result)
    outcome = train_in_process(store, "force=true")
    assert outcome["status"] == "failed" and f"{run.path} is a symbolic link" in outcome["error"]
    assert _files(outside) == before and not list(outside.glob("eval/.*.tmp"))


@pytest.mark.parametrize("sub", ["checkpoints", "eval"])
def test_force_never_retrains_over_a_linked_subfolder(store, tmp_path, sub):
    """checkpoints/ linked: --force used to fail to clear it silently and resume the old weights under the new
    config; eval/ linked: the old episodes survived and were kept as the new model's."""
    run = the_run(store)
    outside = _link_out(run.path / sub, tmp_path / f"old-{sub}")
    before = _files(outside)
    config_before = run.config_path.read_text()
    outcome = train_in_process(store, "force=true", "algo.learning_rate=0.002")
    assert outcome["status"] == "failed", outcome
    assert f"{run.path / sub} is a symbolic link (to {outside})" in outcome["error"]
    assert _files(outside) == before and run.config_path.read_text() == config_before
    result = evaluate(store)
    assert result.exit_code == 1 and "keep" not in result.output and "symboliclink" in _flat(result.output)


def test_force_reports_what_it_could_not_clear_and_trains_nothing(store):
    run = the_run(store)
    before = _files(run.checkpoints_dir)
    config_before = run.config_path.read_text()
    undo = _bind_read_only(run.checkpoints_dir)
    try:
        outcome = train_in_process(store, "force=true", "algo.learning_rate=0.002")
    finally:
        undo()
    assert outcome["status"] == "failed", outcome
    assert f"--force could not clear run {run.name}: cannot remove {run.checkpoints_dir}" in outcome["error"]
    assert "nothing was changed and nothing was trained" in outcome["error"]
    assert _files(run.checkpoints_dir) == before and run.config_path.read_text() == config_before  # all or nothing
    assert run.status == "done" and run.eval_path(SPLIT).is_file() and run.progress_csv.is_file()
    assert not list(run.path.glob(".cleared-*"))
    again = train_in_process(store)  # the next plain train does not resume the old weights under a new config
    assert again["status"] == "skipped", again


def test_report_refuses_a_linked_default_folder(store, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (store / "smoke" / "report").symlink_to(elsewhere, target_is_directory=True)
    result = cli("report", "--store", str(store))
    assert result.exit_code == 2 and "symboliclink" in _flat(result.output) and "--out" in result.output
    no_traceback(result)
    assert not list(elsewhere.iterdir())



def test_a_sweep_settings_run_is_checked_up_to_its_experiment_folder(tmp_path):
    """STORE/<experiment>/<env>/<arch>/<setting>/seed_k sits a level deeper than a plain run."""
    root, outside = tmp_path / "store", tmp_path / "outside"
    (outside / "hsn" / "ca_mlp" / "algo.ent_coef=0.05" / "seed_0").mkdir(parents=True)
    root.mkdir()
    (root / "e").symlink_to(outside, target_is_directory=True)
    run = RunDir.of(root, "e", "hsn", "ca_mlp", 0, "algo.ent_coef=0.05")
    assert run.root == root
    assert run.link_problem().startswith(f"{root / 'e'} is a symbolic link (to {outside})")

# --- stored YAML and broken configs: one message, never a hang (issue 18 §5) ------------------


def _flat_spaces(text: str) -> str:
    """Output with its line wrapping undone (words keep their spaces)."""
    return " ".join(text.split())


def _alias_bomb(levels: int = 9) -> str:
    """The "billion laughs": 1.2 KB whose nine levels of nine aliases expand to 9**9 values."""
    text = 'l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
    for k in range(1, levels):
        text += f"l{k}: &l{k} [" + ", ".join([f"*l{k - 1}"] * 9) + "]\n"
    return text


BROKEN_CONFIGS = {
    "alias bomb": (_alias_bomb, "uses more than 16 YAML aliases"),
    "2 MB": (lambda: "env: {name: hsn}\npad: " + "x" * (2 << 20) + "\n", "is over 1,048,576 bytes"),
    "a list": (lambda: "- env\n- arch\n", "holds a list, not a mapping of settings"),
    "invalid YAML": (lambda: "env: {name: hsn\nalgo: [\n", "is not valid YAML (line"),
    "total_steps abc": (lambda: None, "has a value of the wrong type: algo.total_steps is 'abc', not an integer"),
    "empty": (lambda: "", "is empty"),
}


def _break_config(run: RunDir, case: str) -> str:
    make, why = BROKEN_CONFIGS[case]
    text = make()
    if text is None:
        text = run.config_path.read_text().replace("total_steps: 1024", "total_steps: abc")
        assert "total_steps: abc" in text
    run.config_path.write_text(text)
    return why


@pytest.mark.parametrize("case", list(BROKEN_CONFIGS))
def test_a_broken_config_yaml_is_one_message_from_train_evaluate_and_report(store, tmp_path, case):
    run = the_run(store)
    why = _break_config(run, case)
    outcome = train_in_process(store)  # what the train job does with the run
    assert outcome["status"] == "failed" and f"{run.config_path} {why}" in outcome["error"], outcome
    assert "--force" in outcome["error"]
    result = evaluate(store, "--force")
    assert result.exit_code == 1 and why.replace(" ", "") in _flat(result.output), result.output
    no_traceback(result)
    out = tmp_path / "new-report"
    report = cli("report", "--store", str(store), "--out", str(out))
    assert report.exit_code == 2 and f"its config.yaml {why}" in _flat_spaces(report.output), report.output
    no_traceback(report)
    assert not out.exists() and not list(tmp_path.glob(".new-report*"))


def test_train_cli_names_a_config_yaml_that_holds_a_list(store):
    run = the_run(store)
    _break_config(run, "a list")
    result = cli("train", *SMOKE, f"store.root={store}")
    assert result.exit_code == 1, result.output
    assert "holdsalist,notamappingofsettings" in _flat(result.output)
    no_traceback(result)


def test_evaluate_says_it_cannot_read_a_deleted_config(store):
    run = the_run(store)
    run.config_path.unlink()
    result = evaluate(store, "--force")
    assert result.exit_code == 1, result.output
    flat = _flat(result.output)
    assert f"{run.config_path}cannotberead(Nosuchfileordirectory)".replace(" ", "") in flat
    assert "cannotwrite" not in flat
    no_traceback(result)


# --- accepted, then failing late or counted twice (issue 18 §4, §5) ---------------------------


def test_evaluate_refuses_a_team_size_named_twice(store):
    """--sizes 3,3,4 wrote the size-3 episodes twice and counted them twice in the mean."""
    run = the_run(store)
    before = run.eval_path(SPLIT).read_bytes()
    result = cli("evaluate", "--store", str(store), "--split", SPLIT, "--teams", "2", "--episodes", "2", "--sizes",
                 "3,3,4", "--force")
    assert result.exit_code == 2, result.output
    assert "--sizes 3,3,4 names team size 3 more than once" in _flat_spaces(result.output)
    assert "(--sizes 3,4)" in result.output
    no_traceback(result)
    assert run.eval_path(SPLIT).read_bytes() == before


@pytest.mark.parametrize("override", ["env.team_size=1", "env.team_size=5", "env=hmt env.team_size=2"])
def test_team_sizes_the_training_pool_lacks_fail_at_composition(tmp_path, override):
    result = cli("train", *SMOKE, f"store.root={tmp_path / 'store'}", *override.split())
    assert result.exit_code == 2, result.output
    assert "env.team_size must be 4 for env" in _flat_spaces(result.output)
    assert "5 teams of 4 robots" in _flat_spaces(result.output)
    no_traceback(result)
    assert not (tmp_path / "store").exists()


def test_evaluate_refuses_sizes_at_which_hsn_scores_mean_nothing(store):
    run = the_run(store)
    before = run.eval_path(SPLIT).read_bytes()
    result = cli("evaluate", "--store", str(store), "--split", SPLIT, "--teams", "2", "--episodes", "2", "--sizes",
                 "1,4", "--force")
    assert result.exit_code == 2, result.output
    text = _flat_spaces(result.output)
    assert "--sizes 1: HSN's reward sums over pairs of robots, so a team of 1 scores 0.000" in text
    assert "give hsn sizes of at least 2 (e.g. --sizes 4)" in text
    no_traceback(result)
    assert run.eval_path(SPLIT).read_bytes() == before


# --- a training log cut mid-line (issue 18 §4) ------------------------------------------------


def _cut_last_line(path: Path, column: str) -> tuple[float, str]:
    """Cut ``path`` inside ``column`` of its last line, as a trainer killed mid-write leaves it; returns the
    step of that line and the value's cut text (a number still: -311.74 becomes -31)."""
    lines = path.read_text().splitlines()
    header, last = lines[0].split(","), lines[-1].split(",")
    at = header.index(column)
    value = last[at]
    cut = value[: max(len(value) - 3, 2)]
    float(cut)  # the point: the cut text still reads as a number
    text = "\n".join(lines[:-1]) + "\n" + ",".join(last[:at] + [cut])
    path.write_text(text)  # no newline at the end
    return float(last[header.index("time/total_timesteps")]), cut


def test_a_training_log_cut_mid_line_drops_the_line_and_says_so(store):
    from capcli.ppo.logger import _keep_csv_rows
    from capcli.report.load import load_store
    from capcli.store.runs import RETURN_KEY

    run = the_run(store)
    whole = run.progress_csv.read_text().splitlines()
    before_last = float(whole[-2].split(",")[whole[0].split(",").index("time/total_timesteps")])
    step, cut = _cut_last_line(run.progress_csv, RETURN_KEY)
    data = load_store(store, "smoke")
    assert step not in set(data.curves["step"]) and data.curves["step"].max() == before_last
    (warning,) = [w for w in data.warnings if "cut off mid-line" in w]
    assert str(run.progress_csv) in warning and "dropped its last line" in warning
    _, kept = _keep_csv_rows(run.progress_csv, max_step=10**9)  # a resume carries only whole lines on
    assert kept.endswith("\n") and kept.splitlines() == whole[:-1]


# --- hostile episode files (issue 18 §5) ------------------------------------------------------


def _rewrite_episode_file(path: Path, metadata: dict[str, str] | None = None, summary=None) -> None:
    """Rewrite an episode file record by record: metadata strings replaced by ``metadata``, each /episode
    summary passed through ``summary`` (a function of the decoded dict): valid CRCs, hostile content."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    with open(path, "rb") as f:
        records = list(StreamReader(f).records)
    channels = {r.id: r for r in records if isinstance(r, Channel)}  # the summary section repeats them
    episode = next(c.id for c in channels.values() if c.topic == "/episode")
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start()
        unique = {r.id: r for r in records if isinstance(r, Schema)}
        schemas = {i: writer.register_schema(r.name, r.encoding, r.data) for i, r in unique.items()}
        ids = {c.id: writer.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata)
               for c in channels.values()}
        for r in records:
            if isinstance(r, Metadata):
                writer.add_metadata(r.name, {**r.metadata, **(metadata or {})})
            elif isinstance(r, Message):
                data = r.data
                if r.channel_id == episode and summary is not None:
                    data = json.dumps(summary(json.loads(data))).encode()
                writer.add_message(ids[r.channel_id], r.log_time, data, r.publish_time, r.sequence)
        writer.finish()


def test_an_episode_file_with_a_text_return_is_skipped_by_name(store, tmp_path):
    """One file whose /episode.return is a string (valid CRCs) made the whole report fail on an Arrow type."""
    run = the_run(store)
    result = cli("evaluate", "--store", str(store), "--split", "train", "--teams", "2", "--episodes", "2")
    assert result.exit_code == 0, result.output
    hostile = run.eval_path(SPLIT)
    _rewrite_episode_file(hostile, summary=lambda s: {**s, "return": "abc"} if s["episode_index"] == 1 else s)
    out = tmp_path / "report"
    report = cli("report", "--store", str(store), "--out", str(out))
    assert report.exit_code == 0, report.output
    no_traceback(report)
    text = (out / "REPORT.md").read_text()
    assert f"skipped unreadable episode file {hostile}" in text and "/episode field 'return' holds 'abc'" in text
    summary = (out / "summary.csv").read_text()
    assert ",train," in summary and SPLIT not in summary  # the report went on with the other file


HOSTILE_METADATA = {
    "config not JSON": ({"config": "{not json"}, None, "config is '{not json', not JSON"),
    "seed abc": ({"seed": "abc"}, None, "seed is 'abc', not an integer"),
    "world.arena x": ({"world": json.dumps({"arena": "x", "zones": []})}, None, "world.arena='x'"),
    "no log_time_start": ({}, lambda s: {k: v for k, v in s.items() if k != "log_time_start"},
                          "no 'log_time_start'"),
}


@pytest.mark.parametrize("case", list(HOSTILE_METADATA))
def test_replay_and_store_repair_on_hostile_metadata(store, tmp_path, case):
    metadata, summary, why = HOSTILE_METADATA[case]
    run = the_run(store)
    path = run.eval_path(SPLIT)
    _rewrite_episode_file(path, metadata, summary)
    out = tmp_path / "episode.png"
    result = cli("replay", str(run.path), "--split", SPLIT, "--out", str(out))
    assert result.exit_code == 2 and why.replace(" ", "") in _flat(result.output), result.output
    assert str(path).replace(" ", "") in _flat(result.output) and "--force" in result.output
    no_traceback(result)
    assert not out.exists()
    repaired = cli("store", "repair", str(path), "--out", str(tmp_path / "r.mcap"))
    no_traceback(repaired)
    if case == "world.arena x":  # valid JSON, so the copy is made; replay is what cannot draw it
        assert repaired.exit_code == 0 and "salvaged 4 of 4 episodes" in _flat_spaces(repaired.output)
    elif case == "no log_time_start":
        assert repaired.exit_code == 2, repaired.output
        assert "no complete episode did (4 /episode summaries without a readable time range)" in _flat_spaces(
            repaired.output)
    else:
        assert repaired.exit_code == 2 and why in _flat_spaces(repaired.output), repaired.output
        assert not (tmp_path / "r.mcap").exists()


def test_store_repair_out_where_it_cannot_write(store, tmp_path):
    path = the_run(store).eval_path(SPLIT)
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    result = cli("store", "repair", str(path), "--out", str(a_file / "r.mcap"))
    assert result.exit_code == 2 and f"the folder {a_file} is a file" in _flat_spaces(result.output), result.output
    no_traceback(result)
    folder = tmp_path / "ro"
    folder.mkdir()
    undo = _bind_read_only(folder)
    try:
        result = cli("store", "repair", str(path), "--out", str(folder / "r.mcap"))
    finally:
        undo()
    assert result.exit_code == 2 and f"cannot write {folder / 'r.mcap'}" in _flat_spaces(result.output)
    assert "choose another --out" in _flat_spaces(result.output)
    no_traceback(result)
    assert not list(folder.iterdir())


def test_store_repair_of_a_file_cut_at_10_percent_says_its_metadata_survived(store, tmp_path):
    path = the_run(store).eval_path(SPLIT)
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 10])
    result = cli("store", "repair", str(cut))
    assert result.exit_code == 2, result.output
    text = _flat_spaces(result.output)
    assert "its header and metadata survived, but no complete chunk of episodes did" in text
    assert "not even" not in text
    no_traceback(result)


# --- a refused lock names its holder (issue 18 §5) --------------------------------------------


def test_train_force_names_the_evaluate_that_holds_the_run(store):
    run = the_run(store)
    run.lock_path.write_text("pid 999999 on a-long-dead-trainer")  # what the last trainer left in .lock
    holder = subprocess.Popen([sys.executable, "-c", HOLD_EVAL_LOCK, str(run.path), SPLIT], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        outcome = train_in_process(store, "force=true")
    finally:
        holder.kill()
        holder.wait()
    assert outcome["status"] == "locked", outcome
    assert f"being evaluated by pid {holder.pid} on {socket.gethostname()}" in outcome["error"]
    assert f"`capcli evaluate --split {SPLIT}`" in outcome["error"] and "999999" not in outcome["error"]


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
