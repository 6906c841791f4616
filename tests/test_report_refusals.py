"""`capcli report` never pools what it cannot vouch for (issue 17 §2): each refusal through the real CLI on a
small store of real MCAP files, run folders as `capcli train` leaves them, and the flags that let runs and
files in with a label at a glance."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from capcli.report._synth import synth_episodes, write_run_record, write_store
from capcli.store.episodes import read_metadata, write_episode_file
from capcli.store.identity import file_sha256
from capcli.store.runs import RunDir

ARCHS = ("id_mlp", "ca_mlp")
runner = CliRunner()


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """HSN and HMT, 2 archs x 2 seeds, train and new-teams splits: every run done, every file complete."""
    store = tmp_path_factory.mktemp("pristine") / "store"
    write_store(store, seeds=2, teams=2, episodes=2, archs=ARCHS, splits=("train", "new-teams"))
    return store


@pytest.fixture
def store(pristine, tmp_path) -> Path:
    root = tmp_path / "store"
    shutil.copytree(pristine, root)
    return root


def run_of(store: Path, env: str = "hsn", arch: str = "ca_mlp", seed: int = 1) -> RunDir:
    return RunDir.of(store, "default", env, arch, seed)


def report(store: Path, out: Path, *flags: str):
    return runner.invoke(app_(), ["report", "--store", str(store), "--out", str(out), *flags])


def app_():
    from capcli.cli import app

    return app


def refused(result, out: Path) -> str:
    """The one error message of a refused report: exit 2, no traceback, nothing written."""
    assert result.exit_code == 2, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    # the report says what it does first (one "report: ..." line on stderr), then refuses in one message
    message = "".join(line for line in result.output.splitlines(keepends=True) if not line.startswith("report: "))
    assert "Traceback" not in result.output and message.startswith("error: "), result.output
    assert not (out / "REPORT.md").exists() and not out.exists()
    return message


def glance(out: Path) -> str:
    return (out / "REPORT.md").read_text().split("## Verdicts at a glance")[1].split("\n## ")[0]


# --- configs ---------------------------------------------------------------------------------


def _no_file(path: Path) -> None:
    path.unlink()


def _directory(path: Path) -> None:  # unreadable even for root
    path.unlink()
    path.mkdir()


CONFIG_DAMAGE = {
    "missing": (_no_file, "has no config.yaml"),
    "unreadable": (_directory, "its config.yaml cannot be read"),
    "invalid YAML": (lambda p: p.write_text("env: {name: hsn\nalgo: [\n"), "its config.yaml is not valid YAML"),
    "not a mapping": (lambda p: p.write_text("- env\n- arch\n"),
                      "its config.yaml holds a list, not a mapping of settings"),
    "empty": (lambda p: p.write_text(""), "its config.yaml is empty"),
    "a single value": (lambda p: p.write_text("hello\n"),
                       "its config.yaml holds the single value 'hello', not a mapping of settings"),
    "no settings": (lambda p: p.write_text("hello: world\n"),
                    "its config.yaml has none of the env, arch and algo settings"),
}


@pytest.mark.parametrize("case", list(CONFIG_DAMAGE))
def test_run_without_a_readable_config_is_refused_and_named(store, tmp_path, case):
    damage, why = CONFIG_DAMAGE[case]
    run = run_of(store)
    damage(run.config_path)
    out = tmp_path / "out"
    message = refused(report(store, out), out)
    assert f"\n  {run.path}: {why}" in message
    assert "1 run of experiment 'default'" in message
    assert f"capcli train env=hsn arch=ca_mlp seed=1 experiment=default --store {store} --force" in message
    assert "rm -r" in message
    # the flags do not let a run of unknown setup in
    again = report(store, out, "--allow-unfinished", "--allow-partial")
    assert f"{run.path}: {why}" in refused(again, out)


def test_every_run_without_config_is_listed_in_one_message(store, tmp_path):
    runs = [run_of(store, "hsn", "ca_mlp", 1), run_of(store, "hmt", "id_mlp", 0)]
    for run in runs:
        run.config_path.unlink()
    out = tmp_path / "out"
    message = refused(report(store, out), out)
    assert message.count("error: ") == 1 and "2 runs of experiment" in message
    for run in runs:
        assert f"{run.path}: has no config.yaml" in message


def test_store_without_any_config_is_refused(tmp_path):
    store = tmp_path / "store"
    write_store(store, seeds=1, teams=1, episodes=1, envs=("hsn",), archs=("ca_mlp",), splits=("train",),
                records=False)
    out = tmp_path / "out"
    message = refused(report(store, out), out)
    assert "no run of experiment 'default'" in message and "has a readable config.yaml" in message
    assert str(RunDir.of(store, "default", "hsn", "ca_mlp", 0).path) in message
    assert "capcli train" in message


# --- runs that are not done --------------------------------------------------------------------


def _set_status(run: RunDir, status: str, **fields) -> None:
    record = json.loads(run.run_json_path.read_text())
    run.run_json_path.write_text(json.dumps({**record, "status": status, **fields}))


def test_unfinished_runs_are_refused_without_the_flag(store, tmp_path):
    interrupted, failed, no_record = run_of(store, "hmt", "ca_mlp", 0), run_of(store), run_of(store, "hsn", "id_mlp", 0)
    _set_status(interrupted, "running", steps=512_000)  # running, but nothing holds its lock: interrupted
    _set_status(failed, "failed", error="ValueError: nan in the loss")
    no_record.run_json_path.unlink()
    out = tmp_path / "out"
    message = refused(report(store, out), out)
    assert "3 runs of experiment 'default'" in message and "are not done" in message
    assert f"{interrupted.path}: status interrupted at 512,000 of 2,000,000 env steps" in message
    assert f"{failed.path}: status failed" in message and "nan in the loss" in message
    assert f"{no_record.path}: status missing (no run.json" in message
    assert "--allow-unfinished" in message and "rm -r" in message


def test_allow_unfinished_pools_them_and_says_so_at_a_glance(store, tmp_path):
    run = run_of(store, "hmt", "ca_mlp", 0)
    _set_status(run, "interrupted", steps=512_000)
    out = tmp_path / "out"
    result = report(store, out, "--allow-unfinished")
    assert result.exit_code == 0, result.output
    top = glance(out)
    assert ("**1 run not done, pooled anyway** (`--allow-unfinished`): default/hmt/ca_mlp/seed_0 "
            "(status interrupted at 512,000 of 2,000,000 env steps)") in top
    assert "(status interrupted at 512,000" in (out / "claims.md").read_text()
    import pandas as pd

    episodes = pd.read_parquet(out / "episodes.parquet", columns=["env", "arch", "seed"])
    assert ((episodes.env == "hmt") & (episodes.arch == "ca_mlp") & (episodes.seed == 0)).any()  # pooled


def test_a_clean_store_has_no_caveats(pristine, tmp_path):
    out = tmp_path / "out"
    result = report(pristine, out)
    assert result.exit_code == 0, result.output
    assert "pooled anyway" not in glance(out) and "revisions" not in glance(out)


# --- repaired and short episode files ------------------------------------------------------------


def _repaired_in_place(path: Path) -> None:
    """What a user does after `capcli store repair`: the salvaged file replaces the cut one."""
    cut = path.with_name("cut.mcap")
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = runner.invoke(app_(), ["store", "repair", str(cut), "--out", str(path)])
    assert result.exit_code == 0, result.output
    cut.unlink()


def _short_file(run: RunDir, split: str, teams: int, metadata: dict | None = None) -> Path:
    df = synth_episodes(run.env, run.arch, run.seed, split, teams=teams, episodes=2)
    rows = df.drop(columns=["experiment", "env", "arch", "seed"]).to_dict("records")
    meta = {"experiment": run.experiment, "env": run.env, "arch": run.arch, "seed": run.seed, "split": split,
            "checkpoint_sha256": file_sha256(run.final_checkpoint), **(metadata or {})}
    path = run.eval_path(split)
    write_episode_file(path, meta, [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
                                    for r in rows])
    return path


def test_repaired_file_is_refused_without_the_flag(store, tmp_path):
    path = run_of(store).eval_path("train")
    _repaired_in_place(path)
    assert read_metadata(path)["repaired_from"].endswith("cut.mcap")
    out = tmp_path / "out"
    message = refused(report(store, out), out)
    assert "1 episode file of experiment 'default'" in message and "is partial" in message
    assert f"{path}: rewritten by `capcli store repair` from" in message
    assert "capcli evaluate" in message and "--force" in message and "--allow-partial" in message


def test_file_with_fewer_episodes_than_the_others_is_refused(store, tmp_path):
    path = _short_file(run_of(store), "new-teams", teams=1)  # others: 2 teams x 2 episodes per size
    out = tmp_path / "out"
    message = refused(report(store, out), out)
    assert f"{path}: 2 episodes at team size 3 where others have 4" in message


def test_file_with_fewer_episodes_than_its_metadata_says_is_refused(store, tmp_path):
    path = _short_file(run_of(store), "train", teams=2, metadata={"num_episodes": 10})  # holds 4
    out = tmp_path / "out"
    assert f"{path}: 4 of the 10 episodes it was written to hold" in refused(report(store, out), out)


def test_allow_partial_pools_them_and_says_so_at_a_glance(store, tmp_path):
    repaired = run_of(store).eval_path("train")
    _repaired_in_place(repaired)
    short = _short_file(run_of(store, "hmt", "id_mlp", 0), "new-teams", teams=1)
    out = tmp_path / "out"
    assert "--allow-partial" in refused(report(store, out, "--allow-unfinished"), out)
    result = report(store, out, "--allow-partial")
    assert result.exit_code == 0, result.output
    top = glance(out)
    assert "**2 partial episode files, pooled anyway** (`--allow-partial`)" in top
    assert "default/hsn/ca_mlp/seed_1/eval/train.mcap (rewritten by `capcli store repair`" in top
    assert str(short.relative_to(store)) + " (2 episodes at team size 3 where others have 4" in top


# --- budgets and revisions -------------------------------------------------------------------------


def test_budget_labels_use_each_envs_paper_budget(store, tmp_path):
    """HMT's configs were built in Python (no Hydra); one even records the old shared default of 20M."""
    run = run_of(store, "hmt", "ca_mlp", 1)
    text = run.config_path.read_text()
    assert "paper_total_steps: 40000000" in text  # a config built without Hydra gets HMT's budget
    run.config_path.write_text(text.replace("paper_total_steps: 40000000", "paper_total_steps: 20000000"))
    out = tmp_path / "out"
    result = report(store, out)
    assert result.exit_code == 0, result.output  # a stale label is not a different setup
    report_md = (out / "REPORT.md").read_text()
    assert "| training budget | 2M env steps per run = 5% of the paper's 40M (**preliminary**) | " \
           "2M env steps per run = 10% of the paper's 20M (**preliminary**) |" in report_md
    assert "C1, C2, C3, C4 — preliminary (5% of the paper's budget)" in glance(out)


