"""``capcli export mlflow``: the store's runs in an MLflow tracking store, where many users already look.

The store stays the source of truth: an export reads it and writes MLflow, never the other way round, so it is
re-run at will. Each capcli experiment is one MLflow experiment (named like it) and each capcli run one MLflow
run, found again by its tag ``capcli.run`` (the run's folder name in the store): a rerun leaves a run whose
store content is unchanged alone (tag ``capcli.fingerprint``), and replaces one that changed (trained further,
retrained, evaluated again) by a fresh MLflow run, deleting the old one, because MLflow cannot take back a
param or a logged metric value. Either way each capcli run has exactly one active MLflow run.

An MLflow run holds: params = the run's config.yaml flattened (``algo.ent_coef``); metrics = every numeric
column of the training log (``rollout/ep_return_mean`` ...) at its env step, and for each evaluated split
``eval/<split>/<metric>`` (the mean over the split's episodes of that team size) at step = team size; tags =
the run's identity, status and git revision. Chosen over a logger during training: the store already holds
every number, and an export works on stores trained before it existed, or on another machine.

The default tracking store is SQLite under the experiment's folder (``STORE/<experiment>/mlflow/mlflow.db``;
MLflow 3 refuses its old file store); ``--tracking-uri`` takes any MLflow URI (a server, another database).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capcli.errors import UserError
from capcli.store.runs import STEP_KEY, RunDir, find_runs

MLFLOW_EXTRA = "pip install 'capcli[mlflow]'"
RUN_TAG = "capcli.run"
FINGERPRINT_TAG = "capcli.fingerprint"
BATCH = 1000  # MLflow's most metrics in one log_batch
STATUS = {"done": "FINISHED", "failed": "FAILED", "interrupted": "KILLED", "running": "RUNNING"}


@dataclass(frozen=True)
class Exported:
    run: str
    action: str  # created, replaced, unchanged, skipped
    mlflow_run_id: str = ""
    note: str = ""


def default_uri(store: Path, experiment: str) -> str:
    return f"sqlite:///{(Path(store) / experiment / 'mlflow' / 'mlflow.db').resolve()}"


def export_store(store: Path, experiment: str | None = None, tracking_uri: str | None = None) -> list[Exported]:
    """Export every experiment of the store (or ``experiment``); one MLflow experiment each."""
    try:
        from mlflow import MlflowClient
    except ImportError:
        raise UserError(f"capcli export mlflow needs MLflow, which is not installed: {MLFLOW_EXTRA}") from None
    store = Path(store)
    if not store.is_dir():
        raise UserError(f"no store at {store}; train first, or pass --store PATH")
    names = sorted({r.experiment for r in find_runs(store)})
    if experiment is not None and experiment not in names:
        raise UserError(f"no experiment {experiment!r} in {store} (experiments there: {', '.join(names) or 'none'})")
    if not names:
        raise UserError(f"no runs in {store}; run `capcli train` first")
    done: list[Exported] = []
    for name in [experiment] if experiment else names:
        uri = tracking_uri or default_uri(store, name)
        if tracking_uri is None:
            (store / name / "mlflow").mkdir(parents=True, exist_ok=True)
        client = MlflowClient(tracking_uri=uri)
        found = client.get_experiment_by_name(name)
        # beside the default tracking store, not in MLflow's default ./mlruns of whatever folder the export ran in
        artifacts = None if tracking_uri else (store / name / "mlflow" / "artifacts").resolve().as_uri()
        experiment_id = found.experiment_id if found is not None else client.create_experiment(
            name, artifact_location=artifacts)
        existing = {r.data.tags.get(RUN_TAG): r for r in _all_runs(client, experiment_id)}
        for run in find_runs(store, experiment=name):
            done.append(export_run(client, experiment_id, run, existing.get(run.name)))
    return done


def _all_runs(client: Any, experiment_id: str) -> Iterator[Any]:
    token = None
    while True:
        page = client.search_runs([experiment_id], max_results=1000, page_token=token)
        yield from page
        token = page.token
        if not token:
            return


def export_run(client: Any, experiment_id: str, run: RunDir, old: Any | None) -> Exported:
    """One capcli run as one MLflow run: created, replaced (the store changed since), or left unchanged."""
    try:
        record, config = run.read_run_json(), run.config()
    except UserError as err:
        return Exported(run.name, "skipped", note=str(err))
    fingerprint = _fingerprint(run)
    if old is not None and old.data.tags.get(FINGERPRINT_TAG) == fingerprint:
        return Exported(run.name, "unchanged", old.info.run_id)
    if old is not None:
        client.delete_run(old.info.run_id)  # MLflow keeps it as deleted; a replacement follows
    started = _millis(record.get("started")) or int(time.time() * 1000)
    tags = {RUN_TAG: run.name, FINGERPRINT_TAG: fingerprint, "capcli.experiment": run.experiment,
            "capcli.env": run.env, "capcli.arch": run.arch, "capcli.seed": str(run.seed),
            "capcli.setting": run.setting, "capcli.status": run.status, "capcli.steps": str(record.get("steps", 0)),
            "mlflow.source.git.commit": str(record.get("git_rev", ""))}
    created = client.create_run(experiment_id, start_time=started, tags=tags, run_name=run.name)
    run_id = created.info.run_id
    from mlflow.entities import Metric, Param

    params = [Param(k, str(v)[:6000]) for k, v in sorted(flatten(config).items())]
    for i in range(0, len(params), 100):
        client.log_batch(run_id, params=params[i:i + 100])
    metrics = [Metric(k, v, started + int(t * 1000), step) for k, v, t, step in _training_metrics(run)]
    metrics += [Metric(k, v, started, step) for k, v, step in _evaluation_metrics(run)]
    for i in range(0, len(metrics), BATCH):
        client.log_batch(run_id, metrics=metrics[i:i + BATCH])
    status = STATUS.get(run.status, "FAILED")
    if status != "RUNNING":
        client.set_terminated(run_id, status=status, end_time=_millis(record.get("finished")) or None)
    return Exported(run.name, "replaced" if old is not None else "created", run_id)


def flatten(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"algo": {"ent_coef": 0.01}}`` -> ``{"algo.ent_coef": 0.01}`` (lists kept whole)."""
    out: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _training_metrics(run: RunDir) -> Iterator[tuple[str, float, float, int]]:
    """(column, value, seconds since start, env step) of every finite number of the training log."""
    if not run.progress_csv.exists():
        return
    import pandas as pd

    from capcli.store.training_log import read_training_log

    log, _ = read_training_log(run.progress_csv)
    if STEP_KEY not in log:
        return
    elapsed = log["time/time_elapsed"] if "time/time_elapsed" in log else pd.Series(0.0, index=log.index)
    for column in log.columns:
        if column == STEP_KEY or not pd.api.types.is_numeric_dtype(log[column]):
            continue
        for step, value, seconds in zip(log[STEP_KEY], log[column], elapsed):
            if _finite(value) and _finite(step):
                yield column, float(value), float(seconds) if _finite(seconds) else 0.0, int(step)


