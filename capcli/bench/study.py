"""``capcli bench study OVERRIDES``: the projected wall time of a sweep on this machine, before launching it.

Every job of the sweep is composed as ``capcli train -m`` would; jobs already done in the store cost nothing,
a job with a checkpoint only its remaining steps. Each kind of job (the same config but for seed, budget and
store) is measured once: ``bench train``'s row (the real ``ppo.train`` for a few updates, fastest of them)
gives its env steps/s. The jobs are then packed onto ``processes`` trainers, longest first, each trainer running
at that speed times ``min(1, cores / processes)``. Training only: evaluation and report are not projected.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from capcli.errors import UserError


@dataclass
class JobKind:
    """The jobs of a sweep that share one measured speed."""

    env: str
    arch: str
    jobs: int
    todo: int
    steps_left: int
    env_steps_per_s: float
    core_s: float


def sweep_jobs(overrides: Sequence[str]) -> list:
    """Every job of the sweep as (its overrides, its ``TrainConfig``), expanded and keyed as ``capcli train``
    does (``orchestration.launch``'s parse and grid, ``sweep.swept_keys``)."""
    from capcli.orchestration import launch
    from capcli.orchestration.config import compose
    from capcli.orchestration.sweep import swept_keys

    task = [o for o in launch.parse(overrides) if not o.is_hydra_override()]
    keys = swept_keys(task)
    extra = [f"sweep_keys=[{','.join(keys)}]"] if keys else []
    return [(job, compose(job + extra)) for job in launch.grid(task)]


def steps_left(cfg) -> int:
    """The env steps this job still has to train: 0 when done in the store, else its budget less what its
    latest checkpoint holds."""
    from capcli.orchestration.sweep import run_dir_for

    run = run_dir_for(cfg)
    if run.status == "done":
        return 0
    try:
        done = int(run.read_run_json().get("steps", 0)) if run.latest_checkpoint.is_file() else 0
    except (UserError, ValueError, TypeError):
        done = 0
    return max(cfg.algo.total_steps - done, 0)


def _kind(cfg) -> str:
    """What decides a job's speed: its config less seed, budget, store and the sweep's bookkeeping."""
    config = asdict(cfg)
    for key in ("seed", "store", "experiment", "sweep_keys", "force", "extend"):
        config.pop(key, None)
    config["algo"].pop("total_steps", None)
    return json.dumps(config, sort_keys=True, default=str)


def pack(seconds: Sequence[float], processes: int) -> float:
    """Wall time of jobs of these durations on ``processes`` trainers, longest job first to the freest trainer."""
    loads = [0.0] * processes
    for s in sorted(seconds, reverse=True):
        loads[loads.index(min(loads))] += s
    return max(loads, default=0.0)


def project(overrides: Sequence[str], processes: int | None = None, updates: int = 3,
            measure=None) -> tuple[list[JobKind], float, int, int]:
    """(job kinds, projected wall seconds, processes, cores). ``measure(job_overrides, cfg) -> env steps/s``
    defaults to ``bench train``'s row for that job."""
    cores = os.cpu_count() or 1
    processes = cores if processes is None else processes
    if processes < 1 or updates < 1:
        raise UserError(f"--processes and --updates must be >= 1, got {processes} and {updates}")
    if measure is None:
        from capcli.bench.train import bench_one

        def measure(job: list[str], cfg) -> float:
            rest = [o for o in job if o.split("=")[0].lstrip("+~") not in ("seed", "algo.total_steps")]
            row = bench_one(cfg.env.name, cfg.arch.name, updates, rest, threads=cfg.torch_threads)
            return row.end_to_end_sps

    kinds: dict[str, JobKind] = {}
    durations = []
    speed = min(1.0, cores / processes)
    for job, cfg in sweep_jobs(overrides):
        key = _kind(cfg)
        left = steps_left(cfg)
        if key not in kinds:
            kinds[key] = JobKind(cfg.env.name, cfg.arch.name, 0, 0, 0, 0.0, 0.0)
        kind = kinds[key]
        kind.jobs += 1
        if left:
            if not kind.env_steps_per_s:
                kind.env_steps_per_s = measure(job, cfg)
            kind.todo += 1
            kind.steps_left += left
            kind.core_s += left / kind.env_steps_per_s
            durations.append(left / (kind.env_steps_per_s * speed))
    return list(kinds.values()), pack(durations, processes), processes, cores


def _hms(seconds: float) -> str:
    seconds = round(seconds)
    if seconds >= 3600:
        return f"{seconds // 3600}h {seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m {seconds % 60:02d}s"


def run_study_bench(overrides: Sequence[str], processes: int | None = None, updates: int = 3,
                    json_lines: bool = False) -> float:
    kinds, wall, processes, cores = project(overrides, processes, updates)
    if json_lines:
        for k in kinds:
            print(json.dumps(asdict(k)), flush=True)
        print(json.dumps({"projected_wall_s": round(wall, 1), "processes": processes, "cores": cores,
                          "core_s": round(sum(k.core_s for k in kinds), 1)}), flush=True)
        return wall
    print(f"{'env':4} {'arch':12} {'jobs':>5} {'to train':>8} {'steps left':>12} {'steps/s':>9} {'core time':>10}")
    for k in kinds:
        print(f"{k.env:4} {k.arch:12} {k.jobs:>5} {k.todo:>8} {k.steps_left:>12,} "
              f"{k.env_steps_per_s:>9,.0f} {_hms(k.core_s):>10}")
    total = sum(k.core_s for k in kinds)
    print(f"training: {_hms(total)} of one core; projected wall time {_hms(wall)} with {processes} trainer "
          f"process(es) on {cores} core(s) (each measured alone, then slowed by min(1, cores/processes); other "
          "load on the machine slows it further). Evaluation and report are not included.")
    return wall
