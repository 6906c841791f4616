"""From the store to DataFrames: episode rows from the MCAP files, training curves from the logs.

Files are read one at a time, so a corrupt or truncated file drops only itself (named in a
warning); missing runs and splits are listed, never fatal.

What the report cannot vouch for is refused by ``vouch.refuse_unvouched`` before anything is written,
one message naming the runs (their folders in the store) and the fix: a run without a readable
config.yaml, a store without any config, a run that is not ``done`` (unless
``--allow-unfinished``) and an episode file that was repaired or holds fewer episodes than it
should (unless ``--allow-partial``). What a flag lets in is listed at the top of REPORT.md, and so
are runs trained at different revisions.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from capcli.errors import UserError
from capcli.report.setup import (
    SETUP_GROUPS,
    eval_settings,
    expected_episodes,
    run_setups,
)
from capcli.report.spec import ARCH_ORDER, ENVS, SPLITS, applies, arch_sort_key
from capcli.store.episodes import concat_episode_tables, read_episode_table, read_metadata
from capcli.store.identity import episode_file_problem
from capcli.store.runs import (
    RETURN_KEY,
    STEP_KEY,
    CorruptRunError,
    RunDir,
    episode_key,
    find_runs,
    parse_eval_name,
)
from capcli.store.training_log import read_training_log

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
    status: dict[str, str] = field(default_factory=dict)   # run name -> its status (RunDir.status)
    records: dict[str, dict] = field(default_factory=dict)  # run name -> run.json ({} if unreadable)
    bad_configs: dict[str, str] = field(default_factory=dict)  # run name -> why its config.yaml is unusable
    caveats: list[str] = field(default_factory=list)       # what REPORT.md says at a glance (refuse_unvouched)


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


def load_store(store: Path, experiment: str, variants: bool = False) -> StoreData:
    """The experiment's runs, episodes, curves and setups. ``variants``: also the episode files evaluated at
    other env settings (``eval/<split>@comm_radius=R.mcap``), as splits of their own; else they are noted."""
    runs = find_runs(store, experiment=experiment)
    data = StoreData(store, experiment, runs, pd.DataFrame(), pd.DataFrame())
    runs = data.runs = [run for run in runs if not _not_its_folder(run, data)]
    data.missing += _missing_runs(runs)
    data.episodes = _read_episode_files(runs, data, variants)
    data.curves = _read_curves(runs, data)
    data.setups = _read_setups(runs, data)
    data.status = {run.name: run.status for run in runs}
    return data


def _not_its_folder(run: RunDir, data: StoreData) -> bool:
    """True (and a warning naming it) when a run's config.yaml names another run than its folder: a copied
    folder (``cp -a seed_0 seed_7``) would count its source twice, in the curves, the setup and the seeds."""
    try:
        config = run.config()
    except Exception:  # a config.yaml that cannot be read is refused by name later (``read_config``)
        return False
    said = {"experiment": (config.get("experiment") or {}).get("name"), "env": (config.get("env") or {}).get("name"),
            "arch": (config.get("arch") or {}).get("name"), "seed": config.get("seed")}
    folder = {"experiment": run.experiment, "env": run.env, "arch": run.arch, "seed": run.seed}
    differs = [k for k in folder if said[k] is not None and str(said[k]) != str(folder[k])]
    if not differs:
        return False
    message = (f"skipped run folder {run.path}: its config.yaml is run {said['experiment']}/{said['env']}/"
               f"{said['arch']}/seed_{said['seed']}, not this folder's (they differ in {', '.join(differs)}; a copied "
               "folder?), so it counts nowhere in this report; remove it, or retrain it there with `capcli train "
               "... --force`")
    log.warning(message)
    data.warnings.append(message)
    return True


def _missing_runs(runs: list[RunDir]) -> list[str]:
    """Runs absent from the env x arch x seed grid spanned by the runs that exist. The paper's envs and archs join
    the grid only where the store holds the paper's study (a paper arch on a paper env): a store of plugin runs
    misses nothing it never meant to have."""
    from capcli.report.paper_claims import PAPER_ARCHS, PAPER_ENVS

    have = {(r.env, r.arch, r.seed) for r in runs}
    study = {r.env for r in runs if r.env in PAPER_ENVS and r.arch in PAPER_ARCHS}
    archs = sorted({r.arch for r in runs}, key=arch_sort_key)
    seeds = sorted({r.seed for r in runs})
    envs = {r.env for r in runs}
    out = [f"no runs of {env} at all" for env in ENVS if env not in envs] if study else []
    for env in sorted(envs):
        grid = archs if env not in study else sorted(set(archs) | set(ARCH_ORDER), key=arch_sort_key)
        for arch in grid:
            absent = [s for s in seeds if (env, arch, s) not in have]
            if len(absent) == len(seeds):
                out.append(f"no runs of {env}/{arch}")
            elif absent:
                out.append(f"missing runs {env}/{arch} seed " + ", ".join(map(str, absent)))
    return out


def _read_episode_files(runs: list[RunDir], data: StoreData, variants: bool = False) -> pd.DataFrame:
    jobs, unread = [], 0
    for run in runs:
        absent = []
        for split in SPLITS:
            if run.eval_path(split).exists():
                jobs.append((run, split))
            elif applies(run.env, split, run.arch):
                absent.append(split)
            others = run.eval_variants(split)
            if variants:
                jobs += [(run, name) for name in others]
            unread += len(others)
        if absent:
            data.missing.append(f"{run.name}: no evaluation of split " + ", ".join(absent))
    if unread and not variants:
        data.notes.append(f"{unread} episode file(s) evaluated at another communication radius "
                          "(eval/<split>@comm_radius=R.mcap) are not in this report; `capcli report --compare "
                          "env.comm_radius` shows them beside their split")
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
    """One file -> ("ok", Arrow table) or ("error", what is wrong with it, one sentence that reads well after
    "skipped unreadable episode file <path>: "); runs in a worker process."""
    path = job[0].eval_path(job[1])
    try:
        return "ok", read_episode_file(*job)
    except UserError as err:  # capcli's own sentence, which names the file already
        text = str(err)
        return "error", text[len(f"{path}: "):] if text.startswith(f"{path}: ") else text
    except Exception as err:  # any other failure of one file is that file's, said in words, never raw
        return "error", (f"its content is not what capcli writes in an episode file (reading it raised "
                         f"{type(err).__name__}: {str(err)[:160]}); re-evaluate the run with `capcli evaluate --force`")


def read_episode_file(run: RunDir, split: str) -> tuple[pa.Table, dict]:
    """The episode file ``eval/<split>.mcap`` of ``run`` as the report reads it: (its rows, its settings and
    facts). Raises on whatever the report skips it for; ``capcli evaluate`` asks the same before keeping it."""
    path = run.eval_path(split)
    table = read_episode_table(path)
    metadata = read_metadata(path)
    settings = eval_settings(metadata)
    table = _with_identity(table, run, split) if table.num_rows else table
    if problem := _non_finite(table):
        raise UserError(f"{path}: {problem}, and a score that is not a number cannot be averaged: re-evaluate the "
                        "run with `capcli evaluate --force`")
    per_size = (pc.value_counts(table["team_size"]).to_pylist() if table.num_rows else [])
    facts = {"episodes": table.num_rows, "expected": expected_episodes(metadata),
             "repaired_from": metadata.get("repaired_from") or None,
             "identity_problem": episode_file_problem(run.path, metadata) or _variant_problem(split, metadata),
             "per_size": {int(v["values"]): int(v["counts"]) for v in per_size}}
    return table, {**settings, **facts}


def _non_finite(table: pa.Table) -> str | None:
    """Where the first NaN or infinite value of a metric is ("episode 3: return is nan"), or None. A NaN would
    drop out of a mean without a word, and an infinity break the statistics (issue 29 §9)."""
    for name in table.column_names:
        column = table[name].combine_chunks()
        rows = None
        if pa.types.is_list(column.type) or pa.types.is_large_list(column.type):
            rows, column = pc.list_parent_indices(column), pc.list_flatten(column)
        if not pa.types.is_floating(column.type) or len(column) == 0:
            continue
        bad = pc.fill_null(pc.invert(pc.is_finite(column)), False)
        if not pc.any(bad).as_py():
            continue
        at = int(pc.index(bad, True).as_py())
        row = int(rows[at].as_py()) if rows is not None else at
        episode = table["episode_index"][row].as_py() if "episode_index" in table.column_names else row
        return f"episode {episode}: {name} is {column[at].as_py()}"
    return None


def _variant_problem(name: str, metadata: dict) -> str | None:
    """Why an episode file's name and the env settings its metadata records disagree (a file renamed)."""
    parsed = parse_eval_name(name)
    recorded = metadata.get("eval_overrides") or {}
    if isinstance(recorded, str):  # MCAP metadata holds text: dicts are JSON there
        try:
            recorded = json.loads(recorded)
        except ValueError:
            recorded = {"unreadable": recorded}
    if parsed is None or parsed[1] != recorded or parsed[0] != metadata.get("split", parsed[0]):
        return (f"its name says {name!r}, but it was evaluated on split {metadata.get('split')!r} at "
                f"{recorded or 'the run’s own settings'}: rename it back or re-evaluate with `capcli evaluate --force`")
    return None


