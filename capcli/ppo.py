"""Shared-parameter PPO with a centralised critic (CTDE, MAPPO-style), CleanRL style.

One actor is shared by every robot and sees only what its architecture allows (own obs plus
id or capability, plus messages for GNNs); the critic sees every robot's actor input and is
used in training only. Reads top to bottom: parts -> advantages -> update -> checkpoints ->
``train``. The rollout loop and buffers live in ``capcli.rollout``, the pure math (GAE, n-step,
losses) in ``capcli.ppo_math``, RNG/logger plumbing in ``capcli.ppo_state``.

Shapes: rollout buffers are ``(T, B, N, ...)`` (steps, envs, robots); the update flattens
``(T, B)`` into rows so a minibatch always holds whole teams (GNN actors need them).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from stable_baselines3.common.logger import Logger
from torch import nn

from capcli.envs import make_env
from capcli.envs.api import Env, Team
from capcli.envs.teams import TeamResampler
from capcli.policies import get_arch, make_actor, make_critic
from capcli.ppo_math import (
    categorical_logprob_entropy,
    clipped_policy_loss,
    gae,
    normalise,
    nstep_returns,
    sample_actions,
    value_loss,
)
from capcli.ppo_state import load_rng_state, make_logger, rng_state
from capcli.rollout import EpisodeStats, Rollout, collect
from capcli.schema import AlgoConfig, TrainConfig
from capcli.store.atomic import atomic_torch_save


@dataclass
class TrainResult:
    steps: int
    updates: int
    ep_return_mean: float
    """Mean team return of the episodes finished in the last rollout that finished any."""
    wall_s: float
    resumed: bool


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but CUDA is not available here; use device=cpu or device=auto")
    return device


def check_algo(a: AlgoConfig) -> None:
    positive = ["num_envs", "num_steps", "update_epochs", "num_minibatches", "checkpoint_every", "nstep",
                "target_update_every", "resample_every", "log_every"]
    bad = [f"{name}={getattr(a, name)!r}" for name in positive if not (isinstance(getattr(a, name), int) and getattr(a, name) >= 1)]
    if bad:
        raise ValueError(f"algo settings must be integers >= 1: {', '.join(bad)}")
    if a.num_minibatches > a.num_envs * a.num_steps:
        raise ValueError(f"algo.num_minibatches={a.num_minibatches} exceeds the rollout's num_envs x num_steps "
                         f"= {a.num_envs * a.num_steps} rows")
    if a.advantage not in ("gae", "nstep"):
        raise ValueError(f"algo.advantage must be 'gae' or 'nstep', got {a.advantage!r}")


# --- parts ---------------------------------------------------------------------------------


@dataclass
class Parts:
    """Everything a training run holds; built identically from (config, seed)."""

    env: Env
    resampler: TeamResampler
    actor: nn.Module
    critic: nn.Module
    target_critic: nn.Module
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    """Action sampling and minibatch shuffling (checkpointed)."""
    device: torch.device


def build_parts(cfg: TrainConfig, device: torch.device) -> Parts:
    get_arch(cfg.arch.name)  # bad settings fail before anything is built
    check_algo(cfg.algo)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    a = cfg.algo
    env = make_env(cfg.env.name, a.num_envs, cfg.env.team_size, variant=cfg.env.variant, seed=cfg.seed,
                   device=str(device), comm_radius=cfg.env.comm_radius, safety=cfg.env.safety)
    resampler = TeamResampler(cfg.env.name, a.num_envs, resample_every=a.resample_every, seed=cfg.seed, device=str(device))
    get_arch(cfg.arch.name).check_team(resampler.team)
    actor = make_actor(cfg.arch.name, env.obs_dim, env.cap_dim, cfg.arch.hidden, cfg.arch.aggregation).to(device)
    critic = make_critic(cfg.arch.name, env.obs_dim, env.cap_dim, cfg.env.team_size, cfg.arch.hidden).to(device)
    target_critic = copy.deepcopy(critic).requires_grad_(False)
    # Two groups so the gradient norm is clipped per network (as separate actor and critic
    # optimisers would): large early value errors must not shrink the policy's step.
    groups = [{"params": list(actor.parameters())}, {"params": list(critic.parameters())}]
    # The fused kernel: one pass per tensor instead of ~10 ops (deterministic; same Adam, rounding aside).
    optimizer = torch.optim.Adam(groups, lr=a.learning_rate, eps=a.adam_eps, fused=device.type in ("cpu", "cuda"))
    generator = torch.Generator(device=device).manual_seed(cfg.seed)
    return Parts(env, resampler, actor, critic, target_critic, optimizer, generator, device)


# --- advantages and update -------------------------------------------------------------------


@torch.no_grad()
def advantages(parts: Parts, buf: Rollout, a: AlgoConfig, inputs: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(values, advantages, returns), each ``(T, B, N)``: one value per robot, team reward shared.

    ``inputs``: the actor inputs of ``buf.obs`` flattened to rows, if the caller has built them.
    """
    T, B, N = buf.actions.shape
    team = buf.team()
    if inputs is None:
        inputs = parts.actor.inputs(buf.obs.flatten(0, 1), team)
    values = parts.critic.forward_inputs(inputs).view(T, B, N)
    bootstrap = parts.target_critic if a.advantage == "nstep" else parts.critic
    next_values = bootstrap(buf.next_obs.flatten(0, 1), team).view(T, B, N)
    # Without truncation bootstrapping a time-limit end counts as terminal, as in the authors' code.
    terminated = buf.terminated if a.bootstrap_truncation else buf.done
    if a.advantage == "gae":
        adv, returns = gae(buf.rewards, values, next_values, terminated, buf.done, a.gamma, a.gae_lambda)
    elif a.advantage == "nstep":
        returns = nstep_returns(buf.rewards, next_values, terminated, buf.done, a.gamma, a.nstep)
        adv = returns - values
    else:
        raise ValueError(f"algo.advantage must be 'gae' or 'nstep', got {a.advantage!r}")
    return values, adv, returns


