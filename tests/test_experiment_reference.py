"""experiment=reference composes to the authors' code's settings, each asserted."""

import pytest

from capcli.config import compose


@pytest.mark.parametrize("env", ["hmt", "hsn"])
def test_reference_experiment_is_the_authors_code(env):
    cfg = compose([f"env={env}", "experiment=reference"])
    assert cfg.env.variant == "reference"
    assert cfg.arch.aggregation == "reference"
    a = cfg.algo
    assert (a.advantage, a.nstep, a.target_update_every) == ("nstep", 5, 200)
    assert a.norm_adv is False
    assert (a.update_epochs, a.num_minibatches) == (4, 1)  # full-batch epochs
    assert (a.learning_rate, a.gamma, a.clip_coef, a.ent_coef, a.max_grad_norm) == (5e-4, 0.99, 0.2, 0.01, 10.0)
    assert (a.num_envs, a.num_steps) == (64, 100)  # HMT: 64 parallel envs, whole 100-step episodes
    assert a.resample_every == 5
    assert cfg.experiment.name == "reference"


def test_paper_experiment_stays_the_papers_text():
    cfg = compose(["env=hmt", "experiment=paper"])
    assert cfg.env.variant == "paper" and cfg.arch.aggregation == "paper"
    assert cfg.algo.total_steps == 40_000_000
