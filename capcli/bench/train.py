"""``capcli bench train``: PPO training throughput per env x architecture (the composed config: 4-robot teams,
default settings, plus any Hydra overrides).

Each combination trains for real: ``ppo.train`` on the composed config in a temporary run folder, for
``updates`` + 1 updates (the first warms the allocator and the thread pool), driven through its callbacks
(``capcli.ppo.callbacks``). The figures are the trainer's own timings of each phase (the same numbers its
progress.csv logs as ``time/rollout_s`` and ``time/update_s``), fastest of the measured updates: end-to-end
env steps/s (rollout + update), their shares, and a compute bound: the same networks' work on the same batch
shapes with no env and no bookkeeping (T actor forwards, the two critic passes, then epochs x minibatches of
forward + backward + Adam step on contiguous slices), timed after each update on a twin of the run's networks
so the run itself trains undisturbed. ``end_to_end / bound`` says how much the env and the bookkeeping cost on
top of the networks. The trainer's work between updates (the finite check, the log row, a due checkpoint) is
in neither phase, as before.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from capcli.bench.roofline import Peaks, count_flops, measure_peaks
from capcli.envs.api import Team
from capcli.errors import UserError
from capcli.orchestration.config import compose
from capcli.policies import ARCHS
from capcli.ppo import Callback, Parts, TrainInfo, build_parts, train
from capcli.ppo.functional import categorical_logprob_entropy, clipped_policy_loss, value_loss
from capcli.ppo.rollout import Rollout
from capcli.schema import AlgoConfig
from capcli.store.runs import RunDir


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
    rollout_flops_per_step: float = 0.0
    """The rollout networks' matrix-product FLOPs per env step (actor forwards, the two critic passes)."""
    update_flops_per_step: float = 0.0
    """The update's matrix-product FLOPs per env step (epochs x minibatches of forward + backward)."""
    gflops: float = 0.0
    """End to end: (rollout + update FLOPs) / (rollout + update seconds)."""
    bound_gflops: float = 0.0
    """The same FLOPs over the compute bound's seconds: the networks' own speed on these shapes."""
    peak_fp32_gflops: float = 0.0
    """The core's FP32 matmul peak (2048^3) on this row's thread count, measured once per call."""
    peak_bf16_gflops: float = 0.0
    of_fp32_peak: float = 0.0
    of_bf16_peak: float = 0.0


def _bound_rollout(parts: Parts, buf: Rollout) -> None:
    """The rollout's network work: T actor forwards (inference mode, as in the rollout), the two critic passes."""
    T = buf.actions.shape[0]
    with torch.inference_mode():
        for t in range(T):
            parts.actor(buf.obs[t], Team(buf.capabilities[t], buf.ids[t]), buf.adjacency[t])
        team = buf.team()
        parts.critic(buf.obs.flatten(0, 1), team)
        parts.critic(buf.next_obs.flatten(0, 1), team)


def _bound_update(parts: Parts, buf: Rollout, algo: AlgoConfig) -> None:
    """The update's network work: epochs x minibatches of forward + backward + Adam step on contiguous slices of
    inputs built once (no shuffling, no gradient clipping, no advantages, no logging)."""
    T, B, N = buf.actions.shape
    rows = T * B
    team = buf.team()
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


def compute_bound_seconds(parts: Parts, buf: Rollout, algo: AlgoConfig) -> float:
    """Seconds for the networks' own work on one rollout's shapes (data from a real rollout): the same calls
    ``ppo.train`` makes, minus everything else (``_bound_rollout``, then ``_bound_update``)."""
    start = time.perf_counter()
    _bound_rollout(parts, buf)
    _bound_update(parts, buf, algo)
    return time.perf_counter() - start


