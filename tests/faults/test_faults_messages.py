"""Fault injection: one clear sentence instead of raw text (issue 29 §16, §17): the report's skip notes, a name
too long for a folder on every path that composes a config, a train that fills the disk."""

from __future__ import annotations

import errno
import json
import os

import pytest
from faults_common import SMOKE, SPLIT, cli, evaluate, flat_text, no_traceback, rewrite_episode_file, the_run

from capcli.store.runs import RunDir

RAW = ("AttributeError", "TypeError", "KeyError", "has no attribute", "unhashable")
"""What a skip note showed before: Python's own words."""

# --- §16: the report's skip notes say what is wrong with the file ------------------------------

SKIPPED = {
    "a team that is a list": ({"teams": json.dumps({"4": [1, 2]})}, None,
                              "its metadata is not what capcli writes (teams['4'] is '[1, 2]', not a mapping of "
                              "capabilities and ids)"),
    "sizes not a list": ({"sizes": json.dumps({"4": 4})}, None,
                         "its metadata is not what capcli writes (sizes is \"{'4': 4}\", not a list of team sizes)"),
    "an /episode that is an array": ({}, lambda s: [s], "/episode message 0 is an array, not a JSON object"),
    "no team_size": ({}, lambda s: {k: v for k, v in s.items() if k != "team_size"},
                     "its /episode summaries have no team_size"),
}


@pytest.mark.parametrize("case", list(SKIPPED))
def test_a_skipped_episode_file_is_named_with_what_is_wrong_in_words(store, tmp_path, case):
    metadata, summary, why = SKIPPED[case]
    run = the_run(store)
    assert evaluate(store, "--split", "train").exit_code == 0  # a second split, so the report goes on
    hostile = run.eval_path(SPLIT)
    rewrite_episode_file(hostile, metadata, summary)
    out = tmp_path / "report"
    report = cli("report", "--store", str(store), "--out", str(out))
    assert report.exit_code == 0, report.output
    no_traceback(report)
    notes = [line for line in (out / "REPORT.md").read_text().splitlines() if "skipped unreadable" in line]
    assert len(notes) == 1, notes
    assert f"skipped unreadable episode file {hostile}: {why}" in notes[0], notes
    assert notes[0].count(str(hostile)) == 1 and "--force" in notes[0]
    assert not any(raw in notes[0] for raw in RAW), notes


def test_a_training_log_that_is_not_text_is_skipped_with_what_is_wrong(store, tmp_path):
    run = the_run(store)
    run.progress_csv.write_bytes(b"time/total_timesteps\n\xff\xfe\x00\x01\n")
    out = tmp_path / "report"
    report = cli("report", "--store", str(store), "--out", str(out))
    no_traceback(report)
    text = " ".join((out / "REPORT.md").read_text().split()) if (out / "REPORT.md").exists() else report.output
    note = next((line for line in text.split(" - ") if "skipped unreadable training log" in line), report.output)
    assert f"skipped unreadable training log {run.progress_csv}: it is not UTF-8 text" in note, note[:600]
    assert "codec" not in note, note[:600]


# --- §17: a name too long for a folder is refused wherever a config is composed -----------------


def test_a_name_too_long_for_a_folder_is_refused_by_a_search_too(tmp_path):
    pytest.importorskip("optuna")
    store = tmp_path / "store"
    result = cli("train", "-m", "hydra/sweeper=optuna", *SMOKE, "env=hsn", "arch=ca_mlp", f"store.root={store}",
                 "experiment.name=" + "a" * 300, "algo.learning_rate=interval(0.0001,0.001)",
                 "hydra.sweeper.n_trials=1")
    if "needs Hydra's Optuna sweeper" in result.output:  # a capcli whose search still runs on that plugin
        pytest.skip("the search needs hydra-optuna-sweeper here, which is not installed")
    assert result.exit_code == 2, result.output
    assert "experiment.nameis300byteslong" in flat_text(result.output) and "re-run" not in result.output
    no_traceback(result)
    assert not store.exists()


@pytest.mark.parametrize("key", ["env.name", "arch.name"])
def test_a_name_too_long_for_a_folder_is_refused_by_the_store_layout(key):
    from capcli.names import check_name

    with pytest.raises(ValueError, match=f"{key} is 256 bytes long"):
        check_name(key, "b" * 256)
    check_name(key, "b" * 255)
    names = {"experiment": "e", "env": "hsn", "arch": "ca_mlp", key.split(".")[0]: "b" * 256}
    with pytest.raises(ValueError, match="at most 255"):
        RunDir.of("/store", names["experiment"], names["env"], names["arch"], 0)


def test_a_train_that_fills_the_disk_records_the_file_it_could_not_write(tmp_path, monkeypatch):
    """ENOSPC where the kernel reports it for a full disk (fsync of a checkpoint being written), a boundary capcli
    does not own: the failed run's error names the file, not only 'OSError: [Errno 28]'."""
    store = tmp_path / "store"
    real_fsync = os.fsync

    def full_disk(fd: int) -> None:
        if "/checkpoints/" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full_disk)
    result = cli("train", *SMOKE, f"store.root={store}", "env=hsn", "arch=ca_mlp", "arch.hidden=8",
                 "algo.total_steps=256", "algo.checkpoint_every=256")
    assert result.exit_code == 1, result.output
    no_traceback(result)
    run = the_run(store)
    error = json.loads(run.run_json_path.read_text())["error"]
    assert "No space left on device" in error and str(run.latest_checkpoint) in error, error
    assert str(run.latest_checkpoint).replace(" ", "") in flat_text(result.output), result.output
    assert not [p.name for p in run.checkpoints_dir.iterdir() if p.name.endswith(".tmp")]
