"""``capcli bench peers``: capcli's PPO against BenchMARL MAPPO and SB3 PPO on capcli's own HSN.

Every system trains on the same env (HSN, 4 robots, the 5 training teams redrawn every 10
episodes per env, as capcli trains), on the same machine, in one command: each system in a
fresh child interpreter of its own (one after another, one torch thread each), so peak memory is
its own and no system warms the caches of the next. Peers reach the env through the adapters
(``capcli.interop.torchrl`` for BenchMARL, ``capcli.interop.pettingzoo`` + SuperSuit for SB3).

Each system trains for ``seconds`` of training wall time (or ``max_steps`` env steps, whichever
comes first). After each of its own updates, the clock stops and the greedy policy plays the
same evaluation episodes (every training team, ``eval_episodes`` each, fixed seed) in
``capcli.envs``; the mean team return is the curve. Reported per system: env steps/s end to end
(training wall time, evaluation excluded), wall time and env steps to the first evaluation at
or above ``target``, best and final return, and the child's peak RSS. An env step is one joint
action of one team (SB3 counts one per robot: its count is divided by the team size).

capcli's side is the real trainer, ``ppo.train``, driven through its callbacks (``capcli.ppo.callbacks``): its
log row and checkpoints are in its training wall time, as they are in every run it trains. The row, the
greedy evaluation and the budget are in ``capcli.bench.budget``, the systems in ``capcli.bench.peer_systems``.
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict

import torch

from capcli.bench import peer_systems
from capcli.bench.budget import DEFAULT_TARGET, ENV, TEAM_SIZE, Budget, GreedyEval, PeerRow
from capcli.errors import UserError

__all__ = ["DEFAULT_TARGET", "ENV", "PEER_OF", "SYSTEMS", "TEAM_SIZE", "Budget", "GreedyEval", "PeerRow", "race",
           "ratios", "return_at", "run_peers_bench", "run_system"]

SYSTEMS = ("capcli-ca_cc_gnn", "capcli-ca_mlp", "benchmarl-mappo-mlp", "benchmarl-mappo-gnn", "sb3-ppo")
PEER_OF = {"benchmarl-mappo-mlp": "capcli-ca_mlp", "benchmarl-mappo-gnn": "capcli-ca_cc_gnn",
           "sb3-ppo": "capcli-ca_mlp"}
"""Which capcli system each peer is compared with (same observation, MLP with MLP, GNN with GNN)."""

_NEEDS = {
    "benchmarl-mappo-mlp": (("benchmarl", "torchrl"), ("torchrl", "torchrl"), ("tensordict", "torchrl")),
    "benchmarl-mappo-gnn": (("benchmarl", "torchrl"), ("torchrl", "torchrl"), ("torch_geometric", "torchrl")),
    "sb3-ppo": (("stable_baselines3", "peers"), ("supersuit", "pettingzoo"), ("pettingzoo", "pettingzoo")),
}


def missing_extra(system: str) -> str:
    """'' if the system's packages import, else the install line."""
    import importlib.util

    for module, extra in _NEEDS.get(system, ()):
        if importlib.util.find_spec(module) is None:
            return f"{module} is not installed: pip install 'capcli[{extra}]'"
    return ""


def run_system(system: str, seconds: float, max_steps: int, target: float, seed: int = 0,
               eval_episodes: int = 4, quick: bool = False) -> PeerRow:
    """Train one system in this process (one torch thread) and return its row."""
    import tempfile

    torch.set_num_threads(1)
    os.environ.setdefault("TQDM_DISABLE", "1")  # BenchMARL's progress bar
    row = PeerRow(system, "ok", target=target)
    budget = Budget(row, seconds, max_steps, GreedyEval(ENV, eval_episodes))
    try:
        if system.startswith("capcli-"):
            row.settings = peer_systems.train_capcli(system.removeprefix("capcli-"), budget, seed)
        elif system.startswith("benchmarl-"):
            with tempfile.TemporaryDirectory() as tmp:
                row.settings = peer_systems.train_benchmarl(system.endswith("gnn"), budget, seed, tmp, quick)
        elif system == "sb3-ppo":
            row.settings = peer_systems.train_sb3(budget, seed, copies=2 if quick else 16)
        else:
            raise ValueError(f"unknown system {system!r}; expected one of {list(SYSTEMS)}")
    except ValueError:
        raise
    except Exception as err:  # a peer that breaks must not take the race down
        row.status, row.reason = "failed", f"{type(err).__name__}: {err}"
        traceback.print_exc()
    row.env_steps_per_s = round(row.env_steps / row.train_wall_s, 1) if row.train_wall_s > 0 else 0.0
    row.peak_rss_mb = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return row