def update(parts: Parts, buf: Rollout, a: AlgoConfig) -> dict[str, float]:
    """``a.update_epochs`` passes of clipped PPO over minibatches of whole (step, env) rows."""
    rows = buf.actions.shape[0] * buf.actions.shape[1]
    # Everything a minibatch reads is built once per update as contiguous (rows, ...) tensors,
    # so a minibatch is a few index_selects: the actor inputs (shared with the critic), the
    # adjacency as float, and the per-robot floats packed into one tensor.
    inputs = parts.actor.inputs(buf.obs.flatten(0, 1), buf.team())
    values, adv, returns = (x.flatten(0, 1) for x in advantages(parts, buf, a, inputs))
    adjacency = buf.adjacency.flatten(0, 1).to(inputs.dtype)
    actions = buf.actions.flatten(0, 1)
    per_robot = torch.stack([buf.logprobs.flatten(0, 1), adv, returns, values], dim=-1)  # (rows, N, 4)
    groups = [group["params"] for group in parts.optimizer.param_groups]
    mb_size = math.ceil(rows / a.num_minibatches)
    totals = torch.zeros(7, device=parts.device)
    n = 0
    for epoch in range(a.update_epochs):
        if a.advantages_per_epoch and epoch > 0:  # the authors' code: targets from the critic as it is now
            _, adv, returns = (x.flatten(0, 1) for x in advantages(parts, buf, a, inputs))
            per_robot = torch.stack([per_robot[..., 0], adv, returns, per_robot[..., 3]], dim=-1)
        order = torch.randperm(rows, generator=parts.generator, device=parts.device)
        for mb in order.split(mb_size):
            mb_inputs = inputs.index_select(0, mb)
            mb_old_logprobs, mb_adv, mb_returns, mb_values = per_robot.index_select(0, mb).unbind(-1)
            logits = parts.actor.forward_inputs(mb_inputs, adjacency.index_select(0, mb))
            logprob, entropy = categorical_logprob_entropy(logits, actions.index_select(0, mb))
            mb_adv = normalise(mb_adv) if a.norm_adv else mb_adv
            pg = clipped_policy_loss(logprob, mb_old_logprobs, mb_adv, a.clip_coef)
            new_values = parts.critic.forward_inputs(mb_inputs)
            v_loss = value_loss(new_values, mb_values, mb_returns, a.clip_coef if a.clip_vloss else None)
            ent = entropy.mean()
            loss = pg.loss - a.ent_coef * ent + a.vf_coef * v_loss
            parts.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            actor_norm, critic_norm = (nn.utils.clip_grad_norm_(params, a.max_grad_norm) for params in groups)
            parts.optimizer.step()
            totals += torch.stack([pg.loss.detach(), v_loss.detach(), ent.detach(), pg.approx_kl, pg.clip_fraction,
                                   actor_norm.detach(), critic_norm.detach()])
            n += 1
    names = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "actor_grad_norm", "critic_grad_norm")
    out = dict(zip(names, (totals / n).tolist()))
    var_y = returns.var()
    out["explained_variance"] = float(1.0 - (returns - values).var() / var_y) if var_y > 0 else float("nan")
    return out


