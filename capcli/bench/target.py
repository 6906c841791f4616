"""``capcli bench to-target``: how long each run of a store took to reach a training score (issue 21 §2).

Throughput is not what a user waits for; a trained team is. This reads every run's training log and reports the
env steps and the training wall time (the log's rollout plus update seconds, summed over every session of the
run) at which the episode metric, smoothed over ``window`` updates, first reached ``target``. Runs of several
settings (experiments, or a sweep's setting folders) side by side is how capcli's PPO defaults are chosen: by
wall time to a converged score, not by env steps per second (docs/performance.md).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from capcli.errors import UserError


@dataclass
class TimeToTarget:
    """One run's way to ``target``: ``steps``/``wall_s`` are None when it never got there."""

    run: str
    env: str
    arch: str
    seed: int
    target: float
    steps: int | None
    wall_s: float | None
    best: float
    trained_steps: int
    trained_wall_s: float
    env_steps_per_s: float
    grad_steps_per_100_env_steps: float


def grad_steps_per_100(algo: dict) -> float:
    """Optimizer steps per 100 env steps of a PPO config: epochs x minibatches per rollout of envs x steps."""
    return 100.0 * algo["update_epochs"] * algo["num_minibatches"] / (algo["num_envs"] * algo["num_steps"])


def time_to_target(run_path: Path, metric: str, target: float, window: int, higher: bool) -> TimeToTarget | None:
    """``run_path``'s way to ``target`` (None when it has no training log or no such metric yet)."""
    from capcli.store.runs import RunDir, episode_key
    from capcli.store.training_log import read_training_log

    run = RunDir(run_path)
    column = episode_key(metric)
    try:
        log = read_training_log(run.progress_csv)[0]
        config = run.config()
    except (OSError, ValueError, UserError):
        return None
    needed = {column, "time/total_timesteps", "time/rollout_s", "time/update_s"}
    if not needed <= set(log.columns) or log[column].dropna().empty:
        return None
    # A resumed run's log holds each session's rows; rows are in step order, one per update.
    log = log.sort_values("time/total_timesteps", kind="stable")
    smoothed = log[column].rolling(window, min_periods=min(window, 3)).mean()
    wall = (log["time/rollout_s"] + log["time/update_s"]).cumsum()
    reached = smoothed >= target if higher else smoothed <= target
    first = reached.idxmax() if bool(reached.any()) else None
    steps = log["time/total_timesteps"]
    best = smoothed.max() if higher else smoothed.min()
    return TimeToTarget(
        run.name, run.env, run.arch, run.seed, target,
        None if first is None else int(steps[first]), None if first is None else float(wall[first]),
        float(best) if math.isfinite(best) else math.nan, int(steps.iloc[-1]), float(wall.iloc[-1]),
        float(steps.iloc[-1] / wall.iloc[-1]) if wall.iloc[-1] > 0 else math.nan,
        grad_steps_per_100(config["algo"]))


def to_target_command(store: Path, metric: str, target: float, experiments: Sequence[str] = (), env: str | None = None,
                      arch: str | None = None, window: int = 10, json_lines: bool = False) -> list[TimeToTarget]:
    """Print (a table, or JSON lines) and return every matching run's way to ``target``."""
    from capcli.report.spec import train_metric_higher_is_better
    from capcli.store.runs import find_runs

    if window < 1:
        raise UserError(f"--window must be at least 1 update, got {window}")
    if not store.is_dir():
        raise UserError(f"--store {store} is not a folder; point it at a result store (capcli train's store.root)")
    higher = train_metric_higher_is_better(metric)
    wanted: list[str | None] = list(experiments) or [None]
    runs = [r for exp in wanted for r in find_runs(store, exp, env, arch)]
    rows = [row for r in runs if (row := time_to_target(r.path, metric, target, window, higher)) is not None]
    if not rows:
        where = f" of experiment {', '.join(experiments)}" if experiments else ""
        raise UserError(f"no run{where} in {store} has a training log with the episode metric {metric!r}; "
                        "check --experiment, --env, --arch and --metric (return, length, or one of the env's own)")
    rows.sort(key=lambda r: (r.env, r.arch, math.inf if r.wall_s is None else r.wall_s))
    if json_lines:
        for row in rows:
            print(json.dumps(asdict(row)))
        return rows
    from capcli.console import print_table

    sense = ">=" if higher else "<="
    print_table(
        f"time to {metric} {sense} {target:g} (mean over {window} updates), training wall time",
        ("run", "steps to it", "wall s to it", "best", "trained steps", "env steps/s", "grad steps/100"),
        [(r.run, "not reached" if r.steps is None else f"{r.steps:,}",
          "-" if r.wall_s is None else f"{r.wall_s:.0f}", f"{r.best:.3g}", f"{r.trained_steps:,}",
          f"{r.env_steps_per_s:,.0f}", f"{r.grad_steps_per_100_env_steps:.2f}") for r in rows],
        min_width=120)
    print("wall s: the log's rollout + update seconds; grad steps/100: optimizer steps per 100 env steps")
    return rows
