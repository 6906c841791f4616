"""arch.aggregation=mean (issue 22 §5): the neighbours' sum divided by their count, so a GNN's graph layer sees
the same scale on a 15-robot team as on the 4-robot teams it trained on; the paper's sum grows with the team."""

import pytest
import torch

from capcli.envs.api import Team
from capcli.orchestration.config import compose
from capcli.policies.features import Extra
from capcli.policies.gnn import GNNActor

torch.set_num_threads(1)


def _identical_team(actor: GNNActor, n: int) -> torch.Tensor:
    """Logits of ``n`` robots with one and the same observation and capability, fully connected."""
    torch.manual_seed(0)
    obs = torch.rand(1, 1, actor.obs_dim).expand(1, n, actor.obs_dim)
    caps = torch.tensor([[0.5, 0.25]]).expand(1, n, 2)
    adjacency = ~torch.eye(n, dtype=torch.bool)[None]
    return actor(obs, Team(caps, torch.zeros(1, n, dtype=torch.long)), adjacency)


def test_mean_aggregation_is_the_same_at_any_team_size_and_the_sum_is_not():
    torch.manual_seed(1)
    mean = GNNActor(12, 2, Extra.CAPABILITY, True, 16, "mean")
    paper = GNNActor(12, 2, Extra.CAPABILITY, True, 16, "paper")
    paper.load_state_dict(mean.state_dict())  # the same weights: only the aggregation differs
    assert torch.allclose(_identical_team(mean, 4)[0, 0], _identical_team(mean, 15)[0, 0], atol=1e-6)
    assert not torch.allclose(_identical_team(paper, 4)[0, 0], _identical_team(paper, 15)[0, 0], atol=1e-3)
    # with one neighbour the mean is the sum
    assert torch.allclose(_identical_team(mean, 2), _identical_team(paper, 2), atol=1e-6)


def test_mean_is_a_config_choice_and_others_are_named():
    assert compose(["arch=ca_gnn", "arch.aggregation=mean"]).arch.aggregation == "mean"
    with pytest.raises(Exception, match="arch.aggregation must be 'paper', 'reference' or 'mean'"):
        compose(["arch=ca_gnn", "arch.aggregation=max"])