# --- checkpoints -----------------------------------------------------------------------------


def config_dict(cfg: TrainConfig) -> dict:
    """Plain nested dict of the config (a ``TrainConfig`` or the OmegaConf object Hydra composed)."""
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    from omegaconf import OmegaConf

    return OmegaConf.to_container(cfg, resolve=True)


def checkpoint(parts: Parts, cfg: TrainConfig, obs: torch.Tensor, stats: EpisodeStats, steps: int, updates: int) -> dict:
    env = parts.env
    meta = {"arch": cfg.arch.name, "env": cfg.env.name, "variant": cfg.env.variant, "obs_dim": env.obs_dim,
            "cap_dim": env.cap_dim, "hidden": cfg.arch.hidden, "aggregation": cfg.arch.aggregation, "team_size": cfg.env.team_size, "steps": steps,
            "comm_radius": cfg.env.comm_radius, "seed": cfg.seed}
    return {
        "meta": meta,
        "config": config_dict(cfg),
        "actor": parts.actor.state_dict(),
        "critic": parts.critic.state_dict(),
        "target_critic": parts.target_critic.state_dict(),
        "optimizer": parts.optimizer.state_dict(),
        "counters": {"steps": steps, "updates": updates},
        "env": env.state_dict(),
        "resampler": parts.resampler.state_dict(),
        "obs": obs.clone(),
        "stats": stats.state_dict(),
        "rng": rng_state(parts.generator),
    }


def restore(ckpt: dict, parts: Parts, cfg: TrainConfig, stats: EpisodeStats) -> tuple[torch.Tensor, int, int]:
    """Load a checkpoint into freshly built parts; returns (obs, steps, updates)."""
    meta = ckpt["meta"]
    saved = ckpt["config"]
    mismatch = [
        f"{key}: checkpoint {old!r}, config {new!r}"
        for key, old, new in [
            ("arch", meta["arch"], cfg.arch.name), ("env", meta["env"], cfg.env.name),
            ("team_size", meta["team_size"], cfg.env.team_size), ("hidden", meta["hidden"], cfg.arch.hidden),
            ("num_envs", saved["algo"]["num_envs"], cfg.algo.num_envs),
            ("num_steps", saved["algo"]["num_steps"], cfg.algo.num_steps),
        ]
        if old != new
    ]
    if mismatch:
        raise ValueError("cannot resume: the checkpoint was made with another setup (" + "; ".join(mismatch) + ")")
    parts.actor.load_state_dict(ckpt["actor"])
    parts.critic.load_state_dict(ckpt["critic"])
    parts.target_critic.load_state_dict(ckpt["target_critic"])
    parts.optimizer.load_state_dict(ckpt["optimizer"])
    parts.env.load_state_dict(ckpt["env"])
    parts.resampler.load_state_dict(ckpt["resampler"])
    stats.load_state_dict(ckpt["stats"])
    load_rng_state(ckpt["rng"], parts.generator)
    return ckpt["obs"].to(parts.device), int(ckpt["counters"]["steps"]), int(ckpt["counters"]["updates"])


def load_actor(checkpoint_path: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, dict]:
    """The trained actor of a checkpoint (eval mode, on ``device``) and the checkpoint's meta."""
    ckpt = torch.load(checkpoint_path, map_location=device, weights_only=True)
    meta = ckpt["meta"]
    actor = make_actor(meta["arch"], meta["obs_dim"], meta["cap_dim"], meta["hidden"],
                       meta.get("aggregation", "paper")).to(device)
    actor.load_state_dict(ckpt["actor"])
    return actor.eval(), meta


