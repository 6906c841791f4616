"""``capcli bench ...``: the benchmark commands (throughput, time to a target, a sweep's projection, the race)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from capcli.cli_parts import _csv_ints, device_option, user_errors

bench_app = typer.Typer(help="Benchmarks (throughput, time to a trained team, a study's wall time, the race).",
                        no_args_is_help=True)


@bench_app.command("env")
@user_errors
def bench_env(
    json_lines: bool = typer.Option(False, "--json", help="One JSON object per line."),
    seconds: Optional[float] = typer.Option(None, help="Approximate time per measurement (default 1, --quick 2)."),
    batch_sizes: Optional[str] = typer.Option(
        None, "--batch-sizes", help="Batch sizes, e.g. 1,64 (default 1,64,1024,8192; --quick 1,1024)."
    ),
    quick: bool = typer.Option(False, "--quick",
                               help="A reading in about 10 s: one thread, batch sizes 1 and 1024."),
    vs_vmas: bool = typer.Option(False, "--vs-vmas", help="HSN and HMT against VMAS navigation (4 agents) at "
                                 "each batch size, 1 thread, with the ratios (extra capcli\\[vmas])."),
    device: str = device_option(help="Where it runs (auto: CUDA where there is one)."),
) -> None:
    """Env steps per second with random actions, per env and batch size (says up front how long it runs)."""
    from capcli.bench.env import BATCH_SIZES, QUICK, run_env_bench

    sizes = _csv_ints(batch_sizes, "--batch-sizes")
    default_sizes, default_seconds = (QUICK["batch_sizes"], QUICK["seconds"]) if quick else (BATCH_SIZES, 1.0)
    if vs_vmas:
        from capcli.bench.vmas import run_vmas_bench

        run_vmas_bench(json_lines=json_lines, seconds=default_seconds if seconds is None else seconds,
                       batch_sizes=tuple(sizes) if sizes else default_sizes)
        return
    run_env_bench(json_lines=json_lines, seconds=default_seconds if seconds is None else seconds,
                  batch_sizes=tuple(sizes) if sizes else default_sizes, quick=quick, device=device)


@bench_app.command("train")
@user_errors
def bench_train(
    json_lines: bool = typer.Option(False, "--json", help="One JSON object per line."),
    updates: int = typer.Option(3, help="PPO updates measured per architecture."),
    overrides: Optional[list[str]] = typer.Argument(
        None, help="Hydra overrides of the benchmarked config, e.g. algo.num_envs=256; env=, arch= and "
        "torch_threads= (comma lists too) choose the rows. Without env=: both envs, or the experiment's own."
    ),
    config_dir: Optional[Path] = typer.Option(
        None, "--config-dir", help="Your own config folder, as for `capcli train`: its options and the plugins its "
        "plugins.yaml names (arch=, env=)."),
) -> None:
    """Training throughput per env and architecture: end to end, rollout, update, compute bound."""
    from capcli.bench.train import run_train_bench

    overrides = list(overrides or [])
    if config_dir is not None:
        from capcli.orchestration.config import user_config_override

        overrides.append(user_config_override(config_dir))
    run_train_bench(json_lines=json_lines, updates=updates, overrides=overrides)


@bench_app.command("study")
@user_errors
def bench_study(
    overrides: list[str] = typer.Argument(..., help="The sweep, as for `capcli train -m`, e.g. "
                                          "experiment=converged_hmt arch=ca_mlp,ca_gnn seed=0,1,2"),
    processes: Optional[int] = typer.Option(None, "--processes", help="Trainer processes at a time (default: "
                                            "one per core)."),
    updates: int = typer.Option(3, help="PPO updates measured per kind of job."),
    json_lines: bool = typer.Option(False, "--json", help="One JSON object per kind of job, then the total."),
    alone: bool = typer.Option(False, "--alone", help="Skip the side-by-side measurement: each trainer at its "
                               "speed alone times min(1, cores/processes) (optimistic on small VMs)."),
) -> None:
    """The projected training wall time of a sweep on this machine, from a short measurement of each kind of job
    alone and of the busiest kind in one copy per trainer side by side."""
    from capcli.bench.study import run_study_bench

    run_study_bench([o for o in overrides if o != "-m"], processes=processes, updates=updates, json_lines=json_lines,
                    alone=alone)


@bench_app.command("to-target")
@user_errors
def bench_to_target(
    target: float = typer.Option(..., help="The score to reach, e.g. -70 (HSN return) or 0.6 (HMT quota_met)."),
    metric: str = typer.Option("return", help="Training log episode metric: return, length, or an env's own."),
    store: Path = typer.Option(Path("runs"), "--store", help="Root of the result store."),
    experiment: Optional[list[str]] = typer.Option(None, "--experiment", help="Only these experiments "
                                                   "(repeatable; default every one)."),
    env: Optional[str] = typer.Option(None, help="Only this env."),
    arch: Optional[str] = typer.Option(None, help="Only this architecture."),
    window: int = typer.Option(10, help="Updates the metric is averaged over before it is compared."),
    json_lines: bool = typer.Option(False, "--json", help="One JSON object per run."),
) -> None:
    """Env steps and training wall time each run of a store took to reach a training score (choose settings by)."""
    from capcli.bench.target import to_target_command

    to_target_command(store, metric, target, experiment or [], env, arch, window, json_lines)


@bench_app.command("peers")
@user_errors
def bench_peers(
    json_lines: bool = typer.Option(False, "--json", help="One JSON object per system, then one per ratio."),
    seconds: float = typer.Option(120.0, help="capcli's training wall time per system, at most (setup and "
                                  "evaluation excluded); with --peer-budget 0, every system's."),
    max_steps: int = typer.Option(10**9, "--max-steps", help="At most this many env steps per system."),
    target: Optional[float] = typer.Option(None, help="Greedy training-teams return to time (default -150)."),
    peer_budget: float = typer.Option(20.0, "--peer-budget", help="Each peer's wall time: this many times its "
                                      "capcli partner's time to the target (0: --seconds for all, no stop)."),
    jobs: int = typer.Option(1, "--jobs", help="Systems trained at a time (one per core)."),
    systems: Optional[str] = typer.Option(
        None, "--systems", help="Comma-separated subset (default all): capcli-ca_cc_gnn, capcli-ca_mlp, "
        "benchmarl-mappo-mlp, benchmarl-mappo-gnn, sb3-ppo, sb3-ppo-tuned."
    ),
    seed: int = typer.Option(0, help="Seed of every system."),
    quick: bool = typer.Option(False, "--quick", help="Tiny peer batches (for tests)."),
    overrides: Optional[list[str]] = typer.Argument(
        None, help="Hydra overrides of capcli's systems only, e.g. algo.learning_rate=0.001 (hour_hsn's setting)"),
) -> None:
    """Race capcli's PPO against BenchMARL MAPPO and SB3 PPO to a return on HSN; skips a peer whose extra is missing."""
    from capcli.bench.peers import DEFAULT_TARGET, run_peers_bench

    run_peers_bench(
        json_lines=json_lines, seconds=seconds, max_steps=max_steps,
        target=DEFAULT_TARGET if target is None else target, peer_budget=peer_budget, jobs=jobs,
        systems=[s.strip() for s in systems.split(",") if s.strip()] if systems else None, seed=seed, quick=quick,
        capcli_overrides=overrides or [],
    )
