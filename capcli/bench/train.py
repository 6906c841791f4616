"""``capcli bench train``: PPO training throughput per env x architecture (the composed config: 4-robot teams,
default settings, plus any Hydra overrides).

For each combination: end-to-end env steps/s (rollout + update, as in ``ppo.train``), the
shares of rollout and update, and a compute bound: the same networks' work on the same batch
shapes with no env and no bookkeeping (T actor forwards, the two critic passes, then epochs x
minibatches of forward + backward + Adam step on contiguous slices). ``end_to_end / bound``
says how much the env and the bookkeeping cost on top of the networks.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch

from capcli.envs.api import Team
from capcli.errors import UserError
from capcli.orchestration.config import compose
from capcli.policies import ARCHS
from capcli.ppo import Parts, build_parts, update
from capcli.ppo.functional import categorical_logprob_entropy, clipped_policy_loss, value_loss
from capcli.ppo.rollout import EpisodeStats, Rollout, collect
from capcli.schema import AlgoConfig


@dataclass
class TrainBenchRow:
    env: str
    arch: str
    num_envs: int
    num_steps: int
    team_size: int
    threads: int
    end_to_end_sps: float
    rollout_share: float
    update_share: float
    rollout_sps: float
    update_sps: float
    bound_sps: float
    of_bound: float
    end_to_end_cpu_sps: float
    """Steps per process CPU second (all threads): on a shared machine, less disturbed by waiting."""


def compute_bound_seconds(parts: Parts, buf: Rollout, algo: AlgoConfig) -> float:
    """Seconds for the networks' own work on one rollout's shapes (data from a real rollout).

    The same calls ``ppo.train`` makes, minus everything else: T actor forwards (inference
    mode, as in the rollout), the two critic passes, then epochs x minibatches of forward +
    backward + Adam step on contiguous slices of inputs built once (no shuffling, no gradient
    clipping, no advantages, no logging).
    """
    T, B, N = buf.actions.shape
    rows = T * B
    start = time.perf_counter()
    with torch.inference_mode():
        for t in range(T):
            parts.actor(buf.obs[t], Team(buf.capabilities[t], buf.ids[t]), buf.adjacency[t])
        team = buf.team()
        parts.critic(buf.obs.flatten(0, 1), team)
        parts.critic(buf.next_obs.flatten(0, 1), team)
    inputs = parts.actor.inputs(buf.obs.flatten(0, 1), team)
    adjacency, actions = buf.adjacency.flatten(0, 1).to(inputs.dtype), buf.actions.flatten(0, 1)
    old_logprob, target = buf.logprobs.flatten(0, 1), torch.zeros(rows, N, device=inputs.device)
    mb = math.ceil(rows / algo.num_minibatches)
    for _ in range(algo.update_epochs):
        for lo in range(0, rows, mb):
            s = slice(lo, lo + mb)
            logits = parts.actor.forward_inputs(inputs[s], adjacency[s])
            logprob, entropy = categorical_logprob_entropy(logits, actions[s])
            v = parts.critic.forward_inputs(inputs[s])
            loss = clipped_policy_loss(logprob, old_logprob[s], target[s] + 1.0, algo.clip_coef).loss
            loss = loss - algo.ent_coef * entropy.mean() + algo.vf_coef * value_loss(v, target[s], target[s], None)
            parts.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            parts.optimizer.step()
    return time.perf_counter() - start


def bench_one(env: str, arch: str, updates: int, overrides: Sequence[str] = ()) -> TrainBenchRow:
    cfg = compose([f"env={env}", f"arch={arch}", *overrides])
    algo = cfg.algo
    device = torch.device("cpu")
    parts = build_parts(cfg, device)
    buf = Rollout.allocate(
        algo.num_steps, algo.num_envs, cfg.env.team_size, parts.env.obs_dim, parts.env.cap_dim, device
    )
    stats = EpisodeStats(algo.num_envs, parts.env.metric_names, device, parts.env.final_metrics, parts.env.max_steps)
    obs = parts.env.reset(parts.resampler.team)
    obs = collect(parts, buf, obs, stats)  # warm-up: allocator, thread pool
    update(parts, buf, algo)
    # Fastest of ``updates`` repeats per phase: on a shared machine the minimum is the reading
    # least disturbed by other processes; bound and training alternate so both see the same load.
    rollout_s = update_s = bound_s = rollout_cpu = update_cpu = math.inf
    for _ in range(updates):
        t0, c0 = time.perf_counter(), time.process_time()
        obs = collect(parts, buf, obs, stats)
        t1, c1 = time.perf_counter(), time.process_time()
        update(parts, buf, algo)
        t2, c2 = time.perf_counter(), time.process_time()
        rollout_s, update_s = min(rollout_s, t1 - t0), min(update_s, t2 - t1)
        rollout_cpu, update_cpu = min(rollout_cpu, c1 - c0), min(update_cpu, c2 - c1)
        bound_s = min(bound_s, compute_bound_seconds(parts, buf, algo))
    steps = algo.num_envs * algo.num_steps
    total = rollout_s + update_s
    return TrainBenchRow(
        env, arch, algo.num_envs, algo.num_steps, cfg.env.team_size, torch.get_num_threads(),
        end_to_end_sps=steps / total, rollout_share=rollout_s / total, update_share=update_s / total,
        rollout_sps=steps / rollout_s, update_sps=steps / update_s, bound_sps=steps / bound_s,
        of_bound=(steps / total) / (steps / bound_s), end_to_end_cpu_sps=steps / (rollout_cpu + update_cpu),
    )


def run_train_bench(json_lines: bool, updates: int, overrides: Sequence[str] = ()) -> list[TrainBenchRow]:
    """Print one row per (threads, env, arch): 1 torch thread, then all of torch's threads if more.

    ``overrides``: Hydra overrides of the composed config (e.g. ``algo.num_envs=256``)."""
    if updates < 1:
        raise UserError(f"--updates must be >= 1, got {updates}")
    rows = []
    if not json_lines:
        print(f"{'env':4} {'arch':10} {'B x T':>8} {'thr':>3} {'e2e sps':>9} {'rollout':>8} {'update':>7} "
              f"{'bound sps':>10} {'of bound':>8} {'cpu sps':>8}")
    threads = torch.get_num_threads()
    for n_threads, env, arch in [(n, e, a) for n in sorted({1, threads}) for e in ("hsn", "hmt") for a in ARCHS]:
        torch.set_num_threads(n_threads)
        try:
            row = bench_one(env, arch, updates, overrides)
        finally:
            torch.set_num_threads(threads)
        rows.append(row)
        if json_lines:
            print(json.dumps(asdict(row)), flush=True)
        else:
            print(f"{row.env:4} {row.arch:10} {f'{row.num_envs}x{row.num_steps}':>8} {row.threads:>3} "
                  f"{row.end_to_end_sps:9.0f} {row.rollout_share:8.0%} {row.update_share:7.0%} "
                  f"{row.bound_sps:10.0f} {row.of_bound:8.0%} {row.end_to_end_cpu_sps:8.0f}", flush=True)
    return rows
