"""Smoke tests of ``capcli bench env`` and ``capcli bench train`` with tiny settings (not timings)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from capcli.cli import app
from capcli.study import ARCHS, ENVS

runner = CliRunner()


def test_bench_env_prints_a_row_per_env_and_batch_size():
    result = runner.invoke(app, ["bench", "env", "--json", "--seconds", "0.05", "--batch-sizes", "1,4"])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert {(r["env"], r["num_envs"]) for r in rows} >= {(e, b) for e in ENVS for b in (1, 4)}
    assert all(r["env_steps_per_s"] > 0 for r in rows)
    bad = runner.invoke(app, ["bench", "env", "--seconds", "0"])
    assert bad.exit_code == 2 and "--seconds must be > 0" in bad.output


def test_bench_train_prints_a_row_per_env_and_arch():
    tiny = ["algo.num_envs=2", "algo.num_steps=4", "algo.num_minibatches=1", "algo.update_epochs=1", "arch.hidden=8"]
    result = runner.invoke(app, ["bench", "train", "--json", "--updates", "1", *tiny])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert {(r["env"], r["arch"]) for r in rows} >= {(e, a) for e in ENVS for a in ARCHS}
    assert all(r["num_envs"] == 2 and r["num_steps"] == 4 and r["end_to_end_sps"] > 0 for r in rows)
    bad = runner.invoke(app, ["bench", "train", "--updates", "0"])
    assert bad.exit_code == 2 and "--updates must be >= 1" in bad.output