class _PhaseTimes(Callback):
    """Fastest of the measured updates per phase (the trainer's timings), and the compute bound after each."""

    def __init__(self, bound: Parts, algo: AlgoConfig, warmup: int = 1) -> None:
        self.bound, self.algo, self.warmup = bound, algo, warmup
        self.rollout_s = self.update_s = self.bound_s = self.rollout_cpu = self.update_cpu = math.inf
        self.measured, self.threads = 0, 0
        self.rollout_flops = self.update_flops = 0

    def on_update_end(self, info: TrainInfo) -> bool:
        assert info.rollout is not None  # always set by the trainer
        if info.updates <= self.warmup:  # the twin warms up too (Adam's state, autograd), unmeasured
            compute_bound_seconds(self.bound, info.rollout, self.algo)
            # the FLOPs depend on the shapes alone: counted once, on the twin
            buf = info.rollout
            self.rollout_flops = count_flops(lambda: _bound_rollout(self.bound, buf))
            self.update_flops = count_flops(lambda: _bound_update(self.bound, buf, self.algo))
            return True
        self.rollout_s, self.update_s = min(self.rollout_s, info.rollout_s), min(self.update_s, info.update_s)
        self.rollout_cpu = min(self.rollout_cpu, info.rollout_cpu_s)
        self.update_cpu = min(self.update_cpu, info.update_cpu_s)
        # alternating with training, so both see the same load of a shared machine
        self.bound_s = min(self.bound_s, compute_bound_seconds(self.bound, info.rollout, self.algo))
        self.measured += 1
        self.threads = torch.get_num_threads()  # what the trainer runs on: the config's torch_threads
        return True


def bench_one(env: str, arch: str, updates: int, overrides: Sequence[str] = (), threads: int = 1,
              run_dir: Path | None = None, peaks: Peaks | None = None) -> TrainBenchRow:
    """One row: ``ppo.train`` for ``updates`` + 1 updates on ``threads`` torch threads, in ``run_dir`` (a
    temporary folder if None).

    Fastest of ``updates`` repeats per phase: on a shared machine the minimum is the reading least disturbed
    by other processes."""
    base = compose([f"env={env}", f"arch={arch}", *overrides])
    steps_per_update = base.algo.num_envs * base.algo.num_steps
    cfg = compose([f"env={env}", f"arch={arch}", *overrides, f"algo.total_steps={(updates + 1) * steps_per_update}",
                   f"torch_threads={threads}", "algo.log_stdout=false", "device=cpu"])  # a CPU bench, as before
    algo = cfg.algo
    bound = build_parts(cfg, torch.device("cpu"))  # before the run's own: ppo.train seeds everything again
    timer = _PhaseTimes(bound, algo)
    with tempfile.TemporaryDirectory(prefix="capcli-bench-train-") as tmp:
        result = train(cfg, RunDir(run_dir if run_dir is not None else Path(tmp)), callbacks=[timer])
    if result.updates != updates + 1 or timer.measured != updates:
        raise RuntimeError(f"bench train: the trainer ran {result.updates} updates ({timer.measured} measured), "
                           f"{updates + 1} were asked for")
    total = timer.rollout_s + timer.update_s
    if peaks is None or peaks.threads != timer.threads:
        torch.set_num_threads(timer.threads)
        peaks = measure_peaks()
    flops = timer.rollout_flops + timer.update_flops
    gflops = flops / total / 1e9
    return TrainBenchRow(
        env, arch, algo.num_envs, algo.num_steps, cfg.env.team_size, timer.threads,
        end_to_end_sps=steps_per_update / total, rollout_share=timer.rollout_s / total,
        update_share=timer.update_s / total, rollout_sps=steps_per_update / timer.rollout_s,
        update_sps=steps_per_update / timer.update_s, bound_sps=steps_per_update / timer.bound_s,
        of_bound=(steps_per_update / total) / (steps_per_update / timer.bound_s),
        end_to_end_cpu_sps=steps_per_update / (timer.rollout_cpu + timer.update_cpu),
        rollout_flops_per_step=timer.rollout_flops / steps_per_update,
        update_flops_per_step=timer.update_flops / steps_per_update, gflops=gflops,
        bound_gflops=flops / timer.bound_s / 1e9, peak_fp32_gflops=peaks.fp32_gflops,
        peak_bf16_gflops=peaks.bf16_gflops, of_fp32_peak=gflops / peaks.fp32_gflops,
        of_bf16_peak=gflops / peaks.bf16_gflops,
    )