def test_runs_from_several_revisions_are_counted_at_a_glance(store, tmp_path):
    for seed in (0, 1):
        write_run_record(store, "default", "hsn", "id_mlp", seed, revision="a" * 40)
    write_run_record(store, "default", "hmt", "id_mlp", 0, revision="b" * 40 + "+dirty")
    out = tmp_path / "out"
    result = report(store, out)
    assert result.exit_code == 0, result.output
    rev = (out / "REPORT.md").read_text().split("runs from 3 revisions of capcli**: ")[1].split("\n")[0]
    assert rev.count("(") == 3
    assert "aaaaaaaaaaaa (2 runs)" in rev and "bbbbbbbbbbbb+dirty (1 run)" in rev
    assert " (5 runs)" in rev  # the rest, at this checkout's revision
    assert "runs from 3 revisions" in glance(out)


def test_episode_file_of_another_run_is_refused_and_named(store, tmp_path):
    """An episode file copied into another run's eval/ (issue 18: it made CA(MLP) vanish from the
    report) is refused with both identities, never pooled under either name."""
    import shutil

    source = RunDir.of(store, "default", "hsn", "id_mlp", 0).eval_path("new-teams")
    target = run_of(store).eval_path("new-teams")
    shutil.copyfile(source, target)
    out = tmp_path / "out"
    message = refused(report(store, out), out)
    assert f"{target}: its metadata names run" in message and "id_mlp" in message
    assert "cannot be credited to the run it sits in" in message


def test_episodes_of_an_older_model_are_refused(store, tmp_path):
    """After a retrain (here: a new final checkpoint) the old episodes no longer match its digest."""
    from capcli.store.checksum import write_checked

    run = run_of(store)
    write_checked(run.final_checkpoint, b"retrained weights")
    out = tmp_path / "out"
    message = refused(report(store, out), out)
    assert f"{run.eval_path('train')}: it was made from checkpoint sha256" in message
    assert "capcli evaluate --force" in message
