"""Shared-parameter PPO with a centralised critic (CTDE, MAPPO-style), CleanRL style: the loop.

One actor is shared by every robot and sees only what its architecture allows (own obs plus
id or capability, plus messages for GNNs); the critic sees every robot's actor input and is
used in training only. Reads top to bottom: advantages -> update -> ``train``. The parts live
in ``capcli.ppo.parts``, the rollout loop and buffers in ``capcli.ppo.rollout``, the pure math
(GAE, n-step, losses) in ``capcli.ppo.functional``, checkpoints in ``capcli.ppo.checkpoint``
and the log in ``capcli.ppo.logger``.

Shapes: rollout buffers are ``(T, B, N, ...)`` (steps, envs, robots); the update flattens
``(T, B)`` into rows so a minibatch always holds whole teams (GNN actors need them).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from typing import Any

import torch
from torch import nn

from capcli.ppo import checkpoint as ckpt
from capcli.ppo.callbacks import Callback, TrainInfo, TrainResult, call_all
from capcli.ppo.functional import (
    categorical_logprob_entropy,
    clipped_policy_loss,
    gae,
    normalise,
    nstep_returns,
    value_loss,
)
from capcli.ppo.logger import log, make_logger
from capcli.ppo.parts import Parts, autocast, build_parts, resolve_device, torch_threads
from capcli.ppo.rollout import EpisodeStats, Rollout, collect
from capcli.schema import AlgoConfig, TrainConfig
from capcli.store.runs import RunDir


class NonFiniteError(FloatingPointError):
    """A loss, gradient norm or weight became NaN or Inf: the run fails at once, never ``done``."""


def check_finite(parts: Parts, losses: dict[str, float], steps: int) -> None:
    """Raise ``NonFiniteError`` naming the step and the quantity if the update left anything non-finite."""
    bad = [name for name, value in losses.items() if name != "explained_variance" and not math.isfinite(value)]
    for name, net in (("actor", parts.actor), ("critic", parts.critic)):
        if not bool(torch.stack([p.detach().abs().sum() for p in net.parameters()]).isfinite().all()):
            bad.append(f"{name} weights")
    if bad:
        raise NonFiniteError(
            f"non-finite {', '.join(bad)} at step {steps} (update ending there); the run is failed, not done. "
            "Lower algo.learning_rate or check the coefficients"
        )


CHECKPOINT_MAX_INTERVAL_S = 300.0
"""latest.pt is also written at the first update boundary this many seconds after the last one, whatever
``algo.checkpoint_every`` says: a SIGKILL (or a lost node) costs at most about five minutes of training."""


@torch.no_grad()
def advantages(parts: Parts, buf: Rollout, algo: AlgoConfig, inputs: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(values, advantages, returns), each ``(T, B, N)``: one value per robot, team reward shared.

    ``inputs``: the actor inputs of ``buf.obs`` flattened to rows, if the caller has built them.
    """
    T, B, N = buf.actions.shape
    team = buf.team()
    if inputs is None:
        inputs = parts.actor.inputs(buf.obs.flatten(0, 1), team)
    values = parts.critic.forward_inputs(inputs).view(T, B, N)
    bootstrap = parts.target_critic if algo.advantage == "nstep" else parts.critic
    next_values = bootstrap(buf.next_obs.flatten(0, 1), team).view(T, B, N)
    # Without truncation bootstrapping a time-limit end counts as terminal, as in the authors' code.
    terminated = buf.terminated if algo.bootstrap_truncation else buf.done
    if algo.advantage == "gae":
        adv, returns = gae(buf.rewards, values, next_values, terminated, buf.done, algo.gamma, algo.gae_lambda)
    elif algo.advantage == "nstep":
        returns = nstep_returns(buf.rewards, next_values, terminated, buf.done, algo.gamma, algo.nstep)
        adv = returns - values
    else:
        raise ValueError(f"algo.advantage must be 'gae' or 'nstep', got {algo.advantage!r}")
    return values, adv, returns


