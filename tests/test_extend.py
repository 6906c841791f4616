"""`capcli train --extend`: a done run continues to a larger budget, and equals a run trained to that budget
from the start; anything but a larger budget is refused."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from typer.testing import CliRunner

from capcli.cli import app
from capcli.store.runs import find_runs

runner = CliRunner()
SMOKE = ["experiment=smoke", "env=hsn", "arch=ca_mlp", "seed=3"]


def train(root: Path, *args: str):
    return runner.invoke(app, ["train", *SMOKE, f"store.root={root}", *args])


def weights(root: Path) -> dict[str, torch.Tensor]:
    (run,) = find_runs(root)
    return torch.load(run.final_checkpoint, weights_only=True)["actor"]


def test_extend_continues_a_done_run_to_the_run_trained_to_that_budget(tmp_path):
    short, twin = tmp_path / "short", tmp_path / "twin"
    assert train(short).exit_code == 0
    result = train(short, "algo.total_steps=2048")
    assert result.exit_code == 1
    assert "with --extend" in result.output  # the refusal names the way out
    result = train(short, "algo.total_steps=2048", "--extend")
    assert result.exit_code == 0, result.output
    assert train(twin, "algo.total_steps=2048").exit_code == 0

    (run,) = find_runs(short)
    record = json.loads(run.run_json_path.read_text())
    assert (record["status"], record["steps"], record["extended_from"]) == ("done", 2048, 1024)
    assert run.config()["algo"]["total_steps"] == 2048
    want, got = weights(twin), weights(short)
    assert all(torch.equal(want[k], got[k]) for k in want)
    assert train(short, "algo.total_steps=2048", "--extend").exit_code == 0  # done at that budget: skipped
    assert json.loads(run.run_json_path.read_text())["steps"] == 2048
    # TensorBoard's HParams tab: the extension's event file shows the budget it trains to (it once showed the
    # old one, read from config.yaml before the extension's first checkpoint rewrote it)
    assert sorted(_hparam_budget(p) for p in run.train_dir.glob("events.out.tfevents*")) == [1024, 2048]


def _hparam_budget(events_file: Path) -> int:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import metadata, plugin_data_pb2

    events = EventAccumulator(str(events_file))
    events.Reload()
    start = events.PluginTagToContent(metadata.PLUGIN_NAME)[metadata.SESSION_START_INFO_TAG]
    return int(plugin_data_pb2.HParamsPluginData.FromString(start).session_start_info.hparams["algo.total_steps"]
               .number_value)


def test_extend_refuses_anything_but_a_larger_budget(tmp_path):
    assert train(tmp_path).exit_code == 0
    cases = {
        ("algo.total_steps=2048", "algo.learning_rate=0.001"): "also differs in algo.learning_rate",
        ("algo.total_steps=512",): "above the 1,024 env steps",
        ("algo.total_steps=2048", "algo.anneal_lr=true"): "also differs in algo.anneal_lr",
    }
    for overrides, message in cases.items():
        result = train(tmp_path, *overrides, "--extend")
        assert result.exit_code == 1, overrides
        assert message in result.output, (overrides, result.output)
    result = train(tmp_path, "algo.total_steps=2048", "--extend", "--force")
    assert result.exit_code != 0 and "give one of them" in result.output
    (run,) = find_runs(tmp_path)
    assert json.loads(run.run_json_path.read_text())["steps"] == 1024  # nothing was touched


def test_extend_refuses_a_run_whose_schedule_depends_on_the_budget(tmp_path):
    assert train(tmp_path, "algo.anneal_lr=true").exit_code == 0
    result = train(tmp_path, "algo.anneal_lr=true", "algo.total_steps=2048", "--extend")
    assert result.exit_code == 1
    assert "anneal_lr=true ties the learning rate" in result.output
