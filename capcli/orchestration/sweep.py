"""``capcli train``: the overrides become jobs, Hydra's launcher runs them, the outcomes become the sweep table.

The overrides are parsed once and every job composed once (``orchestration.launch``), before any job runs: a
bad override fails at once, with nothing trained. A grid's jobs are its combinations; a search's
(``hydra/sweeper=optuna``) are asked of Optuna batch by batch (``orchestration.search``). Each job is
``orchestration.run.train_job``, which trains one run into the store. Hydra's folders live under
``STORE/.hydra/`` so they stay out of the user's way.
"""

from __future__ import annotations

from collections.abc import Sequence

from hydra.core.override_parser.types import Override

from capcli import stopping
from capcli.errors import UserError
from capcli.orchestration.invocation import COMMAND_VARIABLE, JOBS_VARIABLE, encoded_command
from capcli.orchestration.launch import finish, hydra_dir_for, launch_jobs, open_folder, probe
from capcli.orchestration.output_keys import check_folder_lengths, check_output_keys
from capcli.orchestration.run import (  # noqa: F401 (re-exported: what tests and older code import from here)
    _IN_PROCESS_RESULTS,
    IDENTITY_KEYS,
    TrainInterrupted,
    _config_diff,
    done_outcome,
    run_dir_for,
    setting_of,
    train_job,
    train_run,
)

_NOT_SETTINGS = ("hydra", "store", "force", "extend", "sweep_keys")
"""Overrides that never make a setting: Hydra's own, where the store is, and the CLI's flags."""


def swept_keys(overrides: Sequence[str] | Sequence[Override]) -> list[str]:
    """The keys that ``overrides`` sweep over (comma lists, ``range()``, ``choice()``...), other than those that
    already name a run (``IDENTITY_KEYS``) and the store's and Hydra's own."""
    from capcli.orchestration.launch import parse

    parsed = [o for o in overrides if isinstance(o, Override)] or parse([str(o) for o in overrides])
    keys = []
    for override in parsed:
        key = override.key_or_group
        if (override.is_sweep_override() and key not in IDENTITY_KEYS
                and key.split(".")[0].split("/")[0] not in _NOT_SETTINGS):
            keys.append(key)
    return sorted(set(keys))


def train_command(overrides: Sequence[str], multirun: bool, force: bool, cfg_only: str | None = None,
                  extend: bool = False, objective: str | None = None, command: str = "") -> int:
    """What ``capcli train`` does; returns the exit code. ``objective``: what a search (``hydra/sweeper=optuna``)
    optimises (``orchestration.search``); ``command``: the command line, recorded in each run's run.json."""
    from capcli.orchestration import launch

    overrides = list(overrides)
    if force and extend:
        raise UserError("--force retrains from scratch and --extend continues from the last checkpoint; "
                        "give one of them")
    if cfg_only is not None and cfg_only not in ("job", "hydra", "all"):
        raise UserError(f"--cfg must be job, hydra or all, got {cfg_only!r}")
    from capcli.orchestration.config import register_plugin_options

    register_plugin_options(overrides)  # a bad plugin is one line here; Hydra then finds a plugin's options
    parsed = launch.parse(overrides)
    if cfg_only:
        with launch.session(overrides, train_job, compose_master=False) as hydra:
            # the job's own config resolves alone (e.g. experiment=paper's per-env budget); Hydra's
            # node refers to keys outside itself, so it is shown as written
            hydra.show(overrides, cfg_only)
        return 0
    from capcli.launchers.checks import check_launcher
    from capcli.orchestration import search

    search.check_requested(parsed, objective)  # the extra missing, --objective without a search: one message
    check_launcher(overrides)  # Slurm or Ray asked for but not installed or not reachable: one message
    task = [o for o in parsed if not o.is_hydra_override()]
    flags = (["force=true"] if force else []) + (["extend=true"] if extend else [])
    with launch.session(overrides, train_job) as hydra:
        check_output_keys(parsed, hydra.master)
        hydra_dir = hydra_dir_for(str(hydra.master.store.root))
        hydra.place(hydra_dir)
        if command:
            hydra.set_job_env(COMMAND_VARIABLE, encoded_command(command))
        if search.is_search(hydra):
            return search.search_command(hydra, task, flags, objective, hydra_dir)
        if keys := swept_keys(task):  # each setting of these trains into its own folder
            flags.append(f"sweep_keys=[{','.join(keys)}]")
        jobs = [job + flags for job in launch.grid(task)]
        composed = [hydra.compose(job) for job in jobs]  # every job composed (and checked) before any runs
        for cfg in composed:
            check_folder_lengths(cfg)
        multirun = multirun or any(o.is_sweep_override() for o in task)
        done = [done_outcome(cfg) for cfg in composed]
        to_run = [(job, cfg) for job, cfg, outcome in zip(jobs, composed, done) if outcome is None]
        skipped = [outcome for outcome in done if outcome is not None]
        probe([cfg for _, cfg in to_run])
        open_folder(hydra_dir)
        _IN_PROCESS_RESULTS.clear()
        for outcome in skipped:  # the line the job itself would have printed
            print(f"[train] {outcome['run']}: skipped (already done)")
        code = 0
        if to_run:
            # SIGTERM from here on: the jobs stop at their next update boundary with a checkpoint (the stop
            # file reaches those in other processes), and this process waits for them instead of dying under
            # them.
            hydra.set_job_env(JOBS_VARIABLE, str(len(to_run)))
            with stopping.deferred(write=hydra_dir / stopping.STOP_FILE):
                code = launch_jobs(hydra, [job for job, _ in to_run], multirun=multirun)
    return finish(hydra_dir, len(jobs), code, known=skipped)
