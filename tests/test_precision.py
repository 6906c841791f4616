"""algo.precision=bf16 (issue 32 §2): the networks' products run in bf16, everything PPO keeps stays fp32,
a resume is exact, and fp32 runs keep the digest they had before the key existed."""

import dataclasses

import pytest
import torch
from test_ppo import load, same_state, tiny  # tests/ is on the path, as for tests/faults' faults_common

from capcli.orchestration.config import compose
from capcli.ppo import train
from capcli.ppo.parts import autocast, build_parts
from capcli.store.identity import config_digest
from capcli.store.runs import RunDir

torch.set_num_threads(1)


@pytest.mark.parametrize("arch", ["ca_mlp", "ca_cc_gnn"])
def test_bf16_runs_the_products_in_bf16_and_keeps_fp32_state(tmp_path, arch):
    cfg = tiny(arch=arch, precision="bf16")
    parts = build_parts(cfg, torch.device("cpu"))
    obs = parts.env.reset(parts.resampler.team)
    with autocast("bf16", parts.device):
        logits = parts.actor(obs, parts.resampler.team, parts.env.adjacency)
    assert logits.dtype == torch.bfloat16
    with autocast("fp32", parts.device):
        assert parts.actor(obs, parts.resampler.team, parts.env.adjacency).dtype == torch.float32

    train(cfg, RunDir(tmp_path / "run"))
    state = load(RunDir(tmp_path / "run").final_checkpoint)
    tensors = [v for part in ("actor", "critic") for v in state[part].values()]
    assert tensors and all(t.dtype == torch.float32 and t.isfinite().all() for t in tensors)
    moments = [v for s in state["optimizer"]["state"].values() for k, v in s.items() if k != "step"]
    assert moments and all(t.dtype == torch.float32 for t in moments)


def test_bf16_and_fp32_train_differently_but_each_resumes_exactly(tmp_path):
    full = tiny(precision="bf16")
    train(full, RunDir(tmp_path / "full"))
    half = tiny(precision="bf16", total_steps=3 * 8 * 16)
    train(half, RunDir(tmp_path / "resumed"))
    train(full, RunDir(tmp_path / "resumed"))
    a = load(RunDir(tmp_path / "full").final_checkpoint)
    b = load(RunDir(tmp_path / "resumed").final_checkpoint)
    assert same_state(a["actor"], b["actor"])
    train(tiny(), RunDir(tmp_path / "fp32"))
    c = load(RunDir(tmp_path / "fp32").final_checkpoint)
    assert not same_state(a["actor"], c["actor"])  # bf16 rounding moves the weights


def test_fp32_digest_is_the_one_from_before_the_key(tmp_path):
    with_key = compose(["env=hsn", "arch=ca_mlp"])
    stored = dataclasses.asdict(with_key)
    del stored["algo"]["precision"]  # a config.yaml written before algo.precision existed
    assert config_digest(stored) == config_digest(dataclasses.asdict(with_key))
    bf16 = dataclasses.asdict(compose(["env=hsn", "arch=ca_mlp", "algo.precision=bf16"]))
    assert config_digest(bf16) != config_digest(stored)


def test_unknown_precision_is_named():
    with pytest.raises(Exception, match=r"algo.precision must be one of \['fp32', 'bf16'\], got 'fp16'"):
        compose(["algo.precision=fp16"])
