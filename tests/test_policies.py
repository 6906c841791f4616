"""The five actor architectures and the centralised critic: shapes, sizes, equivariance, information flow."""

import pytest
import torch

from capcli.envs import make_env
from capcli.envs.api import POOL_SIZE, Team
from capcli.envs.teams import pool
from capcli.policies import ARCHS, get_arch, make_actor, make_critic
from capcli.ppo.functional import categorical_logprob_entropy, clipped_policy_loss, value_loss

torch.set_num_threads(1)
GRAPH_ARCHS = [name for name, spec in ARCHS.items() if spec.graph]


def pool_team(env: str, B: int, N: int, seed: int = 0) -> Team:
    g = torch.Generator().manual_seed(seed)
    p = pool(env)
    ids = torch.randint(0, POOL_SIZE, (B, N), generator=g)
    return Team(p.capabilities[0, ids], ids)


def test_registry_flags():
    assert set(ARCHS) == {"id_mlp", "id_gnn", "ca_mlp", "ca_gnn", "ca_cc_gnn"}
    assert [n for n, s in ARCHS.items() if s.uses_ids] == ["id_mlp", "id_gnn"]
    assert all(s.uses_ids != s.uses_capabilities for s in ARCHS.values())
    assert set(GRAPH_ARCHS) == {"id_gnn", "ca_gnn", "ca_cc_gnn"}


def test_unknown_arch_names_valid_ones():
    with pytest.raises(ValueError, match="valid: id_mlp, id_gnn, ca_mlp, ca_gnn, ca_cc_gnn"):
        make_actor("transformer", 2, 1)


@pytest.mark.parametrize("arch", ["id_mlp", "id_gnn"])
def test_id_arch_rejects_robots_outside_the_pool(arch):
    actor = make_actor(arch, 2, 1)
    team = pool_team("hsn", 2, 3)
    team = Team(team.capabilities, team.ids.clone().index_fill_(1, torch.tensor([1]), -1))
    adjacency = ~torch.eye(3, dtype=torch.bool).expand(2, 3, 3)
    with pytest.raises(ValueError, match="ID architectures need pool robots"):
        actor(torch.zeros(2, 3, 2), team, adjacency)
    with pytest.raises(ValueError, match="ID architectures need pool robots"):
        get_arch(arch).check_team(team)
    get_arch("ca_gnn").check_team(team)  # capability-aware: fine


@pytest.mark.parametrize("env_name", ["hsn", "hmt"])
@pytest.mark.parametrize("arch", list(ARCHS))
def test_forward_and_one_update_for_every_team_size(env_name, arch):
    for N in (3, 4, 5, 8):
        env = make_env(env_name, 3, N, seed=N)
        team = pool_team(env_name, 3, N, seed=N)
        obs = env.reset(team)
        actor = make_actor(arch, env.obs_dim, env.cap_dim)
        critic = make_critic(arch, env.obs_dim, env.cap_dim, N)
        logits = actor(obs, env.team, env.adjacency)
        values = critic(obs, env.team)
        assert logits.shape == (3, N, 5) and values.shape == (3, N)
        actions = logits.argmax(-1)
        env.step(actions)  # actions are what the env accepts
        params = list(actor.parameters()) + list(critic.parameters())
        before = [p.detach().clone() for p in params]
        opt = torch.optim.Adam(params, lr=1e-2)
        logprob, entropy = categorical_logprob_entropy(logits, actions)
        adv = torch.randn(3, N)
        loss = clipped_policy_loss(logprob, logprob.detach() - 0.1, adv, 0.2).loss - 0.01 * entropy.mean()
        loss = loss + value_loss(values, values.detach(), torch.randn(3, N), None)
        opt.zero_grad()
        loss.backward()
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in params)
        opt.step()
        assert all(not torch.equal(b, p) for b, p in zip(before, params))


@pytest.mark.parametrize("arch", list(ARCHS))
def test_actors_are_permutation_equivariant(arch):
    torch.manual_seed(0)
    B, N = 4, 6
    actor = make_actor(arch, 16, 2)
    obs = torch.randn(B, N, 16)
    team = Team(torch.rand(B, N, 2), torch.randint(0, POOL_SIZE, (B, N)))
    adjacency = torch.rand(B, N, N) < 0.5
    adjacency = (adjacency | adjacency.transpose(1, 2)) & ~torch.eye(N, dtype=torch.bool)
    perm = torch.randperm(N)
    out = actor(obs, team, adjacency)
    permuted = actor(obs[:, perm], Team(team.capabilities[:, perm], team.ids[:, perm]), adjacency[:, perm][:, :, perm])
    assert torch.allclose(permuted, out[:, perm], atol=1e-6)


