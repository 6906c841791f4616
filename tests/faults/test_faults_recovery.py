"""Fault injection (issue 29 §12-§17): resume and recovery after a kill, leftovers, old stores, and one message
instead of a traceback."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from faults_common import cli, flat_text, no_traceback, the_run

# A `capcli train` killed (os._exit: no cleanup, as SIGKILL) when its job starts training: after the job wrote
# what it writes first, before any new checkpoint.
KILLED_AT_TRAIN = """
import os, sys
import capcli.ppo
capcli.ppo.train = lambda *a, **k: os._exit(137)
from capcli.cli import app
sys.argv = ["capcli", *sys.argv[1:]]
app()
"""


def test_a_kill_before_an_extensions_first_checkpoint_leaves_the_run_extendable(store):
    run = the_run(store)
    args = ["train", "--store", str(store), "experiment=smoke", "algo.total_steps=2048", "--extend"]
    killed = subprocess.run([sys.executable, "-c", KILLED_AT_TRAIN, *args], capture_output=True, text=True,
                            timeout=300)
    assert killed.returncode == 137, killed.stderr
    assert "total_steps: 1024" in run.config_path.read_text()  # still the run latest.pt is a checkpoint of
    again = cli(*args)
    assert again.exit_code == 0, again.output
    assert run.status == "done" and run.read_run_json()["steps"] == 2048
    assert "total_steps: 2048" in run.config_path.read_text()
    assert cli("train", "--store", str(store), "experiment=smoke", "algo.total_steps=2048").exit_code == 0


# --- §14: leftovers are cleaned up --------------------------------------------------------------


def test_a_killed_reports_building_folder_is_removed_by_the_next_report(store):
    exp = store / "smoke"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that is gone
    leftovers = [exp / f".report.building-{dead.pid}", exp / f".report.building-{socket.gethostname()}~{dead.pid}"]
    for path in leftovers:
        path.mkdir()
        (path / "REPORT.md").write_text("half\n")
    old = leftovers[0].stat().st_mtime - 3600  # a name without a host is removed once it is old
    os.utime(leftovers[0], (old, old))
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    live = exp / f".report.building-{socket.gethostname()}~{alive.pid}"  # another report, still building
    live.mkdir()
    try:
        result = cli("report", "--store", str(store))
        assert result.exit_code == 0, result.output
        assert not any(p.exists() for p in leftovers), sorted(p.name for p in exp.iterdir())
        assert live.is_dir() and (exp / "report" / "REPORT.md").is_file()
    finally:
        alive.kill()
        alive.wait()


def _small_tmpfs(tmp_path: Path, size: str) -> Path:
    if os.geteuid() != 0:
        pytest.skip("a full disk needs a small tmpfs, and mounting one needs root")
    mount = tmp_path / "full"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)], capture_output=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()})")
    return mount


def _fill(mount: Path, leave: int) -> None:
    """Fill ``mount`` up to ``leave`` bytes of free space."""
    free = os.statvfs(mount).f_bavail * os.statvfs(mount).f_frsize
    with open(mount / "filler", "wb") as f:
        f.write(b"\0" * max(free - leave, 0))


def test_evaluate_on_a_full_disk_leaves_no_temporary_file(store, tmp_path):
    mount = _small_tmpfs(tmp_path, "8m")
    try:
        shutil.copytree(store, mount / "store")
        run = the_run(mount / "store")
        _fill(mount, 256 << 10)  # room for a part of the file: the writer's buffer is what close() flushes
        result = cli("evaluate", "--store", str(mount / "store"), "--split", "new-teams", "--teams", "20",
                     "--episodes", "10", "--sizes", "4", "--force")
        assert result.exit_code != 0, result.output
        no_traceback(result)
        assert "No space left" in result.output or "Errno 28" in result.output, result.output
        assert not list(run.eval_dir.glob(".*.tmp")), sorted(p.name for p in run.eval_dir.iterdir())
        assert run.eval_path("new-teams").is_file()  # the old file stays until a new one is whole
    finally:
        subprocess.run(["umount", str(mount)], check=False)


# --- §17: what would fail late is refused before anything runs ----------------------------------


def test_a_name_too_long_for_a_folder_is_refused_at_composition(tmp_path):
    store = tmp_path / "store"
    result = cli("train", "--store", str(store), "experiment=smoke", "experiment.name=" + "a" * 300)
    assert result.exit_code == 2, result.output
    assert "experiment.nameis300byteslong" in flat_text(result.output) and "re-run" not in result.output
    no_traceback(result)
    assert not store.exists()


def test_evaluate_refuses_a_size_no_env_can_hold_before_any_run(store):
    run = the_run(store)
    result = cli("evaluate", "--store", str(store), "--split", "new-teams", "--sizes", "100000", "--force")
    assert result.exit_code == 2, result.output
    assert "--sizes100000" in flat_text(result.output) and "team_sizemustbe<=" in flat_text(result.output)
    no_traceback(result)
    assert "FAILED" not in result.output and run.eval_path("new-teams").is_file()


# --- §16: one message, not a traceback ------------------------------------------------------------

BROKEN_DBS = {
    "truncated": lambda db: db.write_bytes(b"SQLite format 3\0" + b"\x01" * 50),
    "random": lambda db: db.write_bytes(os.urandom(8192)),
    "zero pages": lambda db: db.write_bytes(b"\0" * 8192),
    "a folder": lambda db: db.mkdir(),
}


@pytest.mark.parametrize("case", list(BROKEN_DBS))
def test_a_broken_optuna_db_is_one_message(tmp_path, case):
    pytest.importorskip("optuna")
    store = tmp_path / "store"
    db = store / "smoke" / "search" / "optuna.db"
    db.parent.mkdir(parents=True)
    BROKEN_DBS[case](db)
    result = cli("train", "-m", "hydra/sweeper=optuna", "experiment=smoke", "env=hsn", "arch=ca_mlp",
                 f"store.root={store}", "algo.learning_rate=interval(0.0001,0.001)", "hydra.sweeper.n_trials=1")
    if "needs Hydra's Optuna sweeper" in result.output:  # a capcli whose search still runs on that plugin
        pytest.skip("the search needs hydra-optuna-sweeper here, which is not installed")
    assert result.exit_code == 2, result.output
    assert "cannotbereadasanOptunastudydatabase" in flat_text(result.output), result.output
    no_traceback(result)


@pytest.mark.parametrize("arena", [[0, 1e308, 0, 1], [0, float("nan"), 0, 1]])
def test_replay_of_a_world_it_cannot_draw_is_one_message(store, tmp_path, arena):
    import json

    from faults_common import rewrite_episode_file

    run = the_run(store)
    path = run.eval_path("new-teams")
    rewrite_episode_file(path, {"world": json.dumps({"arena": arena, "zones": []})})
    out = tmp_path / "x.png"
    result = cli("replay", str(run.path), "--split", "new-teams", "--out", str(out))
    assert result.exit_code == 2 and "world.arena" in result.output, result.output
    no_traceback(result)
    assert not out.exists()
