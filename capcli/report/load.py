"""From the store to DataFrames: episode rows from the MCAP files, training curves from the logs.

Files are read one at a time, so a corrupt or truncated file drops only itself (named in a
warning); missing runs and splits are listed, never fatal.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from capcli.errors import UserError
from capcli.report.setup import eval_settings, run_setups
from capcli.report.spec import ARCH_ORDER, ENVS, SPLITS, applies, arch_sort_key
from capcli.store.episodes import concat_episode_tables, read_episode_table, read_metadata
from capcli.store.runs import RETURN_KEY, STEP_KEY, CorruptRunError, RunDir, episode_key, find_runs

log = logging.getLogger("capcli.report")



@dataclass
class StoreData:
    store: Path
    experiment: str
    runs: list[RunDir]
    episodes: pd.DataFrame
    curves: pd.DataFrame                                   # env, arch, seed, step, return[, quota_met, steps_to_quota]
    setups: pd.DataFrame = field(default_factory=pd.DataFrame)  # one row per run: its setup (report.setup)
    evals: pd.DataFrame = field(default_factory=pd.DataFrame)   # one row per episode file: its eval settings
    files: list[Path] = field(default_factory=list)        # episode files read
    warnings: list[str] = field(default_factory=list)      # unreadable files and logs
    missing: list[str] = field(default_factory=list)       # runs / splits that do not exist
    notes: list[str] = field(default_factory=list)         # everything else worth telling


def resolve_experiment(store: Path, experiment: str | None) -> str:
    """The experiment to report: the one asked for, the only one, or 'default' among several."""
    if not store.exists():
        raise UserError(f"no store at {store}; train and evaluate first, or pass --store PATH")
    if not store.is_dir():
        raise UserError(f"--store {store} is a file, not a store folder")
    names = sorted({run.experiment for run in find_runs(store)})
    if experiment is not None:
        if experiment not in names:
            have = ", ".join(names) or "none"
            raise UserError(f"no experiment {experiment!r} in {store} (experiments there: {have})")
        return experiment
    if len(names) == 1:
        return names[0]
    if not names:
        raise UserError(f"no runs in {store}; run `capcli train` and `capcli evaluate` first")
    if "default" in names:
        return "default"
    raise UserError(f"{store} holds several experiments ({', '.join(names)}); pick one with --experiment NAME")


def load_store(store: Path, experiment: str) -> StoreData:
    runs = find_runs(store, experiment=experiment)
    data = StoreData(store, experiment, runs, pd.DataFrame(), pd.DataFrame())
    data.missing += _missing_runs(runs)
    data.episodes = _read_episode_files(runs, data)
    data.curves = _read_curves(runs, data)
    data.setups = _read_setups(runs, data)
    by_status: dict[str, list[str]] = {}
    for run in runs:
        by_status.setdefault(run.status, []).append(f"{run.env}/{run.arch}/seed_{run.seed}")
    for status, names in sorted(by_status.items()):
        if status != "done":
            shown = ", ".join(names[:12]) + (f" and {len(names) - 12} more" if len(names) > 12 else "")
            data.notes.append(f"{len(names)} run(s) with status {status!r} (results may be partial): {shown}")
    return data


def _missing_runs(runs: list[RunDir]) -> list[str]:
    """Runs absent from the env x arch x seed grid spanned by the runs that exist."""
    have = {(r.env, r.arch, r.seed) for r in runs}
    archs = sorted({r.arch for r in runs} | set(ARCH_ORDER), key=arch_sort_key)
    seeds = sorted({r.seed for r in runs})
    envs = {r.env for r in runs}
    out = [f"no runs of {env} at all" for env in ENVS if env not in envs]
    for env in sorted(envs):
        for arch in archs:
            absent = [s for s in seeds if (env, arch, s) not in have]
            if len(absent) == len(seeds):
                out.append(f"no runs of {env}/{arch}")
            elif absent:
                out.append(f"missing runs {env}/{arch} seed " + ", ".join(map(str, absent)))
    return out


def _read_episode_files(runs: list[RunDir], data: StoreData) -> pd.DataFrame:
    jobs = []
    for run in runs:
        absent = []
        for split in SPLITS:
            if run.eval_path(split).exists():
                jobs.append((run, split))
            elif applies(run.env, split, run.arch):
                absent.append(split)
        if absent:
            data.missing.append(f"{run.name}: no evaluation of split " + ", ".join(absent))
    tables, evals = [], []
    for (run, split), (kind, result) in zip(jobs, _map(_read_one, jobs)):
        path = run.eval_path(split)
        if kind == "error":  # an unreadable file drops itself, never the report
            message = f"skipped unreadable episode file {path}: {result}"
            log.warning(message)
            data.warnings.append(message)
        else:
            result, settings = result
            if result.num_rows == 0:
                data.notes.append(f"{path} holds no episodes")
                continue
            tables.append(result)
            data.files.append(path)
            evals.append({"env": run.env, "arch": run.arch, "seed": run.seed, "split": split, "file": str(path),
                          **settings})
    data.evals = pd.DataFrame(evals)
    if not tables:
        return pd.DataFrame(columns=["experiment", "env", "arch", "seed", "split", "team_size", "file"])
    # Per-step series and team columns stay Arrow lists: parquet and the step figures read them
    # without touching Python objects.
    table = concat_episode_tables(tables)
    return table.to_pandas(types_mapper=lambda t: pd.ArrowDtype(t) if pa.types.is_list(t) else None)


def _map(fn, jobs: list) -> list:
    """Spread files over the cores for a large store (Arrow tables pickle cheaply back)."""
    workers = min(len(jobs) // 8, os.cpu_count() or 1, 4)
    if workers < 2:
        return [fn(job) for job in jobs]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(fn, jobs, chunksize=4))


def _read_one(job: tuple[RunDir, str]) -> tuple[str, object]:
    """One file -> ("ok", Arrow table) or ("error", message); runs in a worker process."""
    run, split = job
    path = run.eval_path(split)
    try:
        table = read_episode_table(path)
        settings = eval_settings(read_metadata(path))
        return "ok", (_with_identity(table, run, split) if table.num_rows else table, settings)
    except Exception as err:  # any failure of one file is that file's, named
        return "error", f"{type(err).__name__}: {err}"


def _with_identity(table: pa.Table, run: RunDir, split: str) -> pa.Table:
    """Fill identity values the file's metadata lacks from the run folder (the layout is truth)."""
    fallback = {"experiment": run.experiment, "env": run.env, "arch": run.arch, "seed": run.seed, "split": split}
    for key, value in fallback.items():
        column = table[key]
        table = table.set_column(
            table.column_names.index(key), key, pc.fill_null(column, pa.scalar(value, column.type))
        )
    sizes = table["team_size"]  # a file without team sizes cannot be reported: KeyError names it
    if sizes.null_count:
        raise ValueError(f"{sizes.null_count} episode(s) without a team_size")
    return table.set_column(table.column_names.index("team_size"), "team_size", sizes.cast(pa.int64()))