def update(parts: Parts, buf: Rollout, algo: AlgoConfig) -> dict[str, float]:
    """``algo.update_epochs`` passes of clipped PPO over minibatches of whole (step, env) rows."""
    rows = buf.actions.shape[0] * buf.actions.shape[1]
    # Everything a minibatch reads is built once per update as contiguous (rows, ...) tensors,
    # so a minibatch is a few index_selects: the actor inputs (shared with the critic), the
    # adjacency as float, and the per-robot floats packed into one tensor.
    inputs = parts.actor.inputs(buf.obs.flatten(0, 1), buf.team())
    values, adv, returns = (x.flatten(0, 1) for x in advantages(parts, buf, algo, inputs))
    adjacency = buf.adjacency.flatten(0, 1).to(inputs.dtype)
    actions = buf.actions.flatten(0, 1)
    per_robot = torch.stack([buf.logprobs.flatten(0, 1), adv, returns, values], dim=-1)  # (rows, N, 4)
    groups = [group["params"] for group in parts.optimizer.param_groups]
    mb_size = math.ceil(rows / algo.num_minibatches)
    precision = autocast(parts.precision, parts.device)  # the forward passes; the losses run in fp32
    totals = torch.zeros(7, device=parts.device)
    n = 0
    for epoch in range(algo.update_epochs):
        if algo.advantages_per_epoch and epoch > 0:  # the authors' code: targets from the critic as it is now
            _, adv, returns = (x.flatten(0, 1) for x in advantages(parts, buf, algo, inputs))
            per_robot = torch.stack([per_robot[..., 0], adv, returns, per_robot[..., 3]], dim=-1)
        order = torch.randperm(rows, generator=parts.generator, device=parts.device)
        for mb in order.split(mb_size):
            mb_inputs = inputs.index_select(0, mb)
            mb_old_logprobs, mb_adv, mb_returns, mb_values = per_robot.index_select(0, mb).unbind(-1)
            with precision:
                logits = parts.actor.forward_inputs(mb_inputs, adjacency.index_select(0, mb)).float()
                new_values = parts.critic.forward_inputs(mb_inputs).float()
            logprob, entropy = categorical_logprob_entropy(logits, actions.index_select(0, mb))
            mb_adv = normalise(mb_adv) if algo.norm_adv else mb_adv
            pg = clipped_policy_loss(logprob, mb_old_logprobs, mb_adv, algo.clip_coef)
            v_loss = value_loss(new_values, mb_values, mb_returns, algo.clip_coef if algo.clip_vloss else None)
            ent = entropy.mean()
            loss = pg.loss - algo.ent_coef * ent + algo.vf_coef * v_loss
            parts.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            actor_norm, critic_norm = (nn.utils.clip_grad_norm_(params, algo.max_grad_norm) for params in groups)
            parts.optimizer.step()
            totals += torch.stack([pg.loss.detach(), v_loss.detach(), ent.detach(), pg.approx_kl, pg.clip_fraction,
                                   actor_norm.detach(), critic_norm.detach()])
            n += 1
    names = (
        "policy_loss",
        "value_loss",
        "entropy",
        "approx_kl",
        "clip_fraction",
        "actor_grad_norm",
        "critic_grad_norm",
    )
    out = dict(zip(names, (totals / n).tolist()))
    var_y = returns.var()
    out["explained_variance"] = float(1.0 - (returns - values).var() / var_y) if var_y > 0 else float("nan")
    return out


def train(cfg: TrainConfig, run: RunDir, on_progress: Callable[[dict[str, Any]], None] | None = None,
          should_stop: Callable[[], bool] | None = None, callbacks: Sequence[Callback] = ()) -> TrainResult:
    """Train (or resume from ``run.latest_checkpoint``) until ``cfg.algo.total_steps`` env steps.

    Writes only inside the run folder, and only the trainer's files: ``run.latest_checkpoint`` (every
    ``checkpoint_every`` env steps, at least every ``CHECKPOINT_MAX_INTERVAL_S``, and at the end),
    ``run.final_checkpoint`` (at the end), ``run.train_dir`` (progress.csv and TensorBoard events). run.json
    is orchestration's (it records each checkpoint through ``callbacks``' ``on_checkpoint``).

    ``callbacks`` (``capcli.ppo.callbacks``) see each rollout, update and checkpoint and may stop training at
    an update boundary. ``should_stop`` is asked at every update boundary, the first included (SIGTERM:
    ``capcli.stopping``). Either way latest.pt is written where it stops (unless it already holds that step,
    or no update ran) and the result has ``stopped``. ``on_progress`` gets a small dict after every update
    (the progress bar). Torch runs on ``cfg.torch_threads`` threads (0: torch's default) while it trains: the
    one place a run's thread count is set.
    """
    with torch_threads(cfg.torch_threads):
        return _train(cfg, run, on_progress, should_stop, list(callbacks))