def _with_identity(table: pa.Table, run: RunDir, split: str) -> pa.Table:
    """The run folder's identity on every row: the layout is truth (a file whose metadata names another
    run is refused by ``refuse_unvouched``, never pooled under the name it carries)."""
    truth = {"experiment": run.experiment, "env": run.env, "arch": run.arch, "seed": run.seed, "split": split}
    for key, value in truth.items():
        column = table[key]
        table = table.set_column(table.column_names.index(key), key,
                                 pa.array([value] * table.num_rows, column.type))
    if "team_size" not in table.column_names:  # a file without team sizes cannot be reported
        raise UserError(f"{run.eval_path(split)}: its /episode summaries have no team_size, so its episodes cannot "
                        "be counted by team size; re-evaluate the run with `capcli evaluate --force`")
    sizes = table["team_size"]
    if sizes.null_count:
        raise UserError(f"{run.eval_path(split)}: {sizes.null_count} of its /episode summaries have no team_size; "
                        "re-evaluate the run with `capcli evaluate --force`")
    table = table.set_column(table.column_names.index("team_size"), "team_size", sizes.cast(pa.int64()))
    # the run folder (runs of one env, arch and seed differ in their sweep setting: report --compare)
    return table.append_column("run", pa.array([run.name] * table.num_rows, pa.string()))