CURVE_METRICS = ("quota_met", "steps_to_quota")
"""Per-episode statistics drawn beside the return where a training log has them (HMT)."""


def _read_curves(runs: list[RunDir], data: StoreData) -> pd.DataFrame:
    """One row per logged update: env, arch, seed, step, return, and ``CURVE_METRICS`` (NaN where
    a log lacks them: logs written before quota met was counted per episode have no steps_to_quota,
    and their quota_met, a per-step mean, is left out)."""
    columns = {STEP_KEY: "step", RETURN_KEY: "return", **{episode_key(m): m for m in CURVE_METRICS}}
    frames = []
    for run in runs:
        path = run.progress_csv
        if not path.exists():
            data.notes.append(f"{run.name}: no training log (train/progress.csv)")
            continue
        try:
            curve = pd.read_csv(path, usecols=lambda c: c in columns)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as err:
            message = f"skipped unreadable training log {path}: {err}"
            log.warning(message)
            data.warnings.append(message)
            continue
        if STEP_KEY not in curve.columns or RETURN_KEY not in curve.columns:
            data.notes.append(f"{path} has no {STEP_KEY!r} / {RETURN_KEY!r} columns: no training curve")
            continue
        curve = curve.rename(columns=columns).apply(pd.to_numeric, errors="coerce")
        curve = curve.dropna(subset=["step", "return"])
        if curve.empty:
            data.notes.append(f"{path} has no logged returns yet")
            continue
        if "steps_to_quota" not in curve.columns:
            curve = curve.drop(columns=["quota_met"], errors="ignore")
        frame = curve.assign(env=run.env, arch=run.arch, seed=run.seed)
        frames.append(frame.reindex(columns=["env", "arch", "seed", "step", "return", *CURVE_METRICS]))
    if not frames:
        return pd.DataFrame(columns=["env", "arch", "seed", "step", "return", *CURVE_METRICS])
    return pd.concat(frames, ignore_index=True)


def _read_setups(runs: list[RunDir], data: StoreData) -> pd.DataFrame:
    """Each run's setup (``report.setup.run_setups``); runs whose config or run.json cannot be read are named."""
    configs, records = {}, {}
    for run in runs:
        try:
            configs[run.name] = run.config()
        except Exception as err:  # a missing or broken config.yaml drops this run's setup, named
            data.notes.append(f"{run.name}: its config cannot be read ({type(err).__name__}), so its setup is unknown")
            continue
        try:
            records[run.name] = run.read_run_json()
        except (CorruptRunError, OSError):
            records[run.name] = {}
    return run_setups(runs, configs, records)
