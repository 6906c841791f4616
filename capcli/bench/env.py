"""``capcli bench env``: env steps per second with random actions, per env and batch size."""

from __future__ import annotations

import json
import sys
import time
from typing import TypedDict

import torch

from capcli.envs import ENV_NAMES, make_env
from capcli.envs.device import resolve_device
from capcli.errors import UserError

BATCH_SIZES = (1, 64, 1024, 8192)
TEAM_SIZE = 4
_ACTION_POOL = 32  # pre-drawn action tensors, cycled, so the RNG is not timed


def measure(name: str, num_envs: int, seconds: float, team_size: int = TEAM_SIZE, windows: int = 5,
            device: torch.device | str = "cpu", **options) -> dict:
    """Steps one batch for about ``seconds`` (after a warm-up), resetting finished envs by mask.

    The time is split into ``windows``; the best window gives ``env_steps_per_s`` (the timeit
    convention: other processes only ever slow a window down) and the median window
    ``median_env_steps_per_s``.
    """
    device = torch.device(device)
    env = make_env(name, num_envs, team_size, seed=0, device=device, **options)
    g = torch.Generator().manual_seed(0)
    actions = [torch.randint(0, 5, (num_envs, team_size), generator=g).to(device) for _ in range(_ACTION_POOL)]
    for a in actions[:5]:
        env.step(a)
    steps, rates = 0, []
    for _ in range(windows):
        start = time.perf_counter()
        deadline, done_steps = start + seconds / windows, steps
        while True:
            for _ in range(8):
                result = env.step(actions[steps % _ACTION_POOL])
                steps += 1
                done = result.done
                if bool(done.any()):
                    env.reset(mask=done)
            if device.type == "cuda":  # the clock reads when the kernels are done, not queued
                torch.cuda.synchronize(device)
            now = time.perf_counter()
            if now >= deadline:
                break
        rates.append((steps - done_steps) / (now - start))
    rates.sort()
    best, median = rates[-1], rates[len(rates) // 2]
    return {
        "env": name,
        "num_envs": num_envs,
        "team_size": team_size,
        "env_steps_per_s": round(best * num_envs, 1),
        "robot_steps_per_s": round(best * num_envs * team_size, 1),
        "us_per_step": round(1e6 / best, 2),
        "median_env_steps_per_s": round(median * num_envs, 1),
        "torch_threads": torch.get_num_threads(),
        "device": str(device) if device.type == "cpu" else f"{device} ({torch.cuda.get_device_name(device)})",
    }


def _thread_counts() -> tuple[int, ...]:
    """1 thread and torch's default: on a loaded machine extra intra-op threads can cost 10x."""
    default = torch.get_num_threads()
    return (1,) if default == 1 else (1, default)


class _Quick(TypedDict):
    seconds: float
    batch_sizes: tuple[int, ...]
    threads: tuple[int, ...]


QUICK: _Quick = {"seconds": 2.0, "batch_sizes": (1, 1024), "threads": (1,)}
"""``--quick``: one torch thread, two batch sizes, 2 s a row: a reading in about 10 s."""


def run_env_bench(json_lines: bool, seconds: float, batch_sizes: tuple[int, ...] = BATCH_SIZES,
                  quick: bool = False, device: str = "cpu") -> None:
    if seconds <= 0:
        raise UserError(f"--seconds must be > 0, got {seconds}")
    try:
        where = resolve_device(device)
    except ValueError as err:
        raise UserError(f"--device: {err}") from None
    threads_to_try = QUICK["threads"] if quick else _thread_counts()
    rows_total = len(threads_to_try) * len(ENV_NAMES) * len(batch_sizes)
    # said up front, on stderr (the --json lines stay clean): the rows are timed, set-up adds a little
    print(f"bench env: {rows_total} rows ({len(ENV_NAMES)} envs x batch sizes {','.join(map(str, batch_sizes))} x "
          f"{len(threads_to_try)} thread setting{'s' * (len(threads_to_try) > 1)}) of {seconds:g} s: about "
          f"{rows_total * seconds * 1.1 + 2:.0f} s" + ("" if quick else "; --quick gives a reading in about 10 s"),
          file=sys.stderr, flush=True)
    default = torch.get_num_threads()
    rows = []
    try:
        for threads in threads_to_try:
            torch.set_num_threads(threads)
            for name in ENV_NAMES:
                for b in batch_sizes:
                    row = measure(name, b, seconds, device=where)
                    rows.append(row)
                    if json_lines:
                        print(json.dumps(row), flush=True)
    finally:
        torch.set_num_threads(default)
    if json_lines:
        return
    print(f"team size {TEAM_SIZE}, random actions, HSN with safety on, on {rows[0]['device']}, {seconds:g} s per row; "
          "best of 5 windows (median in the last column)")
    print(f"{'env':<5}{'B':>6}{'threads':>9}{'env steps/s':>14}{'robot steps/s':>16}{'us/step':>11}{'median/s':>14}")
    for r in rows:
        print(f"{r['env']:<5}{r['num_envs']:>6}{r['torch_threads']:>9}{r['env_steps_per_s']:>14,.0f}"
              f"{r['robot_steps_per_s']:>16,.0f}{r['us_per_step']:>11.1f}{r['median_env_steps_per_s']:>14,.0f}")