_ROW_MARK = "CAPCLI_PEER_ROW "


def _child_main() -> None:
    """Entry of a race child: arguments as JSON on stdin, the row as one marked JSON line on stdout."""
    os.environ["TQDM_DISABLE"] = "1"  # before anything imports tqdm (BenchMARL's progress bar)
    args = json.loads(sys.stdin.read())
    try:
        row = asdict(run_system(**args))
    except BaseException as err:
        row = {"system": args["system"], "status": "failed", "reason": f"{type(err).__name__}: {err}"}
    print(_ROW_MARK + json.dumps(row, default=float), flush=True)


def _run_child(args: dict, timeout: float) -> dict:
    """One system in a fresh interpreter (``python -c``: nothing of the caller's ``__main__`` is re-run)."""
    code = "from capcli.bench.peers import _child_main; _child_main()"
    try:
        done = subprocess.run([sys.executable, "-c", code], input=json.dumps(args), stdout=subprocess.PIPE,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"system": args["system"], "status": "failed", "reason": f"timed out after {timeout:.0f} s"}
    for line in reversed(done.stdout.splitlines()):
        if line.startswith(_ROW_MARK):
            return json.loads(line[len(_ROW_MARK):])
    return {"system": args["system"], "status": "failed",
            "reason": f"no result from the child process (exit code {done.returncode})"}


def race(systems: Sequence[str] = SYSTEMS, seconds: float = 60.0, max_steps: int = 10**9,
         target: float = DEFAULT_TARGET, seed: int = 0, eval_episodes: int = 4, quick: bool = False,
         on_row: Callable[[PeerRow], None] | None = None) -> list[PeerRow]:
    """Each system in a fresh child interpreter, one after another; skipped systems say why."""
    unknown = [s for s in systems if s not in SYSTEMS]
    if unknown:
        raise UserError(f"unknown system(s) {unknown}; expected some of {list(SYSTEMS)}")
    if seconds <= 0 or max_steps < 1:
        raise UserError(f"--seconds must be > 0 and --max-steps >= 1, got {seconds} and {max_steps}")
    rows = []
    for system in systems:
        reason = missing_extra(system)
        if reason:
            row = PeerRow(system, "skipped", reason=reason, target=target)
        else:
            args = dict(system=system, seconds=seconds, max_steps=max_steps, target=target, seed=seed,
                        eval_episodes=eval_episodes, quick=quick)
            got = _run_child(args, timeout=seconds * 20 + 600)
            got["curve"] = [tuple(c) for c in got.get("curve", [])]
            for k in ("best_return", "final_return"):
                if got.get(k) is None:
                    got.pop(k, None)
            row = PeerRow(**{k: v for k, v in got.items() if k in PeerRow.__dataclass_fields__})
        rows.append(row)
        if on_row is not None:
            on_row(row)
    return rows


def return_at(row: PeerRow, steps: int) -> float | None:
    """The row's greedy return at ``steps`` env steps: linear between evaluations, from the untrained
    policy's return at 0 steps; None past its last evaluation (or before its first, with no start)."""
    curve = [(s, r) for s, _, r in row.curve]
    if not curve or steps > curve[-1][0]:
        return None
    if row.start_return is None:
        if steps < curve[0][0]:
            return None
        prev = curve[0]
    else:
        prev = (0, row.start_return)
    for s, r in curve:
        if s >= steps:
            if s == prev[0]:
                return r
            return prev[1] + (r - prev[1]) * (steps - prev[0]) / (s - prev[0])
        prev = (s, r)
    return None