def _train(cfg: TrainConfig, run: RunDir, on_progress: Callable[[dict[str, Any]], None] | None,
           should_stop: Callable[[], bool] | None, callbacks: list[Callback]) -> TrainResult:
    start = time.perf_counter()
    algo = cfg.algo
    device = resolve_device(cfg.device)
    parts = build_parts(cfg, device)
    env = parts.env
    stats = EpisodeStats(algo.num_envs, env.metric_names, device, env.final_metrics, env.max_steps)
    resumed = run.latest_checkpoint.exists()
    if resumed:
        obs, steps, updates = ckpt.restore(ckpt.load(run.latest_checkpoint, device), parts, cfg, stats)
    else:
        obs, steps, updates = env.reset(parts.resampler.team), 0, 0
    logger = make_logger(run.train_dir, algo.log_stdout, resume_step=steps if resumed else None, config=asdict(cfg))
    buf = Rollout.allocate(algo.num_steps, algo.num_envs, cfg.env.team_size, env.obs_dim, env.cap_dim, device)
    steps_per_update = algo.num_steps * algo.num_envs
    session_steps, session_start = 0, time.perf_counter()
    saved_steps, saved_at = (steps if resumed else None), time.monotonic()
    stopped = asked_stop = False
    info = TrainInfo("start", steps, updates, algo.total_steps, time.perf_counter() - start, math.nan,
                     parts=parts, rollout=buf)

    def save_latest(state: dict[str, Any]) -> None:
        ckpt.save(state, run.latest_checkpoint)
        for callback in callbacks:
            callback.on_checkpoint(replace(info, phase="checkpoint", checkpoint=run.latest_checkpoint))

    try:
        for callback in callbacks:
            callback.on_train_start(info)
        while steps < algo.total_steps:
            # An update boundary: the state is whole, so a stop here resumes exactly.
            if asked_stop or (should_stop is not None and should_stop()):
                if steps > 0 and saved_steps != steps:
                    save_latest(ckpt.checkpoint(parts, cfg, obs, stats, steps, updates))
                stopped = True
                break
            if algo.anneal_lr:
                for group in parts.optimizer.param_groups:
                    group["lr"] = algo.learning_rate * (1.0 - steps / algo.total_steps)
            t0, c0 = time.perf_counter(), time.process_time()
            obs = collect(parts, buf, obs, stats)
            t1, c1 = time.perf_counter(), time.process_time()
            episodes = stats.read()
            info = replace(info, phase="rollout", elapsed_s=t1 - start, rollout_s=t1 - t0, rollout_cpu_s=c1 - c0,
                           update_s=math.nan, update_cpu_s=math.nan, episodes=episodes)
            if callbacks and not call_all(callbacks, "on_rollout_end", info):
                asked_stop = True  # after this rollout's update: stopping now would drop a collected rollout
            t1, c1 = time.perf_counter(), time.process_time()  # the callbacks' own time is neither phase's
            losses = update(parts, buf, algo)
            t2, c2 = time.perf_counter(), time.process_time()
            steps += steps_per_update
            updates += 1
            check_finite(parts, losses, steps)
            session_steps += steps_per_update
            if algo.advantage == "nstep" and updates % algo.target_update_every == 0:
                parts.target_critic.load_state_dict(parts.critic.state_dict())
            sps = session_steps / (time.perf_counter() - session_start)
            losses["learning_rate"] = parts.optimizer.param_groups[0]["lr"]
            info = replace(info, phase="update", steps=steps, updates=updates, elapsed_s=time.perf_counter() - start,
                           sps=sps, update_s=t2 - t1, update_cpu_s=c2 - c1, metrics=losses)
            if updates % algo.log_every == 0:
                timing = {"total_timesteps": steps, "updates": updates, "sps": sps, "rollout_s": info.rollout_s,
                          "update_s": info.update_s}
                log(logger, timing, episodes, losses)
            due = steps // algo.checkpoint_every > (steps - steps_per_update) // algo.checkpoint_every
            if due or time.monotonic() - saved_at >= CHECKPOINT_MAX_INTERVAL_S:
                save_latest(ckpt.checkpoint(parts, cfg, obs, stats, steps, updates))
                saved_steps, saved_at = steps, time.monotonic()
            if on_progress is not None:
                on_progress({"steps": steps, "total_steps": algo.total_steps, "sps": sps,
                             "ep_return_mean": episodes.get("return", float("nan")), "updates": updates})
            if callbacks and not call_all(callbacks, "on_update_end", info):
                asked_stop = True
        if not stopped:
            final = ckpt.checkpoint(parts, cfg, obs, stats, steps, updates)
            save_latest(final)
            ckpt.save(final, run.final_checkpoint)
    finally:
        logger.close()
    result = TrainResult(steps, updates, stats.last.get("return", float("nan")), time.perf_counter() - start,
                         resumed, stopped)
    for callback in callbacks:
        callback.on_train_end(replace(info, elapsed_s=result.wall_s), result)
    return result
