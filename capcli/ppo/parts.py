"""Everything a training run holds (env, resampler, actor, critic, target critic, optimiser,
generator), built identically from (config, seed), and the device and settings checks."""

from __future__ import annotations

import copy
import random
import warnings
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass

import numpy as np
import torch

from capcli.envs import make_env
from capcli.envs.api import Env
from capcli.envs.device import resolve_device  # noqa: F401 (the trainer's name for it)
from capcli.envs.teams import TeamResampler
from capcli.policies import CentralCritic, get_arch, make_critic
from capcli.policies.protocol import Actor
from capcli.policies.registry import build_actor
from capcli.schema import ADVANTAGES, AlgoConfig, TrainConfig


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Torch's intra-op thread count is ``n`` inside (0: left as it is), and what it was again after.

    ``ppo.train`` is the one place a run's ``torch_threads`` is applied, so the job, ``bench train`` (one row
    per thread count, through the config) and a notebook's call all train on the config's count; restoring
    it keeps a caller's own setting (a test's, the next bench row's) intact.
    """
    before = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def autocast(precision: str, device: torch.device) -> AbstractContextManager[object]:
    """The networks' precision inside: bf16 autocast for ``precision='bf16'`` (``algo.precision``: matrix
    products in bf16, reductions and the weights in fp32), nothing for fp32. Callers cast what leaves the
    networks to fp32, so the losses, GAE and the rollout's log-probabilities are fp32 either way."""
    if precision != "bf16":
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def has_bf16_instructions() -> bool:
    """Whether the CPU has native BF16 arithmetic (AVX512_BF16 or AMX); without, bf16 is emulated and slower."""
    probe = getattr(torch.backends.cpu, "get_cpu_capability", None)
    capability = probe() if probe is not None else ""
    return "AMX" in capability or bool(getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)())


def warn_slow_bf16(algo: AlgoConfig, device: torch.device) -> None:
    """bf16 without the CPU's BF16 instructions is emulated: it trains, slower than fp32. Say so once."""
    if algo.precision == "bf16" and device.type == "cpu" and not has_bf16_instructions():
        warnings.warn("algo.precision=bf16 on a CPU without BF16 instructions (AVX512_BF16 or AMX): torch emulates "
                      "it, and training will be slower than fp32", RuntimeWarning, stacklevel=2)


def check_algo(algo: AlgoConfig) -> None:
    positive = ["num_envs", "num_steps", "update_epochs", "num_minibatches", "checkpoint_every", "nstep",
                "target_update_every", "resample_every", "log_every"]
    bad = [
        f"{name}={getattr(algo, name)!r}"
        for name in positive
        if not (isinstance(getattr(algo, name), int) and getattr(algo, name) >= 1)
    ]
    if bad:
        raise ValueError(f"algo settings must be integers >= 1: {', '.join(bad)}")
    if algo.num_minibatches > algo.num_envs * algo.num_steps:
        raise ValueError(f"algo.num_minibatches={algo.num_minibatches} exceeds the rollout's num_envs x num_steps "
                         f"= {algo.num_envs * algo.num_steps} rows")
    if algo.advantage not in ADVANTAGES:
        raise ValueError(f"algo.advantage must be one of {list(ADVANTAGES)}, got {algo.advantage!r}")


@dataclass
class Parts:
    """Everything a training run holds; built identically from (config, seed)."""

    env: Env
    resampler: TeamResampler
    actor: Actor
    critic: CentralCritic
    target_critic: CentralCritic
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    """Action sampling and minibatch shuffling (checkpointed)."""
    device: torch.device
    precision: str = "fp32"
    """``algo.precision``: what ``autocast`` runs the networks' forward and backward in."""


def build_parts(cfg: TrainConfig, device: torch.device) -> Parts:
    get_arch(cfg.arch.name)  # bad settings fail before anything is built
    check_algo(cfg.algo)
    warn_slow_bf16(cfg.algo, device)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    algo = cfg.algo
    env = make_env(cfg.env.name, algo.num_envs, cfg.env.team_size, variant=cfg.env.variant, seed=cfg.seed,
                   device=str(device), comm_radius=cfg.env.comm_radius, safety=cfg.env.safety)
    resampler = TeamResampler(
        cfg.env.name, algo.num_envs, resample_every=algo.resample_every, seed=cfg.seed, device=str(device)
    )
    get_arch(cfg.arch.name).check_team(resampler.team)
    actor = build_actor(cfg.arch, env.obs_dim, env.cap_dim).to(device)
    critic = make_critic(cfg.arch.name, env.obs_dim, env.cap_dim, cfg.env.team_size, cfg.arch.hidden).to(device)
    target_critic = copy.deepcopy(critic).requires_grad_(False)
    # Two groups so the gradient norm is clipped per network (as separate actor and critic
    # optimisers would): large early value errors must not shrink the policy's step.
    groups = [{"params": list(actor.parameters())}, {"params": list(critic.parameters())}]
    # The fused kernel: one pass per tensor instead of ~10 ops (deterministic; same Adam, rounding aside).
    optimizer = torch.optim.Adam(groups, lr=algo.learning_rate, eps=algo.adam_eps, fused=device.type in ("cpu", "cuda"))
    generator = torch.Generator(device=device).manual_seed(cfg.seed)
    return Parts(env, resampler, actor, critic, target_critic, optimizer, generator, device, algo.precision)
