"""Fault injection: broken stored YAML, inputs accepted then failing late, cut logs, hostile episode
files, a refused lock naming its holder (issue 18 §4, §5)."""

from __future__ import annotations

import json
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
    flat_text,
    no_traceback,
    rewrite_episode_file,
    the_run,
    train_in_process,
)
from typer.testing import CliRunner

from capcli.store.runs import RunDir

runner = CliRunner()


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
    assert result.exit_code == 1 and why.replace(" ", "") in flat_text(result.output), result.output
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
    assert "holdsalist,notamappingofsettings" in flat_text(result.output)
    no_traceback(result)


def test_evaluate_says_it_cannot_read_a_deleted_config(store):
    run = the_run(store)
    run.config_path.unlink()
    result = evaluate(store, "--force")
    assert result.exit_code == 1, result.output
    flat = flat_text(result.output)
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


def test_an_episode_file_with_a_text_return_is_skipped_by_name(store, tmp_path):
    """One file whose /episode.return is a string (valid CRCs) made the whole report fail on an Arrow type."""
    run = the_run(store)
    result = cli("evaluate", "--store", str(store), "--split", "train", "--teams", "2", "--episodes", "2")
    assert result.exit_code == 0, result.output
    hostile = run.eval_path(SPLIT)
    rewrite_episode_file(hostile, summary=lambda s: {**s, "return": "abc"} if s["episode_index"] == 1 else s)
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
    rewrite_episode_file(path, metadata, summary)
    out = tmp_path / "episode.png"
    result = cli("replay", str(run.path), "--split", SPLIT, "--out", str(out))
    assert result.exit_code == 2 and why.replace(" ", "") in flat_text(result.output), result.output
    assert str(path).replace(" ", "") in flat_text(result.output) and "--force" in result.output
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
    undo = bind_read_only(folder)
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