@pytest.mark.parametrize("arch", list(ARCHS))
def test_only_gnns_listen_to_the_graph(arch):
    torch.manual_seed(0)
    B, N = 2, 4
    actor = make_actor(arch, 2, 1)
    obs, team = torch.randn(B, N, 2), pool_team("hsn", B, N)
    full = ~torch.eye(N, dtype=torch.bool).expand(B, N, N)
    none = torch.zeros(B, N, N, dtype=torch.bool)
    changed = not torch.allclose(actor(obs, team, full), actor(obs, team, none))
    assert changed == get_arch(arch).graph


def test_gnn_sums_neighbours_and_self():
    torch.manual_seed(0)
    actor = make_actor("ca_cc_gnn", 2, 1)
    obs, team = torch.randn(1, 3, 2), pool_team("hsn", 1, 3)
    # robot 0 hears robot 1 only: its logits equal those of a 2-robot team (0, 1) fully connected.
    adjacency = torch.tensor([[[False, True, False], [True, False, True], [False, True, False]]])
    two = actor(obs[:, :2], Team(team.capabilities[:, :2], team.ids[:, :2]),
                ~torch.eye(2, dtype=torch.bool).unsqueeze(0))
    assert torch.allclose(actor(obs, team, adjacency)[:, 0], two[:, 0], atol=1e-6)


@pytest.mark.parametrize("arch, reaches_graph", [("ca_gnn", False), ("ca_cc_gnn", True)])
def test_capability_path(arch, reaches_graph):
    torch.manual_seed(0)
    B, N = 3, 4
    actor = make_actor(arch, 2, 1)
    caps = torch.rand(B, N, 1, requires_grad=True)
    team = Team(caps, torch.full((B, N), -1))
    seen = {}
    actor.encoder.register_forward_hook(lambda m, i, o: seen.__setitem__("enc", o))
    actor.phi.register_forward_hook(lambda m, i, o: seen.__setitem__("phi", o))
    logits = actor(torch.randn(B, N, 2), team, ~torch.eye(N, dtype=torch.bool).expand(B, N, N))
    for name in ("enc", "phi"):
        (grad,) = torch.autograd.grad(seen[name].sum(), caps, retain_graph=True, allow_unused=True)
        got = grad is not None and bool(grad.abs().sum() > 0)
        assert got == reaches_graph, name
    (grad,) = torch.autograd.grad(logits.sum(), caps)
    assert grad.abs().sum() > 0  # the head always sees the capability


def test_critic_equals_one_linear_over_the_concatenation():
    torch.manual_seed(0)
    B, N = 5, 4
    critic = make_critic("ca_cc_gnn", 2, 1, N)
    obs, team = torch.randn(B, N, 2), pool_team("hsn", B, N)
    x = torch.cat([obs, team.capabilities], -1).flatten(1)  # (B, N*3)
    w = torch.cat([critic.joint.weight, critic.index.T], dim=1)  # (H, N*3 + N)
    expected = []
    for i in range(N):
        inp = torch.cat([x, torch.nn.functional.one_hot(torch.full((B,), i), N).float()], -1)
        expected.append(critic.rest(inp @ w.T + critic.joint.bias).squeeze(-1))
    assert torch.allclose(critic(obs, team), torch.stack(expected, 1), atol=1e-5)


def test_critic_sees_everyone_and_is_tied_to_its_team_size():
    torch.manual_seed(0)
    critic = make_critic("id_mlp", 2, 1, 4)
    obs, team = torch.randn(2, 4, 2), pool_team("hsn", 2, 4)
    moved = obs.clone()
    moved[:, 3] += 1.0
    v, v_moved = critic(obs, team), critic(moved, team)
    assert not torch.allclose(v[:, 0], v_moved[:, 0])  # robot 0's value depends on robot 3
    assert not torch.allclose(v[:, 0], v[:, 1])  # index one-hot tells robots apart
    with pytest.raises(ValueError, match="teams of 4"):
        critic(torch.randn(2, 5, 2), pool_team("hsn", 2, 5))


@pytest.mark.parametrize("arch", list(ARCHS))
def test_prebuilt_inputs_give_the_same_outputs(arch):
    # PPO builds the actor inputs once per update and feeds them to both networks, with the
    # adjacency as 0/1 floats: outputs must be exactly those of the plain forward calls.
    B, N = 6, 4
    env = make_env("hmt", B, N, seed=1)
    obs = env.reset(env.team)
    actor, critic = make_actor(arch, env.obs_dim, env.cap_dim), make_critic(arch, env.obs_dim, env.cap_dim, N)
    adjacency = torch.rand(B, N, N, generator=torch.Generator().manual_seed(0)) < 0.5
    x = actor.inputs(obs, env.team)
    assert x.shape == (B, N, env.obs_dim + (POOL_SIZE if get_arch(arch).uses_ids else env.cap_dim))
    assert torch.equal(actor.forward_inputs(x, adjacency.float()), actor(obs, env.team, adjacency))
    assert torch.equal(critic.forward_inputs(x), critic(obs, env.team))
