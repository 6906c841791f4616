"""Training-log episode statistics: HMT's quota met is counted per episode, not per step."""

import torch

from capcli.rollout import EpisodeStats


def test_final_metrics_take_the_last_step_and_steps_to_quota_counts_unfinished_as_max():
    stats = EpisodeStats(2, ("quota_met", "surplus"), torch.device("cpu"), final_metrics=("quota_met",), max_steps=4)
    # env 0 meets its quota at step 3; env 1 runs out of time at step 4
    for t in range(4):
        met = torch.tensor([1.0 if t == 2 else 0.0, 0.0])
        done = torch.tensor([t == 2, t == 3])
        stats.step(torch.tensor([1.0, 2.0]), {"quota_met": met, "surplus": torch.tensor([0.5, t * 1.0])}, done,
                   bool(done.any()))
    out = stats.read()
    assert out["episodes"] == 2
    assert out["quota_met"] == 0.5  # one of two episodes, not 1/3 or 1/4
    assert out["steps_to_quota"] == (3 + 4) / 2
    assert out["length"] == (3 + 4) / 2 and out["return"] == (3 * 1.0 + 4 * 2.0) / 2
    assert out["surplus"] == (0.5 + (0 + 1 + 2 + 3) / 4) / 2  # per-step mean, then over episodes


def test_training_log_of_a_real_hmt_run_has_per_episode_quota(tmp_path):
    from capcli.config import compose
    from capcli.ppo import train

    cfg = compose(["env=hmt", "arch=ca_mlp", "experiment=smoke", "algo.total_steps=2000", "algo.num_steps=100"])
    train(cfg, tmp_path)
    import pandas as pd

    log = pd.read_csv(tmp_path / "train" / "progress.csv")
    assert {"rollout/quota_met_mean", "rollout/steps_to_quota_mean"} <= set(log.columns)
    rows = log.dropna(subset=["rollout/steps_to_quota_mean"])
    assert len(rows) and rows["rollout/steps_to_quota_mean"].between(1, 100).all()
    assert rows["rollout/quota_met_mean"].between(0, 1).all()