def ratios(rows: Sequence[PeerRow]) -> list[dict]:
    """capcli against each peer: speed, time to target, return at the peer's env steps."""
    by = {r.system: r for r in rows}
    out = []
    for peer, mine in PEER_OF.items():
        p, c = by.get(peer), by.get(mine)
        if p is None or c is None or p.status != "ok" or c.status != "ok":
            continue
        at = return_at(c, p.env_steps)
        # reached implies the target's step and wall time are set; a 0 (reached at once) gives no ratio
        wall = (p.wall_to_target_s, c.wall_to_target_s) if p.reached and c.reached else (None, None)
        steps = (p.steps_to_target, c.steps_to_target) if p.reached and c.reached else (None, None)
        out.append({
            "capcli": mine, "peer": peer,
            "env_steps_per_s": round(c.env_steps_per_s / p.env_steps_per_s, 1) if p.env_steps_per_s else None,
            "wall_to_target": round(wall[0] / wall[1], 1) if wall[0] is not None and wall[1] else None,
            "env_steps_to_target": round(steps[0] / steps[1], 2) if steps[0] is not None and steps[1] else None,
            "peer_env_steps": p.env_steps, "peer_final_return": p.final_return,
            "capcli_return_at_peer_steps": None if at is None else round(at, 1),
        })
    return out


def _fmt(x, spec: str, none: str = "-") -> str:
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def run_peers_bench(json_lines: bool = False, seconds: float = 60.0, max_steps: int = 10**9,
                    target: float = DEFAULT_TARGET, systems: Sequence[str] | None = None, seed: int = 0,
                    eval_episodes: int = 4, quick: bool = False) -> list[PeerRow]:
    """The race, printed as a table (or one JSON object per system with ``--json``), then the ratios."""
    systems = tuple(systems) if systems else SYSTEMS

    def show(row: PeerRow) -> None:
        if json_lines:
            d = asdict(row)
            d["best_return"] = None if not math.isfinite(row.best_return) else row.best_return
            d["final_return"] = None if not math.isfinite(row.final_return) else row.final_return
            print(json.dumps(d), flush=True)
        elif row.status != "ok":
            print(f"{row.system:<22} {row.status}: {row.reason}", flush=True)
        else:
            reach = (f"{_fmt(row.wall_to_target_s, '.1f')} s / {row.steps_to_target:,}" if row.reached
                     else "not reached")
            print(f"{row.system:<22} {row.env_steps_per_s:>9,.0f} {row.env_steps:>9,} {row.train_wall_s:>7.1f} "
                  f"{reach:>22} {row.best_return:>8.0f} {row.final_return:>8.0f} {row.peak_rss_mb:>7.0f}", flush=True)

    if not json_lines:
        print(f"HSN, {TEAM_SIZE} robots, training teams; {seconds:g} s of training per system (evaluation "
              f"excluded), 1 torch thread each; target greedy return {target:g}")
        print(f"{'system':<22} {'steps/s':>9} {'steps':>9} {'wall s':>7} {'to target (s / steps)':>22} "
              f"{'best':>8} {'final':>8} {'RSS MB':>7}")
    rows = race(systems, seconds, max_steps, target, seed, eval_episodes, quick, on_row=show)
    rs = ratios(rows)
    if json_lines:
        for r in rs:
            print(json.dumps({"ratio": r}), flush=True)
        return rows
    for r in rs:
        print(f"{r['capcli']} vs {r['peer']}: {_fmt(r['env_steps_per_s'], '.1f')}x env steps/s, "
              f"{_fmt(r['wall_to_target'], '.1f')}x faster to target, {_fmt(r['env_steps_to_target'], '.2f')}x "
              f"env steps to target (peer/capcli); at the peer's {r['peer_env_steps']:,} steps: capcli "
              f"{_fmt(r['capcli_return_at_peer_steps'], '.0f')} vs peer {_fmt(r['peer_final_return'], '.0f')}")
    return rows
