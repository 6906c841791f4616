"""The GPU path (issue 21 §3): ``device=cuda`` end to end where there is a GPU, and one clear refusal where there
is none. The CUDA tests skip with a reason on a machine without one; the refusals run everywhere else."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from capcli.cli import app
from capcli.envs.device import resolve_device
from capcli.store.episodes import read_episode_table
from capcli.store.runs import RunDir

runner = CliRunner()
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: the refusal cannot happen")


def cli(*args: str):
    return runner.invoke(app, list(args))


def test_device_names_are_checked_before_anything_is_built():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device 'gpu'; use cpu, cuda, cuda:<index> or auto"):
        resolve_device("gpu")
    with pytest.raises(ValueError, match="capcli runs on cpu or cuda"):
        resolve_device("meta")


@no_cuda
def test_cuda_where_there_is_none_is_one_message_from_each_command(tmp_path):
    root = tmp_path / "store"
    result = cli("train", "experiment=smoke", "env=hsn", "arch=ca_mlp", "device=cuda", f"store.root={root}")
    assert result.exit_code != 0 and "CUDA is not available" in result.output
    result = cli("train", "experiment=smoke", "env=hsn", "arch=ca_mlp", f"store.root={root}")
    assert result.exit_code == 0, result.output
    for command in (["evaluate", "--store", str(root), "--split", "new-teams", "--teams", "2", "--episodes", "1",
                     "--device", "cuda"],
                    ["bench", "env", "--seconds", "0.1", "--batch-sizes", "1", "--device", "cuda"]):
        result = cli(*command)
        assert result.exit_code == 2, result.output
        assert "--device: device 'cuda' asked for, but CUDA is not available here" in result.output
        assert "Traceback" not in result.output
    assert not RunDir.of(root, "smoke", "hsn", "ca_mlp", 0).eval_path("new-teams").exists()


@cuda
def test_train_evaluate_and_report_on_cuda_match_the_cpu_path(tmp_path):
    stores = {}
    for device in ("cpu", "cuda"):
        root = tmp_path / device
        result = cli("train", "experiment=smoke", "env=hsn", "arch=ca_cc_gnn", f"device={device}", f"store.root={root}")
        assert result.exit_code == 0, result.output
        result = cli("evaluate", "--store", str(root), "--split", "new-teams", "--teams", "4", "--episodes", "2",
                     "--device", device)
        assert result.exit_code == 0, result.output
        stores[device] = root
    returns = {d: read_episode_table(RunDir.of(r, "smoke", "hsn", "ca_cc_gnn", 0).eval_path("new-teams"))
               .column("return").to_pylist() for d, r in stores.items()}
    # kernels differ in the last bits, so the runs are close, not equal
    assert len(returns["cuda"]) == len(returns["cpu"])
    assert abs(sum(returns["cuda"]) - sum(returns["cpu"])) / abs(sum(returns["cpu"])) < 0.25
    result = cli("report", "--store", str(stores["cuda"]), "--out", str(tmp_path / "report"), "--allow-unfinished")
    assert result.exit_code == 0, result.output


@cuda
def test_bench_env_and_bench_train_run_on_cuda():
    result = cli("bench", "env", "--json", "--seconds", "0.2", "--batch-sizes", "1024", "--device", "cuda")
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.output.splitlines() if line.startswith("{")]
    assert rows and all(r["device"].startswith("cuda") and r["env_steps_per_s"] > 0 for r in rows)
    result = cli("bench", "train", "--json", "--updates", "1", "device=cuda", "algo.num_envs=64")
    assert result.exit_code == 0, result.output