def _log_problem(err: Exception) -> str:
    """What is wrong with a training log that cannot be read, in words (pandas' and Python's own texts are
    given in brackets, never alone)."""
    import pandas as pd

    if isinstance(err, pd.errors.EmptyDataError):
        return "it is empty (not even its header line); retrain the run with `capcli train --force`"
    if isinstance(err, UnicodeDecodeError):
        return (f"it is not UTF-8 text (byte {err.start} is {err.object[err.start:err.start + 1]!r}), so it is not "
                "the CSV table capcli writes; retrain the run with `capcli train --force`")
    if isinstance(err, OSError):
        return f"it cannot be read ({err.strerror or err})"
    detail = " ".join(str(err).split())[:160]
    return (f"it is not the CSV table capcli writes, one row per update under one header ({detail}); retrain the "
            "run with `capcli train --force`")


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
            curve, cut = read_training_log(path, usecols=lambda c: c in columns)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as err:
            message = f"skipped unreadable training log {path}: {_log_problem(err)}"
            log.warning(message)
            data.warnings.append(message)
            continue
        if cut:
            log.warning(cut)
            data.warnings.append(cut)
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
        frame = curve.assign(env=run.env, arch=run.arch, seed=run.seed, run=run.name)
        frames.append(frame.reindex(columns=["env", "arch", "seed", "run", "step", "return", *CURVE_METRICS]))
    if not frames:
        return pd.DataFrame(columns=["env", "arch", "seed", "run", "step", "return", *CURVE_METRICS])
    return pd.concat(frames, ignore_index=True)


def _register_plugins(run: RunDir, record: dict) -> None:
    """Make a plugin's arch and env known before anything is drawn (labels, colours, metrics): the plugins its
    run.json records, else an installed plugin of that name. One that is gone leaves the names as they are."""
    from capcli import registry
    from capcli.errors import UserError

    try:
        registry.load_recorded(record)
        registry.find_env(run.env)
        registry.find_arch(run.arch)
    except UserError:
        pass


def _read_setups(runs: list[RunDir], data: StoreData) -> pd.DataFrame:
    """Each run's setup (``report.setup.run_setups``); why a run's config.yaml is unusable goes to
    ``data.bad_configs`` (``refuse_unvouched`` refuses those runs)."""
    configs = {}
    for run in runs:
        try:
            data.records[run.name] = run.read_run_json()
        except (CorruptRunError, OSError):
            data.records[run.name] = {}
        _register_plugins(run, data.records[run.name])
        config, problem = read_config(run)
        if config is None:  # then problem says why
            data.bad_configs[run.name] = problem
        else:
            configs[run.name] = config
    return run_setups(runs, configs, data.records)


def read_config(run: RunDir) -> tuple[dict | None, str]:
    """(the run's config, '') or (None, what is wrong with its config.yaml)."""
    from capcli.store.stored_yaml import StoredYamlError

    if not run.config_path.exists():
        return None, "has no config.yaml"
    try:
        config = run.config()
    except StoredYamlError as err:
        return None, f"its config.yaml {err.problem}"
    if not any(isinstance(config.get(group), dict) for group in SETUP_GROUPS):
        return None, "its config.yaml has none of the env, arch and algo settings"
    return config, ""
