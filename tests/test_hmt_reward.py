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
    # 3: pickups again, paid for what is still needed: lumber 0.3 of 0.7, concrete 0.4 of 0.4:
    #    0.25 x 0.7 - 0.01
    # 4: lumber 0.7 + 0.7 = 1.4: 0.3 useful, 0.4 surplus; concrete 0.8: all useful
    #    0.75 x (0.3 + 0.4) - 0.10 x 0.4 - 0.01
    # 5: concrete pickup, 0.2 of 0.4 needed: 0.25 x 0.2 - 0.01; 6: drop 0.4 of which 0.2 useful,
    #    0.2 surplus, done: 0.75 x 0.2 - 0.10 x 0.2, no time penalty
    expected = [0.265, 0.815, 0.175 - 0.01, 0.525 - 0.04 - 0.01, 0.05 - 0.01, 0.15 - 0.02]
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


def _team4(caps, quotas, delivered=(0.0, 0.0), loads=None):
    env = make_env("hmt", 1, 4, variant="per_unit")
    env.reset(Team(torch.tensor([caps]), torch.tensor([[0, 1, 2, 3]])))
    state = env.state_dict()
    state["quotas"] = torch.tensor([quotas])
    state["delivered"] = torch.tensor([delivered])
    if loads is not None:
        state["load"] = torch.tensor([loads])
    env.load_state_dict(state)
    return env


def _play(env, script):
    """Teleport each robot to its position per step; the total reward with the time penalty
    (-0.005 x 4 robots per step before the last) added back, and whether it terminated."""
    total, done = 0.0, False
    for positions in script:
        state = env.state_dict()
        state["pos"] = torch.tensor([positions], dtype=torch.float32)
        state["vel"] = torch.zeros(1, 4, 2)
        env.load_state_dict(state)
        result = env.step(torch.zeros(1, 4, dtype=torch.long))
        done = bool(result.terminated.item())
        total += result.reward.item() + (0.0 if done else 0.02)
    return total, done


AWAY = (0.0, 0.0)
LUMBER4 = [(1.0, 0.0)] * 4


@pytest.mark.parametrize("script, expected", [
    # one robot fetches and delivers: 0.25 x 1 + 0.75 x 1
    ([(LUMBER_DEPOT, AWAY, AWAY, AWAY), (SITE, AWAY, AWAY, AWAY)], 1.00),
    # all four fetch (only the first unit is needed) and drop: 0.25 + 0.75 - 0.10 x 3
    ([(LUMBER_DEPOT,) * 4, (SITE,) * 4], 0.70),
    # all four fetch and only one drops: 0.25 + 0.75, no more than one robot alone
    ([(LUMBER_DEPOT,) * 4, (SITE, AWAY, AWAY, AWAY)], 1.00),
])
def test_per_unit_over_picking_never_pays(script, expected):
    """Quota 1 lumber, four robots that each carry 1.0 (the review's cases; before the fix the
    last two paid 1.45 and 1.75)."""
    total, done = _play(_team4(LUMBER4, (1.0, 0.0)), script)
    assert done
    assert total == pytest.approx(expected, abs=1e-5)


def test_per_unit_waiting_for_teammates_to_load_does_not_pay():
    """0.1 concrete still needed and carried by robot 0; three empty teammates in the concrete
    depot. Finishing now pays 0.75 x 0.1; waiting one step while they load paid 0.75 x 3 more
    before the fix, and pays nothing now (their loads are not needed), less the time penalty."""
    caps = [(0.0, 0.1)] + [(0.0, 1.0)] * 3
    kwargs = dict(quotas=(0.0, 1.0), delivered=(0.0, 0.9), loads=[(0.0, 0.1)] + [(0.0, 0.0)] * 3)
    now, done_now = _play(_team4(caps, **kwargs), [(SITE,) + (CONCRETE_DEPOT,) * 3])
    env = _team4(caps, **kwargs)
    waited, done_waited = _play(env, [(AWAY,) + (CONCRETE_DEPOT,) * 3, (SITE, AWAY, AWAY, AWAY)])
    assert done_now and done_waited
    assert now == pytest.approx(0.075, abs=1e-5)
    assert waited == pytest.approx(0.075, abs=1e-5)  # 0.02 of time penalty added back by _play
    assert waited - 0.02 < now


def test_per_unit_pickup_pays_only_the_missing_part():
    """Quota 1.5 lumber with 0.7 delivered and 0.3 in transit (robot 1): robot 0 loads 1.0, of
    which 0.5 is needed; robot 2, after it in index order, loads 1.0 that nobody needs."""
    caps = [(1.0, 0.0), (0.3, 0.0), (1.0, 0.0), (0.0, 1.0)]
    env = _team4(caps, (1.5, 0.0), delivered=(0.7, 0.0), loads=[(0.0, 0.0), (0.3, 0.0), (0.0, 0.0), (0.0, 0.0)])
    total, done = _play(env, [(LUMBER_DEPOT, AWAY, LUMBER_DEPOT, AWAY)])
    assert not done
    assert total == pytest.approx(0.25 * 0.5, abs=1e-5)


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
