"""HMT's per_unit reward (known answers), the scripted strategies that show what each rule pays
for, and the per-episode quota statistics of the training log."""

import pytest
import torch

from capcli.envs import Team, make_env
from capcli.envs.hmt import CONCRETE_DEPOT, LUMBER_DEPOT, SITE
from capcli.envs.scripted import play, scripted_actions
from capcli.envs.teams import sample_split

STOP = torch.zeros(1, 2, dtype=torch.long)


def _env(variant, caps=((0.7, 0.0), (0.0, 0.4)), quotas=(1.0, 1.0)):
    env = make_env("hmt", 1, 2, variant=variant)
    env.reset(Team(torch.tensor([caps]), torch.tensor([[0, 1]])))
    state = env.state_dict()
    state["quotas"] = torch.tensor([quotas])
    env.load_state_dict(state)
    return env


def _teleport(env, p0, p1):
    state = env.state_dict()
    state["pos"] = torch.tensor([[p0, p1]], dtype=torch.float32)
    state["vel"] = torch.zeros(1, 2, 2)
    env.load_state_dict(state)
    return env.step(STOP)


def test_per_unit_scripted_episode():
    env = _env("per_unit")
    rewards, flags = [], []
    script = [(LUMBER_DEPOT, CONCRETE_DEPOT), (SITE, SITE), (LUMBER_DEPOT, CONCRETE_DEPOT), (SITE, SITE),
              ((0.0, 0.0), CONCRETE_DEPOT), ((0.0, 0.0), SITE)]
    for p0, p1 in script:
        result = _teleport(env, p0, p1)
        rewards.append(result.reward.item())
        flags.append(result.terminated.item())
    # 1: pickups 0.25 x (0.7 + 0.4) = 0.275, time -0.01
    # 2: drops of 0.7 lumber and 0.4 concrete, all needed: 0.75 x 1.1 = 0.825, time -0.01
    # 3: pickups again, both quotas unmet: 0.275 - 0.01
    # 4: lumber 0.7 + 0.7 = 1.4: 0.3 useful, 0.4 surplus; concrete 0.8: all useful
    #    0.75 x (0.3 + 0.4) - 0.10 x 0.4 - 0.01
    # 5: concrete pickup 0.25 x 0.4 - 0.01; 6: drop 0.4 of which 0.2 useful, 0.2 surplus, done:
    #    0.75 x 0.2 - 0.10 x 0.2, no time penalty
    expected = [0.265, 0.815, 0.265, 0.525 - 0.04 - 0.01, 0.1 - 0.01, 0.15 - 0.02]
    assert rewards == pytest.approx(expected, abs=1e-5)
    assert flags == [False] * 5 + [True]


def test_per_unit_pays_no_more_for_small_loads():
    """Two robots deliver the same lumber quota in loads of 1.0 and of 0.1: the same total pay."""
    totals = []
    for cap in (1.0, 0.1):
        env = _env("per_unit", caps=((cap, 0.0), (0.0, 1.0)), quotas=(1.0, 1.0))
        total = 0.0
        _teleport(env, LUMBER_DEPOT, SITE)
        for _ in range(round(1.0 / cap)):
            total += _teleport(env, SITE, SITE).reward.item() + 0.01
            total += _teleport(env, LUMBER_DEPOT, SITE).reward.item() + 0.01
        totals.append(total)
    # loads of 0.1 earn 10 pickups of 0.025 = the one pickup of 1.0 (the last pickup is after the fill)
    assert totals[0] == pytest.approx(0.75, abs=1e-4)
    assert totals[1] == pytest.approx(0.75 + 0.25 * 0.9, abs=1e-4)


@pytest.fixture(scope="module")
def new_teams():
    return sample_split("hmt", "new-teams", 4, 400, seed=1)


def test_scripted_finish_meets_quotas_more_often(new_teams):
    finish, stall = play(new_teams, "finish", "paper"), play(new_teams, "stall", "paper")
    assert finish.quota_met > stall.quota_met + 0.2
    assert finish.mean_steps < stall.mean_steps


def test_paper_text_pays_stalling_per_unit_pays_finishing(new_teams):
    """The finding of docs/hmt_reward.md: the paper's per-event rewards pay a team more for
    delivering small loads and not finishing; per_unit pays finishing."""
    paper = {s: play(new_teams, s, "paper").mean_discounted_return for s in ("finish", "stall")}
    per_unit = {s: play(new_teams, s, "per_unit").mean_discounted_return for s in ("finish", "stall")}
    assert paper["stall"] > paper["finish"] + 0.5
    assert per_unit["finish"] > per_unit["stall"] + 1.0


def test_scripted_actions_are_valid_and_reject_unknown(new_teams):
    env = make_env("hmt", 400, 4)
    env.reset(new_teams)
    actions = scripted_actions(env, "finish")
    assert actions.shape == (400, 4) and int(actions.min()) >= 0 and int(actions.max()) <= 4
    with pytest.raises(ValueError, match="unknown strategy"):
        scripted_actions(env, "dance")


def test_per_unit_is_hmt_only():
    with pytest.raises(ValueError, match="unknown variant 'per_unit' for hsn"):
        make_env("hsn", 1, 2, variant="per_unit")
