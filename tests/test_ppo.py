"""PPO end to end with tiny budgets: checkpoints, determinism, resume, logging, learning."""

import csv
import dataclasses
import math
from pathlib import Path

import pytest
import torch

from capcli.envs import make_env
from capcli.envs.teams import training_teams
from capcli.errors import UserError
from capcli.orchestration.config import compose
from capcli.orchestration.schema import TrainConfig
from capcli.policies import act, load_actor
from capcli.ppo import train
from capcli.ppo.functional import clipped_policy_loss
from capcli.store.runs import RunDir

torch.set_num_threads(1)


def tiny(env: str = "hsn", arch: str = "ca_cc_gnn", **algo) -> TrainConfig:
    base = dict(total_steps=6 * 8 * 16, num_envs=8, num_steps=16, num_minibatches=2, update_epochs=2,
                checkpoint_every=2 * 8 * 16)
    base.update(algo)
    return compose([f"env={env}", f"arch={arch}", "seed=3", *(f"algo.{k}={v}" for k, v in base.items())])


def load(path: Path) -> dict:
    return torch.load(path, weights_only=True)


def same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_clip_objective_by_hand():
    # ratios e^0.5=1.649 (clipped to 1.2 for A>0), e^-0.5=0.607 (clipped to 0.8 for A<0 -> max picks 0.8),
    # 1.0. losses: -min(1.649*2, 1.2*2) = -2.4; A=-1, r=.607: max(.607, .8) = .8; A=3, r=1: -3.
    new = torch.tensor([0.5, -0.5, 0.0])
    old = torch.zeros(3)
    adv = torch.tensor([2.0, -1.0, 3.0])
    out = clipped_policy_loss(new, old, adv, clip=0.2)
    assert out.loss.item() == pytest.approx((-2.4 + 0.8 - 3.0) / 3)
    assert out.clip_fraction.item() == pytest.approx(2 / 3)
    expected_kl = ((math.exp(0.5) - 1 - 0.5) + (math.exp(-0.5) - 1 + 0.5)) / 3
    assert out.approx_kl.item() == pytest.approx(expected_kl)
    # Inside the clip range the gradient is the plain policy gradient -A * ratio.
    new = torch.tensor([0.1], requires_grad=True)
    clipped_policy_loss(new, torch.zeros(1), torch.tensor([2.0]), 0.2).loss.backward()
    assert new.grad.item() == pytest.approx(-2.0 * math.exp(0.1))


@pytest.mark.parametrize("env, arch, advantage", [("hsn", "ca_cc_gnn", "gae"), ("hmt", "id_mlp", "nstep")])
def test_checkpoints_logs_and_act(tmp_path, env, arch, advantage):
    cfg = tiny(env, arch, advantage=advantage, target_update_every=2)
    seen = []
    result = train(cfg, RunDir(tmp_path), on_progress=seen.append)
    assert (result.steps, result.updates, result.resumed) == (6 * 128, 6, False)
    assert [p["updates"] for p in seen] == [1, 2, 3, 4, 5, 6]
    assert seen[-1]["steps"] == seen[-1]["total_steps"] == 768
    files = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    events = [f for f in files if f.startswith("train/events.out.tfevents")]
    assert len(events) == 1  # TensorBoard
    assert sorted(set(files) - set(events)) == ["checkpoints/final.pt", "checkpoints/final.pt.sha256",
                                                "checkpoints/latest.pt", "checkpoints/latest.pt.sha256",
                                                "train/progress.csv"]  # run.json is orchestration's
    ckpt = load(tmp_path / "checkpoints" / "final.pt")  # weights_only: no pickled objects
    assert ckpt["meta"]["arch"] == arch and ckpt["meta"]["steps"] == 768 and ckpt["meta"]["team_size"] == 4
    assert set(ckpt["meta"]) >= {"arch", "env", "variant", "obs_dim", "cap_dim", "hidden", "team_size", "steps"}
    rows = list(csv.DictReader((tmp_path / "train" / "progress.csv").open()))
    assert [int(r["time/total_timesteps"]) for r in rows] == [128 * k for k in range(1, 7)]
    metric = "rollout/overlap_mean" if env == "hsn" else "rollout/quota_met_mean"
    for key in ("rollout/ep_return_mean", "rollout/ep_len_mean", "train/approx_kl", "train/policy_loss",
                "train/value_loss", "train/entropy", "time/sps", metric):
        assert key in rows[0]
    assert math.isfinite(float(rows[-1]["train/value_loss"]))

    actor, meta = load_actor(tmp_path / "checkpoints" / "final.pt")
    assert not actor.training and meta == ckpt["meta"]
    e = make_env(env, 5, 4)
    obs = e.reset(training_teams(env))
    greedy = act(actor, obs, e.team, e.adjacency)
    assert greedy.shape == (5, 4) and greedy.dtype == torch.long
    assert torch.equal(greedy, act(actor, obs, e.team, e.adjacency))
    s1 = act(actor, obs, e.team, e.adjacency, greedy=False, generator=torch.Generator().manual_seed(1))
    s2 = act(actor, obs, e.team, e.adjacency, greedy=False, generator=torch.Generator().manual_seed(1))
    assert torch.equal(s1, s2)