@torch.no_grad()
def act(actor: nn.Module, obs: torch.Tensor, team: Team, adjacency: torch.Tensor, *, greedy: bool = True,
        generator: torch.Generator | None = None) -> torch.Tensor:
    """Actions ``(B, N)`` long: argmax of the logits, or samples drawn with ``generator``."""
    logits = actor(obs, team, adjacency)
    return logits.argmax(-1) if greedy else sample_actions(logits, generator)


# --- training --------------------------------------------------------------------------------


def log(logger: Logger, timing: dict[str, float], episodes: dict[str, float], losses: dict[str, float]) -> None:
    """One row: ``time/*``, ``rollout/ep_return_mean``, ``rollout/ep_len_mean``, ``rollout/<metric>_mean``, ``train/*``."""
    for name, value in timing.items():
        logger.record(f"time/{name}", value)
    renamed = {"return": "ep_return_mean", "length": "ep_len_mean", "episodes": "episodes"}
    for name, value in episodes.items():
        logger.record(f"rollout/{renamed.get(name, name + '_mean')}", value)
    for name, value in losses.items():
        logger.record(f"train/{name}", value)
    logger.dump(step=int(timing["total_timesteps"]))


def train(cfg: TrainConfig, run_dir: Path, on_progress: Callable[[dict], None] | None = None) -> TrainResult:
    """Train (or resume from ``run_dir/checkpoints/latest.pt``) until ``cfg.algo.total_steps`` env steps.

    Writes only inside ``run_dir``: ``checkpoints/latest.pt`` (every ``checkpoint_every`` env
    steps and at the end), ``checkpoints/final.pt`` (at the end), ``train/`` (progress.csv and
    TensorBoard events).
    """
    start = time.perf_counter()
    a = cfg.algo
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    device = resolve_device(cfg.device)
    parts = build_parts(cfg, device)
    env = parts.env
    stats = EpisodeStats(a.num_envs, env.metric_names, device, env.final_metrics, env.max_steps)
    latest = ckpt_dir / "latest.pt"
    resumed = latest.exists()
    if resumed:
        obs, steps, updates = restore(torch.load(latest, map_location=device, weights_only=True), parts, cfg, stats)
    else:
        obs, steps, updates = env.reset(parts.resampler.team), 0, 0
    logger = make_logger(run_dir / "train", a.log_stdout, resume_step=steps if resumed else None)
    buf = Rollout.allocate(a.num_steps, a.num_envs, cfg.env.team_size, env.obs_dim, env.cap_dim, device)
    steps_per_update = a.num_steps * a.num_envs
    session_steps, session_start = 0, time.perf_counter()
    try:
        while steps < a.total_steps:
            if a.anneal_lr:
                for group in parts.optimizer.param_groups:
                    group["lr"] = a.learning_rate * (1.0 - steps / a.total_steps)
            t0 = time.perf_counter()
            obs = collect(parts, buf, obs, stats)
            t1 = time.perf_counter()
            losses = update(parts, buf, a)
            t2 = time.perf_counter()
            steps += steps_per_update
            updates += 1
            session_steps += steps_per_update
            if a.advantage == "nstep" and updates % a.target_update_every == 0:
                parts.target_critic.load_state_dict(parts.critic.state_dict())
            episodes = stats.read()
            sps = session_steps / (time.perf_counter() - session_start)
            if updates % a.log_every == 0:
                timing = {"total_timesteps": steps, "updates": updates, "sps": sps, "rollout_s": t1 - t0,
                          "update_s": t2 - t1}
                losses["learning_rate"] = parts.optimizer.param_groups[0]["lr"]
                log(logger, timing, episodes, losses)
            if steps // a.checkpoint_every > (steps - steps_per_update) // a.checkpoint_every:
                atomic_torch_save(checkpoint(parts, cfg, obs, stats, steps, updates), latest)
            if on_progress is not None:
                on_progress({"steps": steps, "total_steps": a.total_steps, "sps": sps,
                             "ep_return_mean": episodes.get("return", float("nan")), "updates": updates})
        final = checkpoint(parts, cfg, obs, stats, steps, updates)
        atomic_torch_save(final, latest)
        atomic_torch_save(final, ckpt_dir / "final.pt")
    finally:
        logger.close()
    return TrainResult(steps, updates, stats.last.get("return", float("nan")), time.perf_counter() - start, resumed)
