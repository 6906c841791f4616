"""``capcli bench study``: a sweep's projected training time from a short real measurement, with what the store
already holds left out (issue 21 §2)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from capcli.bench.study import pack
from capcli.cli import app

runner = CliRunner()


def test_jobs_are_packed_longest_first_onto_the_freest_trainer():
    assert pack([3, 3, 2, 2, 2], 2) == 7  # 3+2+2 | 3+2
    assert pack([5, 1, 1, 1], 2) == 5
    assert pack([4, 4], 1) == 8
    assert pack([], 3) == 0


def _study(root, *extra: str) -> list[dict]:
    result = runner.invoke(app, ["bench", "study", "experiment=smoke", "env=hsn", "arch=ca_mlp", "seed=0,1",
                                 f"store.root={root}", "--updates", "1", "--json", *extra])
    assert result.exit_code == 0, result.output
    return [json.loads(line) for line in result.output.splitlines() if line.startswith("{")]


def test_a_sweep_is_measured_and_what_is_done_costs_nothing(tmp_path):
    root = tmp_path / "store"
    (kind, total) = _study(root, "--processes", "1")
    assert (kind["env"], kind["arch"], kind["jobs"], kind["todo"], kind["steps_left"]) == ("hsn", "ca_mlp", 2, 2, 2048)
    assert kind["env_steps_per_s"] > 0
    assert total["processes"] == 1 and total["projected_wall_s"] > 0
    assert abs(total["projected_wall_s"] - 2048 / kind["env_steps_per_s"]) < 1.0  # one trainer: both jobs in a row
    result = runner.invoke(app, ["train", "experiment=smoke", "env=hsn", "arch=ca_mlp", "seed=0", f"store.root={root}"])
    assert result.exit_code == 0, result.output
    (kind, total) = _study(root)
    assert (kind["todo"], kind["steps_left"]) == (1, 1024)
    result = runner.invoke(app, ["train", "experiment=smoke", "env=hsn", "arch=ca_mlp", "seed=1", f"store.root={root}"])
    assert result.exit_code == 0, result.output
    (kind, total) = _study(root)
    assert (kind["todo"], kind["env_steps_per_s"], total["projected_wall_s"]) == (0, 0.0, 0.0)  # nothing measured


def test_a_bad_override_is_one_message(tmp_path):
    result = runner.invoke(app, ["bench", "study", "arch=resnet", f"store.root={tmp_path}"])
    assert result.exit_code == 2 and "resnet" in result.output and "Traceback" not in result.output
    result = runner.invoke(app, ["bench", "study", "env=hsn", "--processes", "0"])
    assert result.exit_code == 2 and "--processes" in result.output
