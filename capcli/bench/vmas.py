"""``capcli bench env --vs-vmas``: capcli's HSN and HMT against VMAS's ``navigation`` in one run.

Same protocol for all three (``capcli.bench.env.measure``'s): 4 robots/agents, uniform random
discrete actions drawn ahead of time and cycled, one batch stepped for about ``seconds`` after a
warm-up, best of 5 windows (median too), one torch thread. capcli resets finished envs by mask
(HSN's episodes end every 81 steps); VMAS ``navigation`` has no time limit here (``max_steps=None``,
VMAS's default) and finished envs are reset with ``reset_at`` (rare with random actions), so VMAS
is timed on nearly pure steps. VMAS needs the extra ``capcli[vmas]``.
"""

from __future__ import annotations

import json
import time

import torch

from capcli.errors import UserError

BATCH_SIZES = (1, 64, 1024, 8192)
TEAM_SIZE = 4
_ACTION_POOL = 32
VMAS_SCENARIO = "navigation"


def measure_vmas(num_envs: int, seconds: float, n_agents: int = TEAM_SIZE, windows: int = 5) -> dict:
    """Env steps/s of VMAS ``navigation`` with random discrete actions (the protocol of the module docstring)."""
    from capcli.interop import require

    vmas = require("vmas")
    env = vmas.make_env(VMAS_SCENARIO, num_envs=num_envs, device="cpu", continuous_actions=False, seed=0,
                        n_agents=n_agents)
    n_actions = env.action_space[0].n
    g = torch.Generator().manual_seed(0)
    pool = [[torch.randint(0, n_actions, (num_envs,), generator=g) for _ in range(n_agents)]
            for _ in range(_ACTION_POOL)]
    env.reset()
    for a in pool[:5]:
        env.step(a)
    steps, rates = 0, []
    for _ in range(windows):
        start = time.perf_counter()
        deadline, done_steps = start + seconds / windows, steps
        while True:
            for _ in range(8):
                _, _, done, _ = env.step(pool[steps % _ACTION_POOL])
                steps += 1
                if bool(done.any()):
                    for i in done.nonzero().flatten().tolist():
                        env.reset_at(i)
            now = time.perf_counter()
            if now >= deadline:
                break
        rates.append((steps - done_steps) / (now - start))
    rates.sort()
    best, median = rates[-1], rates[len(rates) // 2]
    return {"env": f"vmas-{VMAS_SCENARIO}", "num_envs": num_envs, "team_size": n_agents,
            "env_steps_per_s": round(best * num_envs, 1), "robot_steps_per_s": round(best * num_envs * n_agents, 1),
            "us_per_step": round(1e6 / best, 2), "median_env_steps_per_s": round(median * num_envs, 1),
            "torch_threads": torch.get_num_threads()}


def run_vmas_bench(json_lines: bool, seconds: float, batch_sizes: tuple[int, ...] = BATCH_SIZES) -> list[dict]:
    """HSN, HMT and VMAS navigation at each batch size (1 torch thread), then capcli / VMAS ratios."""
    from capcli.bench.env import measure
    from capcli.interop import require

    if seconds <= 0:
        raise UserError(f"--seconds must be > 0, got {seconds}")
    require("vmas")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows: list[dict] = []
    try:
        for b in batch_sizes:
            for name in ("hsn", "hmt"):
                rows.append(measure(name, b, seconds))
                if json_lines:
                    print(json.dumps(rows[-1]), flush=True)
            rows.append(measure_vmas(b, seconds))
            if json_lines:
                print(json.dumps(rows[-1]), flush=True)
    finally:
        torch.set_num_threads(threads)
    vm = {r["num_envs"]: r for r in rows if r["env"].startswith("vmas")}
    ratios = [{"env": r["env"], "num_envs": r["num_envs"],
               "vs_vmas": round(r["env_steps_per_s"] / vm[r["num_envs"]]["env_steps_per_s"], 1)}
              for r in rows if not r["env"].startswith("vmas")]
    if json_lines:
        for r in ratios:
            print(json.dumps({"ratio": r}), flush=True)
        return rows
    print(f"team size {TEAM_SIZE}, random actions, 1 torch thread, {seconds:g} s per row; best of 5 windows "
          f"(median in the last column); VMAS {VMAS_SCENARIO} with discrete actions")
    print(f"{'env':<16}{'B':>6}{'env steps/s':>14}{'robot steps/s':>16}{'us/step':>11}{'median/s':>14}")
    for r in rows:
        print(f"{r['env']:<16}{r['num_envs']:>6}{r['env_steps_per_s']:>14,.0f}{r['robot_steps_per_s']:>16,.0f}"
              f"{r['us_per_step']:>11.1f}{r['median_env_steps_per_s']:>14,.0f}")
    print("capcli / VMAS (env steps/s): " + ", ".join(f"{r['env']} B={r['num_envs']}: {r['vs_vmas']:.1f}x"
                                                     for r in ratios))
    return rows