def test_same_seed_same_weights_other_seed_other_weights(tmp_path):
    cfg = tiny(total_steps=2 * 128)
    train(cfg, RunDir(tmp_path / "a"))
    train(cfg, RunDir(tmp_path / "b"))
    train(dataclasses.replace(cfg, seed=4), RunDir(tmp_path / "c"))
    a, b, c = (load(tmp_path / k / "checkpoints" / "final.pt")["actor"] for k in "abc")
    assert same_state(a, b)
    assert not same_state(a, c)


class Interrupt(Exception):
    pass


@pytest.mark.parametrize("env, advantage", [("hsn", "gae"), ("hmt", "nstep")])
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, env, advantage):
    # 20-step rollouts: episodes (81 and 100 steps) end mid-rollout and straddle checkpoints.
    per_update = 8 * 20
    cfg = tiny(env, advantage=advantage, target_update_every=3, num_steps=20, total_steps=6 * per_update,
               checkpoint_every=2 * per_update)
    train(cfg, RunDir(tmp_path / "straight"))

    def stop_at_5(progress):
        if progress["updates"] == 5:  # after the checkpoint at update 4: updates 5 are lost
            raise Interrupt

    with pytest.raises(Interrupt):
        train(cfg, RunDir(tmp_path / "broken"), on_progress=stop_at_5)
    assert not (tmp_path / "broken" / "checkpoints" / "final.pt").exists()
    assert load(tmp_path / "broken" / "checkpoints" / "latest.pt")["counters"]["updates"] == 4
    result = train(cfg, RunDir(tmp_path / "broken"))
    assert result.resumed and result.updates == 6
    straight = load(tmp_path / "straight" / "checkpoints" / "final.pt")
    resumed = load(tmp_path / "broken" / "checkpoints" / "final.pt")
    for key in ("actor", "critic", "target_critic", "env", "resampler", "obs"):
        part_a, part_b = straight[key], resumed[key]
        assert same_state(part_a, part_b) if isinstance(part_a, dict) else torch.equal(part_a, part_b), key
    assert not math.isnan(straight["stats"]["last"]["return"])
    assert straight["stats"]["last"] == resumed["stats"]["last"]
    rows = list(csv.DictReader((tmp_path / "broken" / "train" / "progress.csv").open()))
    assert [int(r["time/total_timesteps"]) for r in rows] == [per_update * k for k in range(1, 7)]  # no duplicates


def test_finished_run_resumes_to_a_larger_budget(tmp_path):
    cfg = tiny(total_steps=2 * 128)
    train(cfg, RunDir(tmp_path))
    again = train(cfg, RunDir(tmp_path))
    assert again.resumed and again.updates == 2
    longer = train(dataclasses.replace(cfg, algo=dataclasses.replace(cfg.algo, total_steps=3 * 128)), RunDir(tmp_path))
    assert longer.updates == 3 and load(tmp_path / "checkpoints" / "final.pt")["meta"]["steps"] == 384


def test_resume_refuses_another_setup(tmp_path):
    cfg = tiny(total_steps=128)
    train(cfg, RunDir(tmp_path))
    other = dataclasses.replace(cfg, arch=dataclasses.replace(cfg.arch, name="ca_gnn"))
    with pytest.raises(ValueError, match="arch: checkpoint 'ca_cc_gnn', config 'ca_gnn'"):
        train(other, RunDir(tmp_path))


def test_bad_settings_are_named(tmp_path):
    with pytest.raises(UserError, match="algo.advantage must be one of \\['gae', 'nstep'\\]"):  # at composition now
        train(tiny(total_steps=128, advantage="td"), RunDir(tmp_path / "a"))
    assert not (tmp_path / "a").exists()
    with pytest.raises(UserError, match="algo.num_minibatches must be >= 1, got 0"):  # at composition now
        train(tiny(total_steps=128, num_minibatches=0), RunDir(tmp_path / "d"))
    assert not (tmp_path / "d").exists()
    with pytest.raises(ValueError, match="exceeds the rollout's num_envs x num_steps = 128 rows"):
        train(tiny(total_steps=128, num_minibatches=129), RunDir(tmp_path / "e"))
    cfg = tiny(total_steps=128)
    cfg.arch.name = "mlp"
    with pytest.raises(ValueError, match="valid: id_mlp"):
        train(cfg, RunDir(tmp_path / "b"))
    if not torch.cuda.is_available():
        cfg = tiny(total_steps=128)
        cfg.device = "cuda"
        with pytest.raises(ValueError, match="CUDA is not available"):
            train(cfg, RunDir(tmp_path / "c"))


