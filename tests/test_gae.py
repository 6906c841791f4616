"""GAE and n-step returns against sequences worked out by hand (see the comments)."""

import pytest
import torch

from capcli.ppo.functional import gae, nstep_returns

# One env, T = 5: step 1 terminates, step 3 is cut by the time limit (truncated).
REWARDS = torch.tensor([[1.0], [2.0], [3.0], [4.0], [5.0]])
VALUES = torch.tensor([[10.0], [20.0], [30.0], [40.0], [50.0]])
# next_values[t] = V(obs returned by step t): V(s1)=20, (terminal: ignored), V(s3)=40,
# V(final obs of the truncated episode)=7 (not V of the next reset obs), bootstrap V(s5)=60.
NEXT_VALUES = torch.tensor([[20.0], [99.0], [40.0], [7.0], [60.0]])
TERMINATED = torch.tensor([[False], [True], [False], [False], [False]])
DONE = torch.tensor([[False], [True], [False], [True], [False]])


def test_gae_by_hand():
    # gamma = lambda = 0.5. deltas: 1+10-10=1, 2-20=-18, 3+20-30=-7, 4+3.5-40=-32.5, 5+30-50=-15
    # A4=-15, A3=-32.5 (done), A2=-7+0.25*-32.5=-15.125, A1=-18 (done), A0=1+0.25*-18=-3.5
    adv, ret = gae(REWARDS, VALUES, NEXT_VALUES, TERMINATED, DONE, gamma=0.5, lam=0.5)
    assert torch.allclose(adv[:, 0], torch.tensor([-3.5, -18.0, -15.125, -32.5, -15.0]))
    assert torch.allclose(ret, adv + VALUES)


def test_gae_truncation_uses_final_obs_value_not_zero():
    adv, _ = gae(REWARDS, VALUES, NEXT_VALUES, TERMINATED, DONE, gamma=0.5, lam=0.5)
    as_terminal, _ = gae(REWARDS, VALUES, NEXT_VALUES, DONE, DONE, gamma=0.5, lam=0.5)
    assert adv[3, 0] == pytest.approx(-32.5)
    assert as_terminal[3, 0] == pytest.approx(4.0 - 40.0)


def test_gae_broadcasts_team_reward_over_robots():
    values = VALUES.unsqueeze(-1).expand(5, 1, 3).clone()
    values[..., 1] += 1.0
    next_values = NEXT_VALUES.unsqueeze(-1).expand(5, 1, 3)
    adv, _ = gae(REWARDS, values, next_values, TERMINATED, DONE, gamma=0.5, lam=0.5)
    assert adv.shape == (5, 1, 3)
    assert torch.allclose(adv[..., 0, 0], torch.tensor([-3.5, -18.0, -15.125, -32.5, -15.0]))
    shifted, _ = gae(REWARDS, VALUES + 1.0, NEXT_VALUES, TERMINATED, DONE, gamma=0.5, lam=0.5)
    assert torch.allclose(adv[..., 1], shifted)


def test_nstep_by_hand():
    # gamma 0.5, n 2. G0 = 1 + .5*2 (t1 terminates: no bootstrap) = 2; G1 = 2;
    # G2 = 3 + .5*4 + .25*7 (truncated at t3: final-obs value) = 6.75; G3 = 4 + .5*7 = 7.5;
    # G4 = 5 + .5*60 (rollout end) = 35.
    g = nstep_returns(REWARDS, NEXT_VALUES, TERMINATED, DONE, gamma=0.5, n=2)
    assert torch.allclose(g[:, 0], torch.tensor([2.0, 2.0, 6.75, 7.5, 35.0]))
    g3 = nstep_returns(REWARDS, NEXT_VALUES, TERMINATED, DONE, gamma=0.5, n=3)
    assert torch.allclose(g3[:, 0], torch.tensor([2.0, 2.0, 6.75, 7.5, 35.0]))


def test_nstep_without_episode_ends():
    # rewards 1, next values (2, 2, 2, 2, 8), gamma .5, n 3:
    # G0 = 1.75 + .125*2 = 2, G1 = 1.75 + .125*2 = 2, G2 = 1.75 + .125*8 = 2.75,
    # G3 = 1.5 + .25*8 = 3.5 (rollout end), G4 = 1 + .5*8 = 5.
    rewards = torch.ones(5, 1)
    next_values = torch.tensor([[2.0], [2.0], [2.0], [2.0], [8.0]])
    no = torch.zeros(5, 1, dtype=torch.bool)
    g = nstep_returns(rewards, next_values, no, no, gamma=0.5, n=3)
    assert torch.allclose(g[:, 0], torch.tensor([2.0, 2.0, 2.75, 3.5, 5.0]))


def test_one_step_return_equals_td0_and_gae_lambda0():
    torch.manual_seed(0)
    T, B = 7, 3
    rewards, values, next_values = torch.randn(T, B), torch.randn(T, B), torch.randn(T, B)
    terminated = torch.rand(T, B) < 0.2
    done = terminated | (torch.rand(T, B) < 0.2)
    g = nstep_returns(rewards, next_values, terminated, done, gamma=0.9, n=1)
    assert torch.allclose(g, rewards + 0.9 * (~terminated) * next_values)
    _, ret = gae(rewards, values, next_values, terminated, done, gamma=0.9, lam=0.0)
    assert torch.allclose(ret, g, atol=1e-6)


def test_nstep_rejects_n0():
    with pytest.raises(ValueError, match="n >= 1"):
        nstep_returns(REWARDS, NEXT_VALUES, TERMINATED, DONE, 0.5, 0)


def test_log_softmax_matches_torch_values_and_gradients():
    from capcli.ppo.functional import log_softmax

    g = torch.Generator().manual_seed(0)
    # Large logits too: the max shift must keep exp from overflowing.
    logits = torch.cat([torch.randn(50, 4, 5, generator=g), 1e4 * torch.randn(2, 4, 5, generator=g)])
    ours, ref = logits.clone().requires_grad_(), logits.clone().requires_grad_()
    out, expected = log_softmax(ours), torch.log_softmax(ref, -1)
    assert torch.isfinite(out).all()
    assert torch.allclose(out, expected, rtol=1e-6, atol=1e-6)
    weights = torch.randn(out.shape, generator=g)
    (out * weights).sum().backward()
    (expected * weights).sum().backward()
    assert torch.allclose(ours.grad, ref.grad, rtol=1e-5, atol=1e-6)
