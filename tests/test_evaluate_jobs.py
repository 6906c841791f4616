"""``capcli evaluate --jobs N`` (runs in worker processes) and ``--split all|a,b``: the same files as one process
writes, read back by the official MCAP reader (issue 21 §2)."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.store.episodes.read import read_metadata, read_summaries
from capcli.store.runs import find_runs
from capcli.study import SPLITS

runner = CliRunner()
EVAL = ["--teams", "3", "--episodes", "2", "--steps", "first"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("jobs") / "store"
    result = runner.invoke(app, ["train", "experiment=smoke", "env=hsn", "arch=ca_mlp,ca_cc_gnn", "seed=0",
                                 "hydra/job_logging=none", "hydra/hydra_logging=none", f"store.root={root}"])
    assert result.exit_code == 0, result.output
    return root


def copy(trained, tmp_path):
    root = tmp_path / "store"
    shutil.copytree(trained, root)
    return root


def files(root):
    return {(run.name, path.name): path for run in find_runs(root) for path in sorted(run.eval_dir.glob("*.mcap"))}


def test_two_workers_write_what_one_process_writes(trained, tmp_path):
    one, two = copy(trained, tmp_path / "a"), copy(trained, tmp_path / "b")
    assert runner.invoke(app, ["evaluate", "--store", str(one), "--split", "new-teams", *EVAL]).exit_code == 0
    result = runner.invoke(app, ["evaluate", "--store", str(two), "--split", "new-teams", "--jobs", "2", *EVAL])
    assert result.exit_code == 0, result.output
    assert result.output.count("written") == 2
    a, b = files(one), files(two)
    assert sorted(a) == sorted(b) and len(a) == 2
    for key in a:
        assert read_summaries(a[key]) == read_summaries(b[key])
        assert read_metadata(a[key])["teams"] == read_metadata(b[key])["teams"]


def test_split_all_writes_the_four_splits(trained, tmp_path):
    root = copy(trained, tmp_path)
    result = runner.invoke(app, ["evaluate", "--store", str(root), "--split", "all", "--jobs", "2", *EVAL])
    assert result.exit_code == 0, result.output
    assert sorted(files(root)) == sorted((run.name, f"{split}.mcap") for run in find_runs(root) for split in SPLITS)
    again = runner.invoke(app, ["evaluate", "--store", str(root), "--split", "train,new-robots", *EVAL])
    assert again.exit_code == 0 and again.output.count("already there") == 4, again.output


def test_sizes_with_several_splits_is_refused(trained):
    result = runner.invoke(app, ["evaluate", "--store", str(trained), "--split", "all", "--sizes", "3"])
    assert result.exit_code == 2 and "--sizes applies to one split" in result.output


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("sigint", ["default", "ignored"])
def test_sigterm_stops_every_worker_and_leaves_no_partial_file(trained, tmp_path, sigint):
    """``ignored``: capcli started in a script's background (`&`, nohup) inherits SIGINT ignored, as its workers
    would; they must still stop when the parent hands the SIGTERM on."""
    root = copy(trained, tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "capcli", "evaluate", "--store", str(root), "--split", "new-teams",
                             "--teams", "60", "--episodes", "10", "--scene", "all", "--jobs", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_ignore_sigint if sigint == "ignored" else None)
    runs = find_runs(root)
    deadline = time.monotonic() + 240
    while not all(any(run.eval_dir.glob(".new-teams.mcap.*.tmp")) for run in runs):
        assert proc.poll() is None and time.monotonic() < deadline, "both workers never started a file"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 143, err
    assert "Traceback" not in err, err
    assert [line for line in err.splitlines() if "SIGTERM" in line] == [
        "stopped by SIGTERM; the episode file being written was removed (finished ones are kept); run the same "
        "command again to finish"]
    assert not [p for run in runs for p in run.eval_dir.glob("*.tmp")]
    assert not [p for run in runs for p in run.eval_dir.glob("*.mcap")]  # neither was finished
