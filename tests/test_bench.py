"""Smoke tests of ``capcli bench env`` and ``capcli bench train`` with tiny settings (not timings)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from capcli.cli import app
from capcli.study import ARCHS, ENVS

runner = CliRunner()
TINY = ["algo.num_envs=2", "algo.num_steps=4", "algo.num_minibatches=1", "algo.update_epochs=1", "arch.hidden=8"]


def test_bench_env_prints_a_row_per_env_and_batch_size():
    result = runner.invoke(app, ["bench", "env", "--json", "--seconds", "0.05", "--batch-sizes", "1,4"])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert {(r["env"], r["num_envs"]) for r in rows} >= {(e, b) for e in ENVS for b in (1, 4)}
    assert all(r["env_steps_per_s"] > 0 for r in rows)
    bad = runner.invoke(app, ["bench", "env", "--seconds", "0"])
    assert bad.exit_code == 2 and "--seconds must be > 0" in bad.output


def test_bench_train_prints_a_row_per_env_and_arch():
    result = runner.invoke(app, ["bench", "train", "--json", "--updates", "1", *TINY])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert {(r["env"], r["arch"]) for r in rows} >= {(e, a) for e in ENVS for a in ARCHS}
    assert all(r["num_envs"] == 2 and r["num_steps"] == 4 and r["end_to_end_sps"] > 0 for r in rows)
    bad = runner.invoke(app, ["bench", "train", "--updates", "0"])
    assert bad.exit_code == 2 and "--updates must be >= 1" in bad.output


def test_bench_train_runs_at_the_thread_counts_it_is_given():
    result = runner.invoke(app, ["bench", "train", "--json", "--updates", "1", "env=hsn", "arch=ca_mlp",
                                 "torch_threads=3,2", *TINY])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert [(r["env"], r["arch"], r["threads"]) for r in rows] == [("hsn", "ca_mlp", 2), ("hsn", "ca_mlp", 3)]
    bad = runner.invoke(app, ["bench", "train", "env=hsn", "torch_threads=0"])
    assert bad.exit_code == 2 and "torch_threads=0: expected whole numbers >= 1" in bad.output
    assert "Traceback" not in bad.output


def test_bench_train_of_a_pinned_preset_benches_the_presets_env():
    """hour_hmt sets HMT's own keys (env.variant=per_unit): its rows are HMT's, not a refused HSN row."""
    result = runner.invoke(app, ["bench", "train", "--json", "--updates", "1", "experiment=hour_hmt", "arch=ca_mlp",
                                 "torch_threads=1", *TINY])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert [(r["env"], r["arch"], r["num_envs"]) for r in rows] == [("hmt", "ca_mlp", 2)]


def test_bench_train_numbers_are_the_real_trainers(tmp_path):
    """A row is ``ppo.train`` itself (final checkpoint, progress.csv): its phase figures are the fastest of the
    trainer's own logged timings after the warm-up update, on the thread count it was asked for."""
    import csv

    import pytest
    import torch

    from capcli.bench.train import bench_one

    before = torch.get_num_threads()
    row = bench_one("hmt", "ca_mlp", 2, TINY, threads=1, run_dir=tmp_path)
    assert torch.get_num_threads() == before and row.threads == 1
    final = torch.load(tmp_path / "checkpoints" / "final.pt", weights_only=True)
    assert final["counters"]["steps"] == 3 * 8 and final["counters"]["updates"] == 3
    logged = list(csv.DictReader((tmp_path / "train" / "progress.csv").open()))
    assert [int(r["time/total_timesteps"]) for r in logged] == [8, 16, 24]
    assert "rollout/quota_met_mean" in logged[0]  # the trainer's episode stats (HMT's final_metrics)
    rollout_s = min(float(r["time/rollout_s"]) for r in logged[1:])
    update_s = min(float(r["time/update_s"]) for r in logged[1:])
    assert row.rollout_sps == pytest.approx(8 / rollout_s)
    assert row.update_sps == pytest.approx(8 / update_s)
    assert row.end_to_end_sps == pytest.approx(8 / (rollout_s + update_s))
    assert row.bound_sps > 0 and row.end_to_end_cpu_sps > 0


def test_flops_are_counted_from_the_products_shapes():
    """A 20-64-64-5 MLP on 5,184 rows: 2 x rows x (20 x 64 + 64 x 64 + 64 x 5) FLOPs forward, by hand."""
    import torch

    from capcli.bench.roofline import count_flops, matmul_gflops

    mlp = torch.nn.Sequential(torch.nn.Linear(20, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64), torch.nn.ReLU(),
                              torch.nn.Linear(64, 5))
    x = torch.randn(5184, 20)
    with torch.no_grad():
        assert count_flops(lambda: mlp(x)) == 2 * 5184 * (20 * 64 + 64 * 64 + 64 * 5)
    assert matmul_gflops(torch.float32, n=256, repeats=1) > 0


def test_bench_train_rows_carry_the_roofline():
    result = runner.invoke(app, ["bench", "train", "--json", "--updates", "1", "env=hmt", "arch=ca_gnn",
                                 "torch_threads=1", *TINY])
    assert result.exit_code == 0, result.output
    (row,) = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    # the update runs forward and backward of what the rollout runs forward: it does more arithmetic per step
    assert 0 < row["rollout_flops_per_step"] < row["update_flops_per_step"]
    assert row["peak_fp32_gflops"] > 0 and row["peak_bf16_gflops"] > 0
    assert abs(row["of_fp32_peak"] - row["gflops"] / row["peak_fp32_gflops"]) < 1e-9
