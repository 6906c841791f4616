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
from capcli.bench.budget import DEFAULT_TARGET, ENV, PEER_BUDGET, TARGET_WHY, TEAM_SIZE, Budget, GreedyEval, PeerRow
from capcli.errors import UserError

__all__ = ["DEFAULT_TARGET", "ENV", "PEER_OF", "SYSTEMS", "TEAM_SIZE", "Budget", "GreedyEval", "PeerRow", "race",
           "ratios", "return_at", "run_peers_bench", "run_system"]

SYSTEMS = ("capcli-ca_cc_gnn", "capcli-ca_mlp", "benchmarl-mappo-mlp", "benchmarl-mappo-gnn", "sb3-ppo",
           "sb3-ppo-tuned")
PEER_OF = {"benchmarl-mappo-mlp": "capcli-ca_mlp", "benchmarl-mappo-gnn": "capcli-ca_cc_gnn",
           "sb3-ppo": "capcli-ca_mlp", "sb3-ppo-tuned": "capcli-ca_mlp"}
"""Which capcli system each peer is compared with (same observation, MLP with MLP, GNN with GNN)."""

_NEEDS = {
    "benchmarl-mappo-mlp": (("benchmarl", "torchrl"), ("torchrl", "torchrl"), ("tensordict", "torchrl")),
    "benchmarl-mappo-gnn": (("benchmarl", "torchrl"), ("torchrl", "torchrl"), ("torch_geometric", "torchrl")),
    "sb3-ppo": (("stable_baselines3", "peers"), ("supersuit", "pettingzoo"), ("pettingzoo", "pettingzoo")),
}
_NEEDS["sb3-ppo-tuned"] = _NEEDS["sb3-ppo"]


def missing_extra(system: str) -> str:
    """'' if the system's packages import, else the install line."""
    import importlib.util

    for module, extra in _NEEDS.get(system, ()):
        if importlib.util.find_spec(module) is None:
            return f"{module} is not installed: pip install 'capcli[{extra}]'"
    return ""


def run_system(system: str, seconds: float, max_steps: int, target: float, seed: int = 0,
               eval_episodes: int = 4, quick: bool = False, stop_at_target: bool = False,
               capcli_overrides: Sequence[str] = ()) -> PeerRow:
    """Train one system in this process (one torch thread) and return its row."""
    import tempfile

    torch.set_num_threads(1)
    os.environ.setdefault("TQDM_DISABLE", "1")  # BenchMARL's progress bar
    row = PeerRow(system, "ok", target=target)
    budget = Budget(row, seconds, max_steps, GreedyEval(ENV, eval_episodes), stop_at_target=stop_at_target)
    try:
        if system.startswith("capcli-"):
            row.settings = peer_systems.train_capcli(system.removeprefix("capcli-"), budget, seed, capcli_overrides)
        elif system.startswith("benchmarl-"):
            with tempfile.TemporaryDirectory() as tmp:
                row.settings = peer_systems.train_benchmarl(system.endswith("gnn"), budget, seed, tmp, quick)
        elif system in ("sb3-ppo", "sb3-ppo-tuned"):
            copies = 2 if quick else 16
            tuned = peer_systems.sb3_tuned_settings(capcli_overrides, copies) if system.endswith("tuned") else None
            row.settings = peer_systems.train_sb3(budget, seed, copies=copies, tuned=tuned)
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


