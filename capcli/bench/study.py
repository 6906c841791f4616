"""``capcli bench study OVERRIDES``: the projected wall time of a sweep on this machine, before launching it.

Every job of the sweep is composed as ``capcli train -m`` would; jobs already done in the store cost nothing,
a job with a checkpoint only its remaining steps. Each kind of job (the same config but for seed, budget and
store) is measured once: ``bench train``'s row (the real ``ppo.train`` for a few updates, fastest of them)
gives its env steps/s. The jobs are then packed onto ``processes`` trainers, longest first, each trainer running
at that speed times the side-by-side factor: the kind with the most core time is measured again in
``processes`` spawned copies started together, and the mean of their speeds over its speed in one such copy
alone is the factor (capped at 1): about 0.85 on one 2-core VM, where ``min(1, cores / processes)``
(``--alone``, the old model) assumed 1. What no short measurement sees is the host's speed changing over a
long study (docs/performance.md). Training only: evaluation and report are not projected.
"""

from __future__ import annotations

import json
import os
import queue
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from multiprocessing import get_context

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


TOGETHER_UPDATES = 6
"""Updates timed in each side-by-side copy, at least: with 2, one noisy update decided the factor (1.17 once)."""
Measure = Callable[[list[str], object], float]
"""(a job's overrides, its config) -> env steps/s of one trainer alone."""
MeasureTogether = Callable[[list[str], object, int], list[float]]
"""(a job's overrides, its config, copies) -> each copy's env steps/s, all started together."""


def _bench_args(job: list[str], cfg) -> tuple[str, str, list[str], int]:
    rest = [o for o in job if o.split("=")[0].lstrip("+~") not in ("seed", "algo.total_steps")]
    return cfg.env.name, cfg.arch.name, rest, cfg.torch_threads


def _together_worker(barrier, results, args: tuple[str, str, list[str], int], updates: int) -> None:
    """One copy: import and compose first, then wait for the others, so that the measured updates overlap."""
    from capcli.bench.train import bench_one

    env, arch, rest, threads = args
    bench_one(env, arch, 1, rest, threads=threads)  # warm: torch's first ops and Hydra's compose, untimed
    barrier.wait(timeout=600)
    results.put(bench_one(env, arch, updates, rest, threads=threads).end_to_end_sps)


def measure_together(job: list[str], cfg, copies: int, updates: int) -> list[float]:
    """``bench train``'s speed of one job in ``copies`` spawned processes at once (a forked torch can hang)."""
    ctx = get_context("spawn")
    barrier, results = ctx.Barrier(copies), ctx.Queue()
    workers = [ctx.Process(target=_together_worker, args=(barrier, results, _bench_args(job, cfg), updates),
                           daemon=True) for _ in range(copies)]
    speeds: list[float] = []
    try:
        for w in workers:
            w.start()
        while len(speeds) < copies:
            try:
                speeds.append(results.get(timeout=1.0))
            except queue.Empty:
                if any(w.exitcode not in (None, 0) for w in workers):
                    raise RuntimeError("bench study: a side-by-side measurement process failed") from None
    finally:
        for w in workers:
            if w.is_alive():
                w.terminate()
            w.join()
    return speeds


def project(overrides: Sequence[str], processes: int | None = None, updates: int = 3,
            measure: Measure | None = None, together: MeasureTogether | None = None, alone: bool = False
            ) -> tuple[list[JobKind], float, int, int, float]:
    """(job kinds, projected wall seconds, processes, cores, side-by-side factor). ``measure`` defaults to
    ``bench train``'s row for the job, ``together`` to ``measure_together``; ``alone`` skips it and uses
    ``min(1, cores / processes)``."""
    cores = os.cpu_count() or 1
    processes = cores if processes is None else processes
    if processes < 1 or updates < 1:
        raise UserError(f"--processes and --updates must be >= 1, got {processes} and {updates}")
    if measure is None:
        from capcli.bench.train import bench_one  # torch: only when something is measured here

        def measure(job: list[str], cfg) -> float:
            env, arch, rest, threads = _bench_args(job, cfg)
            return bench_one(env, arch, updates, rest, threads=threads).end_to_end_sps
    if together is None:
        def together(job: list[str], cfg, copies: int) -> list[float]:
            return measure_together(job, cfg, copies, max(updates, TOGETHER_UPDATES))

    kinds: dict[str, JobKind] = {}
    first_job: dict[str, tuple[list[str], object]] = {}
    alone_s: list[float] = []
    for job, cfg in sweep_jobs(overrides):
        key = _kind(cfg)
        left = steps_left(cfg)
        if key not in kinds:
            kinds[key] = JobKind(cfg.env.name, cfg.arch.name, 0, 0, 0, 0.0, 0.0)
            first_job[key] = (job, cfg)
        kind = kinds[key]
        kind.jobs += 1
        if left:
            if not kind.env_steps_per_s:
                kind.env_steps_per_s = measure(job, cfg)
            kind.todo += 1
            kind.steps_left += left
            kind.core_s += left / kind.env_steps_per_s
            alone_s.append(left / kind.env_steps_per_s)
    speed = min(1.0, cores / processes)
    busiest = max(kinds, key=lambda k: kinds[k].core_s, default=None)
    if not alone and processes > 1 and busiest is not None and kinds[busiest].core_s > 0:
        # its speed alone measured again the same way (spawned, warmed up): the first updates of a fresh
        # process run slower, so the row above is no denominator for the copies' speed
        alone_sps = together(*first_job[busiest], 1)[0]
        speeds = together(*first_job[busiest], processes)
        speed = min(1.0, sum(speeds) / len(speeds) / alone_sps)
    return list(kinds.values()), pack([s / speed for s in alone_s], processes), processes, cores, speed


def _hms(seconds: float) -> str:
    seconds = round(seconds)
    if seconds >= 3600:
        return f"{seconds // 3600}h {seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m {seconds % 60:02d}s"


def run_study_bench(overrides: Sequence[str], processes: int | None = None, updates: int = 3,
                    json_lines: bool = False, alone: bool = False) -> float:
    kinds, wall, processes, cores, speed = project(overrides, processes, updates, alone=alone)
    if json_lines:
        for k in kinds:
            print(json.dumps(asdict(k)), flush=True)
        print(json.dumps({"projected_wall_s": round(wall, 1), "processes": processes, "cores": cores,
                          "core_s": round(sum(k.core_s for k in kinds), 1), "side_by_side": round(speed, 3)}),
              flush=True)
        return wall
    print(f"{'env':4} {'arch':12} {'jobs':>5} {'to train':>8} {'steps left':>12} {'steps/s':>9} {'core time':>10}")
    for k in kinds:
        print(f"{k.env:4} {k.arch:12} {k.jobs:>5} {k.todo:>8} {k.steps_left:>12,} "
              f"{k.env_steps_per_s:>9,.0f} {_hms(k.core_s):>10}")
    total = sum(k.core_s for k in kinds)
    print(f"training: {_hms(total)} of one core; projected wall time {_hms(wall)} with {processes} trainer "
          f"process(es) on {cores} core(s), each at {speed:.2f}x of its speed alone ("
          + ("min(1, cores/processes), --alone" if alone or processes == 1 else
             f"measured: {processes} copies of the busiest kind side by side") +
          "; other load on the machine slows it further). Evaluation and report are not included.")
    return wall
