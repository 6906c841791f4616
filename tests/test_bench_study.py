"""``capcli bench study``: a sweep's projected training time from a short real measurement, with what the store
already holds left out (issue 21 §2)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from capcli.bench.study import pack, project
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
    (kind, total) = _study(root, "--alone")  # the side-by-side spawn has its own test below
    assert (kind["todo"], kind["steps_left"]) == (1, 1024) and total["side_by_side"] == 1.0
    result = runner.invoke(app, ["train", "experiment=smoke", "env=hsn", "arch=ca_mlp", "seed=1", f"store.root={root}"])
    assert result.exit_code == 0, result.output
    (kind, total) = _study(root)
    assert (kind["todo"], kind["env_steps_per_s"], total["projected_wall_s"]) == (0, 0.0, 0.0)  # nothing measured


def test_a_bad_override_is_one_message(tmp_path):
    result = runner.invoke(app, ["bench", "study", "arch=resnet", f"store.root={tmp_path}"])
    assert result.exit_code == 2 and "resnet" in result.output and "Traceback" not in result.output
    result = runner.invoke(app, ["bench", "study", "env=hsn", "--processes", "0"])
    assert result.exit_code == 2 and "--processes" in result.output


def test_trainers_side_by_side_run_at_the_measured_factor(tmp_path):
    """Two jobs of 1,024 steps at 1,024 steps/s alone: 1 s each; side by side at half the speed of one copy alone
    (both measured in spawned copies), 2 s each on two trainers at once. A factor above 1 (a noisy reading) is
    capped; --alone is min(1, cores/processes)."""
    sweep = ["experiment=smoke", "env=hsn", "arch=ca_mlp", "seed=0,1", f"store.root={tmp_path}"]
    copies: list[int] = []

    def together(job, cfg, n):
        copies.append(n)
        return [1024.0] if n == 1 else [512.0] * n

    kinds, wall, processes, _, speed = project(sweep, processes=2, measure=lambda job, cfg: 1024.0, together=together)
    assert (copies, processes, speed, wall) == ([1, 2], 2, 0.5, 2.0) and kinds[0].core_s == 2.0
    *_, wall, _, _, speed = project(sweep, processes=2, measure=lambda job, cfg: 1024.0,
                                    together=lambda job, cfg, n: [1024.0] if n == 1 else [4096.0] * n)
    assert (speed, wall) == (1.0, 1.0)
    *_, wall, _, cores, speed = project(sweep, processes=2, measure=lambda job, cfg: 1024.0, together=together,
                                        alone=True)
    assert speed == min(1.0, cores / 2) and wall == 1.0 / speed
    *_, wall, _, _, speed = project(sweep, processes=1, measure=lambda job, cfg: 1024.0, together=together)
    assert (copies, speed, wall) == ([1, 2], 1.0, 2.0)  # one trainer: nothing side by side, both jobs in a row


def test_the_side_by_side_measurement_is_real_training_in_spawned_copies(tmp_path):
    from capcli.bench.study import measure_together, sweep_jobs

    job, cfg = sweep_jobs(["experiment=smoke", "env=hsn", "arch=ca_mlp", f"store.root={tmp_path}"])[0]
    speeds = measure_together(job, cfg, 2, 1)
    assert len(speeds) == 2 and all(s > 0 for s in speeds)