def team_return(actor, env_name: str, episodes: int = 4, seed: int = 99) -> float:
    """Mean greedy team return on the 5 training teams (random actions if ``actor`` is None)."""
    teams = training_teams(env_name).repeat_interleave(episodes)
    env = make_env(env_name, teams.num_envs, 4, seed=seed)
    obs = env.reset(teams)
    g = torch.Generator().manual_seed(seed)
    total = torch.zeros(teams.num_envs)
    alive = torch.ones(teams.num_envs, dtype=torch.bool)
    for _ in range(env.max_steps):
        if actor is None:
            actions = torch.randint(0, 5, (teams.num_envs, 4), generator=g)
        else:
            actions = act(actor, obs, env.team, env.adjacency)
        result = env.step(actions)
        total += result.reward * alive
        alive &= ~result.done
        obs = result.obs
    return float(total.mean())


@pytest.mark.slow
def test_ca_cc_gnn_learns_hsn(tmp_path):
    cfg = tiny(total_steps=100_000, num_envs=64, num_steps=81, num_minibatches=4, update_epochs=4,
               checkpoint_every=10**9)
    cfg.seed = 0
    train(cfg, RunDir(tmp_path))
    actor, _ = load_actor(tmp_path / "checkpoints" / "final.pt")
    random_return, trained_return = team_return(None, "hsn"), team_return(actor, "hsn")
    # Measured (seeds 0, 1, 2): random -316, trained -172, -204, -174 after 100k steps.
    assert trained_return > random_return + 80.0, (random_return, trained_return)


def test_update_equals_the_plain_ppo_step():
    # ``update`` packs inputs once and index_selects minibatches; the same step written plainly
    # (per-minibatch fancy indexing, networks called on obs and team, loop-form Adam) must agree.
    import copy

    from capcli.ppo import advantages, build_parts, update
    from capcli.ppo.functional import categorical_logprob_entropy, value_loss
    from capcli.ppo.rollout import EpisodeStats, Rollout, collect

    cfg = tiny()
    a = cfg.algo
    parts = build_parts(cfg, torch.device("cpu"))
    cpu = torch.device("cpu")
    buf = Rollout.allocate(a.num_steps, a.num_envs, 4, parts.env.obs_dim, parts.env.cap_dim, cpu)
    collect(parts, buf, parts.env.reset(parts.resampler.team), EpisodeStats(a.num_envs, parts.env.metric_names, cpu))
    assert a.norm_adv and not a.clip_vloss  # what the plain step below spells out
    actor, critic = copy.deepcopy(parts.actor), copy.deepcopy(parts.critic)
    initial = copy.deepcopy(parts.actor)
    optimizer = torch.optim.Adam([{"params": list(actor.parameters())}, {"params": list(critic.parameters())}],
                                 lr=a.learning_rate, eps=a.adam_eps, foreach=False)
    generator = torch.Generator().manual_seed(0)
    generator.set_state(parts.generator.get_state())
    values, adv, returns = (x.flatten(0, 1) for x in advantages(parts, buf, a))
    obs, adjacency, actions, old = (x.flatten(0, 1) for x in (buf.obs, buf.adjacency, buf.actions, buf.logprobs))
    team, rows = buf.team(), a.num_envs * a.num_steps
    for _ in range(a.update_epochs):
        for mb in torch.randperm(rows, generator=generator).split(rows // a.num_minibatches):
            logprob, entropy = categorical_logprob_entropy(actor(obs[mb], team.select(mb), adjacency[mb]), actions[mb])
            pg = clipped_policy_loss(logprob, old[mb], (adv[mb] - adv[mb].mean()) / (adv[mb].std() + 1e-8), a.clip_coef)
            v_loss = value_loss(critic(obs[mb], team.select(mb)), values[mb], returns[mb], None)
            loss = pg.loss - a.ent_coef * entropy.mean() + a.vf_coef * v_loss
            optimizer.zero_grad()
            loss.backward()
            for group in optimizer.param_groups:
                torch.nn.utils.clip_grad_norm_(group["params"], a.max_grad_norm)
            optimizer.step()
    update(parts, buf, a)
    assert not all(torch.equal(p, q) for p, q in zip(parts.actor.parameters(), initial.parameters()))
    for ours, plain in [(parts.actor, actor), (parts.critic, critic)]:
        for (name, p), q in zip(ours.named_parameters(), plain.parameters()):
            assert torch.allclose(p, q, rtol=1e-4, atol=1e-6), name
    assert torch.equal(generator.get_state(), parts.generator.get_state())