def _named(group: str, overrides: Sequence[str]) -> list[str]:
    """The options ``env=a,b`` (or ``arch=...``) names among the overrides: the rows are then those alone (a
    plugin's arch or env included), instead of every built-in one under a label that is not what trained."""
    for o in overrides:
        key, eq, value = o.partition("=")
        if eq and key == group:
            return [v.strip() for v in value.split(",") if v.strip()]
    return []


def _experiment_env(overrides: Sequence[str]) -> list[str]:
    """Both envs; with ``experiment=`` named, the env that experiment composes to (a pinned preset such as
    ``hour_hmt`` sets its env's own keys, which the other env would refuse)."""
    if not _named("experiment", overrides):
        return ["hsn", "hmt"]
    return [compose(list(overrides)).env.name]


def _thread_counts(values: list[str]) -> list[int]:
    """``torch_threads=N`` (or ``=1,4``) among the overrides: the rows' thread counts, instead of 1 and all."""
    try:
        counts = [int(v) for v in values]
    except ValueError:
        counts = [0]
    if any(c < 1 for c in counts):
        raise UserError(f"torch_threads={','.join(values)}: expected whole numbers >= 1, e.g. torch_threads=1,2")
    return sorted(set(counts))


def run_train_bench(json_lines: bool, updates: int, overrides: Sequence[str] = ()) -> list[TrainBenchRow]:
    """Print one row per (threads, env, arch): 1 torch thread, then all of torch's threads if more.

    ``overrides``: Hydra overrides of the composed config (e.g. ``algo.num_envs=256``); ``env=``, ``arch=`` and
    ``torch_threads=`` (comma lists too) choose the rows. Without ``env=``, both envs, or the experiment's own env
    when ``experiment=`` is named."""
    if updates < 1:
        raise UserError(f"--updates must be >= 1, got {updates}")
    rest = [o for o in overrides if o.split("=")[0] not in ("env", "arch", "torch_threads")]
    envs, archs = _named("env", overrides) or _experiment_env(rest), _named("arch", overrides) or list(ARCHS)
    thread_counts = _thread_counts(_named("torch_threads", overrides)) or sorted({1, torch.get_num_threads()})
    rows = []
    if not json_lines:
        print(f"{'env':4} {'arch':10} {'B x T':>8} {'thr':>3} {'e2e sps':>9} {'rollout':>8} {'update':>7} "
              f"{'bound sps':>10} {'of bound':>8} {'cpu sps':>8} {'kFLOP/step':>10} {'GFLOP/s':>8} "
              f"{'of fp32':>7} {'of bf16':>7}")
    peaks: dict[int, Peaks] = {}
    for n_threads, env, arch in [(n, e, a) for n in thread_counts for e in envs for a in archs]:
        if n_threads not in peaks:  # the core's peaks, once per thread count of this call
            torch.set_num_threads(n_threads)
            peaks[n_threads] = measure_peaks()
        row = bench_one(env, arch, updates, rest, threads=n_threads, peaks=peaks[n_threads])
        rows.append(row)
        if json_lines:
            print(json.dumps(asdict(row)), flush=True)
        else:
            print(f"{row.env:4} {row.arch:10} {f'{row.num_envs}x{row.num_steps}':>8} {row.threads:>3} "
                  f"{row.end_to_end_sps:9.0f} {row.rollout_share:8.0%} {row.update_share:7.0%} "
                  f"{row.bound_sps:10.0f} {row.of_bound:8.0%} {row.end_to_end_cpu_sps:8.0f} "
                  f"{(row.rollout_flops_per_step + row.update_flops_per_step) / 1e3:10.1f} {row.gflops:8.1f} "
                  f"{row.of_fp32_peak:7.1%} {row.of_bf16_peak:7.1%}", flush=True)
    if peaks and not json_lines:
        print("peaks (2048^3 matmul): " + "; ".join(f"{t} thread(s): FP32 {p.fp32_gflops:.1f}, BF16 "
                                                   f"{p.bf16_gflops:.1f} GFLOP/s" for t, p in peaks.items()))
    return rows