def race(systems: Sequence[str] = SYSTEMS, seconds: float = 120.0, max_steps: int = 10**9,
         target: float = DEFAULT_TARGET, seed: int = 0, eval_episodes: int = 4, quick: bool = False,
         on_row: Callable[[PeerRow], None] | None = None, peer_budget: float = PEER_BUDGET,
         jobs: int = 1, capcli_overrides: Sequence[str] = ()) -> list[PeerRow]:
    """Each system in a fresh child interpreter; skipped systems say why.

    capcli's systems run first, for ``seconds`` each or until they reach ``target``. Each peer then gets
    ``peer_budget`` times its capcli partner's wall time to the target (``peer_budget`` x ``seconds`` when the
    partner did not get there) and stops at the target too. ``peer_budget`` 0: every system trains for
    ``seconds``, target or not. ``jobs``: children at a time (one per core; capcli's pair runs side by side too,
    so every system is timed under the same load)."""
    unknown = [s for s in systems if s not in SYSTEMS]
    if unknown:
        raise UserError(f"unknown system(s) {unknown}; expected some of {list(SYSTEMS)}")
    if seconds <= 0 or max_steps < 1:
        raise UserError(f"--seconds must be > 0 and --max-steps >= 1, got {seconds} and {max_steps}")
    if peer_budget < 0 or jobs < 1:
        raise UserError(f"--peer-budget must be >= 0 and --jobs >= 1, got {peer_budget} and {jobs}")
    stop = peer_budget > 0
    done: dict[str, PeerRow] = {}

    def budget_of(system: str) -> float:
        partner = done.get(PEER_OF.get(system, ""))
        if not stop or system.startswith("capcli-") or partner is None or partner.status != "ok":
            return seconds
        reached_at = partner.wall_to_target_s
        return peer_budget * (reached_at if reached_at is not None else partner.train_wall_s or seconds)

    def run(system: str) -> PeerRow:
        reason = missing_extra(system)
        if reason:
            return PeerRow(system, "skipped", reason=reason, target=target)
        budget = budget_of(system)
        args = dict(system=system, seconds=budget, max_steps=max_steps, target=target, seed=seed,
                    eval_episodes=eval_episodes, quick=quick, stop_at_target=stop,
                    capcli_overrides=list(capcli_overrides))
        got = _run_child(args, timeout=budget * 20 + 600)
        got["curve"] = [tuple(c) for c in got.get("curve", [])]
        for k in ("best_return", "final_return"):
            if got.get(k) is None:
                got.pop(k, None)
        row = PeerRow(**{k: v for k, v in got.items() if k in PeerRow.__dataclass_fields__})
        row.budget_s = budget  # the budget it trained to, rounded only where printed: rounded up, it read as unmet
        return row

    ours = [s for s in systems if s.startswith("capcli-")]
    theirs = [s for s in systems if not s.startswith("capcli-")]
    for wave in (ours, theirs):
        if jobs > 1 and len(wave) > 1:
            from concurrent.futures import ThreadPoolExecutor

            # the longest budgets first, so the cores stay busy to the end
            wave = sorted(wave, key=budget_of, reverse=True)
            with ThreadPoolExecutor(jobs) as pool:
                for system, row in zip(wave, pool.map(run, wave)):
                    done[system] = row
        else:
            for system in wave:
                done[system] = run(system)
        for system in wave:
            if on_row is not None:
                on_row(done[system])
    return [done[s] for s in systems]


def return_at(row: PeerRow, x: float, by: str = "steps") -> float | None:
    """The row's greedy return at ``x`` env steps (``by="steps"``) or ``x`` training seconds (``by="wall"``):
    linear between evaluations, from the untrained policy's return at 0; None past its last evaluation (or
    before its first, with no start)."""
    column = {"steps": 0, "wall": 1}[by]
    curve = [(c[column], c[2]) for c in row.curve]
    if not curve or x > curve[-1][0]:
        return None
    if row.start_return is None:
        if x < curve[0][0]:
            return None
        prev = curve[0]
    else:
        prev = (0, row.start_return)
    for s, r in curve:
        if s >= x:
            if s == prev[0]:
                return r
            return prev[1] + (r - prev[1]) * (x - prev[0]) / (s - prev[0])
        prev = (s, r)
    return None


def _round(x: float | None, digits: int = 1) -> float | None:
    return None if x is None else round(x, digits)


def ratios(rows: Sequence[PeerRow]) -> list[dict]:
    """capcli against each peer (peer / capcli): env steps/s; wall time and env steps to the target (a peer
    that did not get there within its budget gives a lower bound, ``wall_to_target_at_least``); and each
    system's return at equal wall time and at equal env steps (capcli's time and steps to the target)."""
    by = {r.system: r for r in rows}
    out = []
    for peer, mine in PEER_OF.items():
        p, c = by.get(peer), by.get(mine)
        if p is None or c is None or p.status != "ok" or c.status != "ok":
            continue
        # reached implies the target's step and wall time are set; a 0 (reached at once) gives no ratio
        wall = (p.wall_to_target_s, c.wall_to_target_s) if p.reached and c.reached else (None, None)
        steps = (p.steps_to_target, c.steps_to_target) if p.reached and c.reached else (None, None)
        at_wall = c.wall_to_target_s if c.wall_to_target_s is not None else c.train_wall_s
        at_steps = c.steps_to_target if c.steps_to_target is not None else c.env_steps
        out.append({
            "capcli": mine, "peer": peer, "target": c.target, "capcli_reached": c.reached, "peer_reached": p.reached,
            "peer_budget_s": p.budget_s or p.train_wall_s,
            "env_steps_per_s": round(c.env_steps_per_s / p.env_steps_per_s, 1) if p.env_steps_per_s else None,
            "wall_to_target": round(wall[0] / wall[1], 1) if wall[0] is not None and wall[1] else None,
            "wall_to_target_at_least": (round(p.train_wall_s / c.wall_to_target_s, 1)
                                        if not p.reached and c.wall_to_target_s else None),
            "env_steps_to_target": round(steps[0] / steps[1], 2) if steps[0] is not None and steps[1] else None,
            "equal_wall_s": at_wall, "capcli_return_at_equal_wall": _round(return_at(c, at_wall, "wall")),
            "peer_return_at_equal_wall": _round(return_at(p, at_wall, "wall")),
            "equal_env_steps": at_steps, "capcli_return_at_equal_steps": _round(return_at(c, at_steps)),
            "peer_return_at_equal_steps": _round(return_at(p, at_steps)),
            "peer_env_steps": p.env_steps, "peer_final_return": p.final_return, "peer_best_return": p.best_return,
            "capcli_return_at_peer_steps": _round(return_at(c, p.env_steps)),
        })
    return out


