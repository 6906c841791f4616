"""The authors' GNN aggregation (arch.aggregation=reference) against a hand-written sum-then-phi."""

import pytest
import torch

from capcli.envs.api import Team
from capcli.policies import make_actor


def test_reference_aggregation_equals_sum_then_phi():
    torch.manual_seed(0)
    actor = make_actor("ca_cc_gnn", 3, 1, hidden=8, aggregation="reference")
    assert all(layer.bias is None for layer in actor.phi if isinstance(layer, torch.nn.Linear))
    obs = torch.randn(1, 3, 3)
    team = Team(torch.tensor([[[0.3], [0.5], [0.2]]]), torch.tensor([[0, 1, 2]]))
    # A path graph 0 - 1 - 2: robot 1 hears 0 and 2, the ends hear robot 1 only.
    adjacency = torch.tensor([[[False, True, False], [True, False, True], [False, True, False]]])
    x = torch.cat([obs, team.capabilities], -1)[0]
    e = torch.relu(x @ actor.encoder[0].weight.T + actor.encoder[0].bias)
    W1, W2 = actor.phi[0].weight, actor.phi[2].weight
    sums = torch.stack([e[1], e[0] + e[2], e[1]])  # neighbours only, no self term
    h = torch.relu(sums @ W1.T) @ W2.T  # bias-free phi, no outer ReLU
    head = actor.head
    expected = head[2](torch.relu(head[0](torch.cat([e, h], -1))))
    assert torch.allclose(actor(obs, team, adjacency)[0], expected, atol=1e-6)


def test_paper_aggregation_differs_and_bad_name_is_rejected():
    torch.manual_seed(0)
    paper = make_actor("ca_cc_gnn", 3, 1, hidden=8)
    assert paper.phi[0].bias is not None
    with pytest.raises(ValueError, match="unknown GNN aggregation 'max'"):
        make_actor("ca_gnn", 3, 1, aggregation="max")