def evaluation_means(path: Path) -> dict[tuple[str, int], float]:
    """{(metric, team size): mean over the file's episodes} of every numeric episode column."""
    import pandas as pd

    from capcli.store.episodes import read_episodes

    episodes = read_episodes([path])
    skip = {"team_size", "team_index", "episode", "episode_index", "seed", "log_time_start", "log_time_end"}
    means = {}
    for column in episodes.columns:
        if column in skip or not pd.api.types.is_numeric_dtype(episodes[column]):
            continue
        for size, value in episodes[column].astype(float).groupby(episodes["team_size"]).mean().items():
            if _finite(value):
                means[(column, int(size))] = float(value)
    return means


def _evaluation_metrics(run: RunDir) -> Iterator[tuple[str, float, int]]:
    for path in sorted(run.eval_dir.glob("*.mcap")) if run.eval_dir.is_dir() else []:
        for (column, size), value in evaluation_means(path).items():
            yield f"eval/{path.stem}/{column}", value, size


def _fingerprint(run: RunDir) -> str:
    """What an MLflow run was made from: the config, the run record's outcome, the training log and the episode
    files (by size and time: re-evaluating rewrites them)."""
    digest = hashlib.sha256()
    for path in (run.config_path, run.progress_csv):
        digest.update(path.read_bytes() if path.exists() else b"-")
    record = run.read_run_json()
    digest.update(json.dumps({k: record.get(k) for k in ("status", "steps", "return")}, default=str).encode())
    for path in sorted(run.eval_dir.glob("*.mcap")) if run.eval_dir.is_dir() else []:
        stat = path.stat()
        digest.update(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return digest.hexdigest()[:16]


def _finite(value: Any) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def _millis(stamp: Any) -> int:
    """run.json's ``%Y-%m-%dT%H:%M:%S%z`` as epoch milliseconds (0 when absent or unreadable)."""
    from datetime import datetime

    try:
        return int(datetime.strptime(str(stamp), "%Y-%m-%dT%H:%M:%S%z").timestamp() * 1000)
    except ValueError:
        return 0