def _fmt(x, spec: str, none: str = "-") -> str:
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def run_peers_bench(json_lines: bool = False, seconds: float = 120.0, max_steps: int = 10**9,
                    target: float = DEFAULT_TARGET, systems: Sequence[str] | None = None, seed: int = 0,
                    eval_episodes: int = 4, quick: bool = False, peer_budget: float = PEER_BUDGET,
                    jobs: int = 1, capcli_overrides: Sequence[str] = ()) -> list[PeerRow]:
    """The race, printed as a table (or one JSON object per system with ``--json``), then the ratios.
    ``capcli_overrides``: Hydra overrides of capcli's systems (a setting of capcli's, as a peer's tuned row is)."""
    systems = tuple(systems) if systems else SYSTEMS
    if capcli_overrides:
        from capcli.orchestration.config import compose

        compose([f"env={ENV}", *capcli_overrides])  # a bad override: one message here, before any child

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
                  f"{row.budget_s:>7.0f} {reach:>22} {row.best_return:>8.0f} {row.peak_rss_mb:>7.0f}", flush=True)

    how = (f"capcli's systems train up to {seconds:g} s or to the target; each peer {peer_budget:g}x its capcli "
           "partner's time to the target, or to the target" if peer_budget > 0 else
           f"{seconds:g} s of training per system")
    header = (f"HSN, {TEAM_SIZE} robots, training teams; {how} (evaluation excluded); 1 torch thread each, "
              f"{jobs} at a time; target greedy return {target:g}"
              + (f" ({TARGET_WHY})" if target == DEFAULT_TARGET else ""))
    if json_lines:
        print(json.dumps({"race": header, "target": target, "peer_budget": peer_budget, "jobs": jobs}), flush=True)
    else:
        print(header)
        print(f"{'system':<22} {'steps/s':>9} {'steps':>9} {'wall s':>7} {'budget':>7} {'to target (s / steps)':>22} "
              f"{'best':>8} {'RSS MB':>7}")
    rows = race(systems, seconds, max_steps, target, seed, eval_episodes, quick, on_row=show,
                peer_budget=peer_budget, jobs=jobs, capcli_overrides=capcli_overrides)
    rs = ratios(rows)
    if json_lines:
        for r in rs:
            print(json.dumps({"ratio": r}), flush=True)
        return rows
    for r in rs:
        if r["wall_to_target"] is not None:
            wall = f"{r['wall_to_target']:.1f}x faster to target"
        elif r["wall_to_target_at_least"] is not None:
            wall = f"peer not within {r['wall_to_target_at_least']:.0f}x (>= {r['wall_to_target_at_least']:.0f}x)"
        else:
            wall = "capcli did not reach the target"
        print(f"{r['capcli']} vs {r['peer']}: {_fmt(r['env_steps_per_s'], '.1f')}x env steps/s, {wall}, "
              f"{_fmt(r['env_steps_to_target'], '.2f')}x env steps to target (peer/capcli); at equal wall time "
              f"({_fmt(r['equal_wall_s'], '.1f')} s) capcli {_fmt(r['capcli_return_at_equal_wall'], '.0f')} vs peer "
              f"{_fmt(r['peer_return_at_equal_wall'], '.0f')}; at equal env steps ({r['equal_env_steps']:,}) capcli "
              f"{_fmt(r['capcli_return_at_equal_steps'], '.0f')} vs peer "
              f"{_fmt(r['peer_return_at_equal_steps'], '.0f')}")
    return rows
