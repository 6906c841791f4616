"""experiment=reference composes to the authors' code's settings, each asserted."""

import pytest

from capcli.orchestration.config import compose


@pytest.mark.parametrize("env", ["hmt", "hsn"])
def test_reference_experiment_is_the_authors_code(env):
    cfg = compose([f"env={env}", "experiment=reference"])
    assert cfg.env.variant == "reference"
    assert cfg.arch.aggregation == "reference"
    a = cfg.algo
    assert (a.advantage, a.nstep, a.target_update_every) == ("nstep", 5, 200)
    assert a.norm_adv is False
    assert a.bootstrap_truncation is False  # time-limit ends were stored as terminal
    assert a.advantages_per_epoch is True
    assert (a.update_epochs, a.num_minibatches) == (4, 1)  # full-batch epochs
    assert (a.learning_rate, a.gamma, a.clip_coef, a.ent_coef, a.max_grad_norm) == (5e-4, 0.99, 0.2, 0.01, 10.0)
    assert (a.num_envs, a.num_steps) == (64, 100)  # HMT: 64 parallel envs, whole 100-step episodes
    assert a.resample_every == 5
    assert cfg.experiment.name == "reference"


def test_paper_experiment_stays_the_papers_text():
    cfg = compose(["env=hmt", "experiment=paper"])
    assert cfg.env.variant == "paper" and cfg.arch.aggregation == "paper"
    assert cfg.algo.total_steps == 40_000_000


def test_reference_algo_options_train_and_change_the_targets(tmp_path):
    """Both authors' options run end to end, and treating truncation as terminal changes the returns."""
    import torch

    from capcli.ppo import advantages, build_parts
    from capcli.ppo.rollout import EpisodeStats, collect

    cfg = compose(["env=hmt", "experiment=smoke", "algo.num_steps=120"])
    parts = build_parts(cfg, torch.device("cpu"))
    from capcli.ppo.rollout import Rollout

    env = parts.env
    buf = Rollout.allocate(120, cfg.algo.num_envs, cfg.env.team_size, env.obs_dim, env.cap_dim, parts.device)
    stats = EpisodeStats(cfg.algo.num_envs, env.metric_names, parts.device)
    collect(parts, buf, env.reset(parts.resampler.team), stats)
    assert bool((buf.done & ~buf.terminated).any())  # some time-limit ends in the rollout
    import dataclasses

    _, _, with_bootstrap = advantages(parts, buf, cfg.algo)
    _, _, as_terminal = advantages(parts, buf, dataclasses.replace(cfg.algo, bootstrap_truncation=False))
    truncated = (buf.done & ~buf.terminated)
    assert not torch.allclose(with_bootstrap[truncated], as_terminal[truncated])

    from capcli.ppo import train
    from capcli.store.runs import RunDir

    cfg = compose(["env=hmt", "experiment=smoke", "algo.advantages_per_epoch=true", "algo.bootstrap_truncation=false"])
    result = train(cfg, RunDir(tmp_path))
    assert result.steps >= cfg.algo.total_steps


@pytest.mark.parametrize("overrides, message", [
    (["env=hsn", "env.variant=per_unit"], "env.variant must be one of \\['paper', 'reference'\\] for env hsn"),
    (["arch.aggregation=max"], "arch.aggregation must be 'paper', 'reference' or 'mean'"),
])
def test_unknown_variant_or_aggregation_fails_at_composition(overrides, message):
    from capcli.errors import UserError

    with pytest.raises((UserError, ValueError), match=message):
        compose(overrides)
