"""``capcli bench to-target``: env steps and training wall time to a score, read from real run folders (issue 21 §2).

A real smoke run gives the folder (config.yaml, run.json); its training log is then replaced by one whose answer
is computed here by hand."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from typer.testing import CliRunner

from capcli.bench.target import grad_steps_per_100
from capcli.cli import app
from capcli.store.runs import find_runs

runner = CliRunner()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("target")
    result = runner.invoke(app, ["train", "experiment=smoke", "env=hsn", "arch=ca_mlp", f"store.root={root}"])
    assert result.exit_code == 0, result.output
    (only,) = find_runs(root)
    return only


def write_log(run, returns, lengths, rollout_s, update_s, steps) -> None:
    pd.DataFrame({"time/total_timesteps": steps, "rollout/ep_return_mean": returns, "rollout/ep_len_mean": lengths,
                  "time/rollout_s": rollout_s, "time/update_s": update_s}).to_csv(run.progress_csv, index=False)


def to_target(run, *args: str) -> list[dict]:
    result = runner.invoke(app, ["bench", "to-target", "--store", str(run.root), "--json", *args])
    assert result.exit_code == 0, result.output
    return [json.loads(line) for line in result.output.splitlines() if line.startswith("{")]


def test_the_first_update_whose_mean_reaches_the_target_is_reported(run):
    # resumed: the second session's rows come first in the file; the run is read in step order
    write_log(run, returns=[-80, -70, -60, -100, -90], lengths=[60, 55, 50, 80, 70],
              rollout_s=[1, 1, 1, 1, 1], update_s=[2, 3, 4, 5, 6], steps=[300, 400, 500, 100, 200])
    # in step order: -100 -90 -80 -70 -60; means over 2 updates: nan -95 -85 -75 -65
    (row,) = to_target(run, "--target", "-75", "--window", "2")
    assert (row["steps"], row["wall_s"]) == (400, (1 + 5) + (1 + 6) + (1 + 2) + (1 + 3))
    assert row["best"] == -65 and row["trained_steps"] == 500 and row["trained_wall_s"] == 25
    assert row["env_steps_per_s"] == 500 / 25
    # length: lower is better; in step order 80 70 60 55 50, means nan 75 65 57.5 52.5
    (row,) = to_target(run, "--target", "60", "--window", "2", "--metric", "length")
    assert (row["steps"], row["best"]) == (400, 52.5)
    (row,) = to_target(run, "--target", "-50", "--window", "2")
    assert row["steps"] is None and row["wall_s"] is None


def test_grad_steps_per_100_env_steps_is_the_optimizers_work_per_sample():
    # capcli's default, 4 epochs x 4 minibatches per rollout of 64 envs x 81 steps
    assert grad_steps_per_100({"update_epochs": 4, "num_minibatches": 4, "num_envs": 64, "num_steps": 81}) == \
        pytest.approx(100 * 16 / 5184)


def test_bad_input_is_one_message_and_exit_2(run, tmp_path):
    write_log(run, [-1.0], [1.0], [1.0], [1.0], [100])
    for args, says in ((["--metric", "nonsense"], "no run"), (["--window", "0"], "--window must be"),
                       (["--store", str(tmp_path / "none")], "is not a folder")):
        result = runner.invoke(app, ["bench", "to-target", "--store", str(run.root), "--target", "0", *args])
        assert result.exit_code == 2 and says in result.output and "Traceback" not in result.output, result.output
