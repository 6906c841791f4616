"""``capcli export mlflow``: the store's runs in an MLflow tracking store, where many users already look.

The store stays the source of truth: an export reads it and writes MLflow, never the other way round, so it is
re-run at will. Each capcli experiment is one MLflow experiment (named like it) and each capcli run one MLflow
run, found again by its tag ``capcli.run`` (the run's folder name in the store): a rerun leaves a run whose
store content is unchanged alone (tag ``capcli.fingerprint``), and replaces one that changed (trained further,
retrained, evaluated again) by a fresh MLflow run, deleting the old one, because MLflow cannot take back a
param or a logged metric value. Either way each capcli run has exactly one active MLflow run.

An MLflow run holds: params = the run's config.yaml flattened (``algo.ent_coef``); metrics = every numeric
column of the training log (``rollout/ep_return_mean`` ...) at its env step, and for each evaluated split and
team size ``eval/<split>/<metric>/size_<n>`` (the mean over that size's episodes), at step = the env steps the
run trained (MLflow's step is training progress; the team size is in the name); tags = the run's identity,
status and git revision, and ``capcli.episodes.<split>``: where its episode file lies (linked, not copied;
``--with-episodes`` copies them in as artifacts); artifacts = its config.yaml, run.json and training log
(``train/progress.csv``). The experiment's report, when one was built (``STORE/<experiment>/report``: REPORT.md,
claims.md and its figures), is one more MLflow run of the experiment, ``<experiment>/report`` (tag
``capcli.kind=report``). Chosen over a logger during training: the store already holds every number, and an
export works on stores trained before it existed, or on another machine.

An export that did not finish (killed, or its tracking server gone mid-way: issue 29) leaves an MLflow run with
no ``capcli.fingerprint``: the tag is written last, after every param, metric and artifact, so the next export
redoes that run rather than calling it unchanged.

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
KIND_TAG = "capcli.kind"
EPISODES_TAG = "capcli.episodes."
REPORT_DIR = "report"  # as `capcli report` names an experiment's report folder
REPORT_FILES = ("REPORT.md", "claims.md")
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
BATCH = 1000  # MLflow's most metrics in one log_batch
STATUS = {"done": "FINISHED", "failed": "FAILED", "interrupted": "KILLED", "running": "RUNNING"}


@dataclass(frozen=True)
class Exported:
    run: str
    action: str  # created, replaced, redone (the last export of it did not finish), unchanged, skipped
    mlflow_run_id: str = ""
    note: str = ""


def default_uri(store: Path, experiment: str) -> str:
    return f"sqlite:///{(Path(store) / experiment / 'mlflow' / 'mlflow.db').resolve()}"


def export_store(store: Path, experiment: str | None = None, tracking_uri: str | None = None,
                 with_episodes: bool = False) -> list[Exported]:
    """Export every experiment of the store (or ``experiment``); one MLflow experiment each. ``with_episodes``:
    copy each run's episode files into its artifacts (by default they are linked by a tag)."""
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
        existing: dict[str, list[Any]] = {}
        for found_run in _all_runs(client, experiment_id):
            existing.setdefault(found_run.data.tags.get(RUN_TAG, ""), []).append(found_run)
        for run in find_runs(store, experiment=name):
            done.append(export_run(client, experiment_id, run, _one(client, existing.get(run.name, [])),
                                   with_episodes))
        report = store / name / REPORT_DIR
        if (report / "REPORT.md").is_file():
            done.append(export_report(client, experiment_id, name, report,
                                      _one(client, existing.get(f"{name}/{REPORT_DIR}", []))))
    return done


def _one(client: Any, runs: list[Any]) -> Any | None:
    """The MLflow run that stands for a capcli run: a finished export if there is one (the others, left by an
    export that was cut off, are deleted), else any (to be redone)."""
    if not runs:
        return None
    runs = sorted(runs, key=lambda r: (FINGERPRINT_TAG in r.data.tags, r.info.start_time or 0), reverse=True)
    for extra in runs[1:]:
        client.delete_run(extra.info.run_id)
    return runs[0]


def _previous(client: Any, old: Any | None, fingerprint: str) -> str | None:
    """``unchanged``, or None after deleting ``old`` (it is replaced, or redone when its export did not finish)."""
    if old is None:
        return None
    held = old.data.tags.get(FINGERPRINT_TAG)
    if held == fingerprint:
        return "unchanged"
    client.delete_run(old.info.run_id)  # MLflow keeps it as deleted; a replacement follows
    return "replaced" if held else "redone"


def _all_runs(client: Any, experiment_id: str) -> Iterator[Any]:
    token = None
    while True:
        page = client.search_runs([experiment_id], max_results=1000, page_token=token)
        yield from page
        token = page.token
        if not token:
            return


def export_run(client: Any, experiment_id: str, run: RunDir, old: Any | None, with_episodes: bool = False) -> Exported:
    """One capcli run as one MLflow run: created, replaced (the store changed since), redone (the export before
    did not finish), or left unchanged."""
    try:
        record, config = run.read_run_json(), run.config()
    except UserError as err:
        return Exported(run.name, "skipped", note=str(err))
    fingerprint = _fingerprint(run, with_episodes)
    previous = _previous(client, old, fingerprint)
    if previous == "unchanged" and old is not None:
        return Exported(run.name, "unchanged", old.info.run_id)
    started = _millis(record.get("started")) or int(time.time() * 1000)
    episodes = _episode_files(run)
    tags = {RUN_TAG: run.name, KIND_TAG: "run", "capcli.experiment": run.experiment,
            "capcli.env": run.env, "capcli.arch": run.arch, "capcli.seed": str(run.seed),
            "capcli.setting": run.setting, "capcli.status": run.status, "capcli.steps": str(record.get("steps", 0)),
            "mlflow.source.git.commit": str(record.get("git_rev", "")),
            **{f"{EPISODES_TAG}{path.stem}": path.resolve().as_uri() for path in episodes}}
    created = client.create_run(experiment_id, start_time=started, tags=tags, run_name=run.name)
    run_id = created.info.run_id
    from mlflow.entities import Metric, Param

    params = [Param(k, str(v)[:6000]) for k, v in sorted(flatten(config).items())]
    for i in range(0, len(params), 100):
        client.log_batch(run_id, params=params[i:i + 100])
    trained = int(record.get("steps") or 0)
    metrics = [Metric(k, v, started + int(t * 1000), step) for k, v, t, step in _training_metrics(run)]
    metrics += [Metric(k, v, started, trained) for k, v in _evaluation_metrics(run)]
    for i in range(0, len(metrics), BATCH):
        client.log_batch(run_id, metrics=metrics[i:i + BATCH])
    for path in (run.config_path, run.run_json_path):
        if path.is_file():
            client.log_artifact(run_id, str(path))
    if run.progress_csv.is_file():
        client.log_artifact(run_id, str(run.progress_csv), artifact_path="train")
    if with_episodes:
        for path in episodes:
            client.log_artifact(run_id, str(path), artifact_path="episodes")
    status = STATUS.get(run.status, "FAILED")
    if status != "RUNNING":
        client.set_terminated(run_id, status=status, end_time=_millis(record.get("finished")) or None)
    client.set_tag(run_id, FINGERPRINT_TAG, fingerprint)  # last: the mark of an export that finished
    return Exported(run.name, previous or "created", run_id)


def export_report(client: Any, experiment_id: str, experiment: str, folder: Path, old: Any | None) -> Exported:
    """The experiment's report (REPORT.md, claims.md, its figures) as the MLflow run ``<experiment>/report``."""
    files = [folder / n for n in REPORT_FILES if (folder / n).is_file()]
    files += sorted(p for p in folder.iterdir() if p.suffix in FIGURE_SUFFIXES and p.is_file())
    digest = hashlib.sha256()
    for path in files:
        stat = path.stat()
        digest.update(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    fingerprint = digest.hexdigest()[:16]
    name = f"{experiment}/{REPORT_DIR}"
    previous = _previous(client, old, fingerprint)
    if previous == "unchanged" and old is not None:
        return Exported(name, "unchanged", old.info.run_id)
    created = client.create_run(experiment_id, tags={RUN_TAG: name, KIND_TAG: "report",
                                                     "capcli.experiment": experiment}, run_name=name)
    run_id = created.info.run_id
    for path in files:
        client.log_artifact(run_id, str(path), artifact_path=None if path.suffix == ".md" else "figures")
    client.set_terminated(run_id, status="FINISHED")
    client.set_tag(run_id, FINGERPRINT_TAG, fingerprint)
    return Exported(name, previous or "created", run_id)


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


def _episode_files(run: RunDir) -> list[Path]:
    return sorted(run.eval_dir.glob("*.mcap")) if run.eval_dir.is_dir() else []


def eval_metric(split: str, column: str, size: int) -> str:
    """An evaluation metric's MLflow name: the team size in the name, since MLflow's step is training progress."""
    return f"eval/{split}/{column}/size_{size}"


def _evaluation_metrics(run: RunDir) -> Iterator[tuple[str, float]]:
    for path in _episode_files(run):
        for (column, size), value in evaluation_means(path).items():
            yield eval_metric(path.stem, column, size), value


def _fingerprint(run: RunDir, with_episodes: bool = False) -> str:
    """What an MLflow run was made from: the config, the run record's outcome, the training log and the episode
    files (by size and time: re-evaluating rewrites them), and whether those were copied in."""
    digest = hashlib.sha256(b"episodes copied" if with_episodes and _episode_files(run) else b"")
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
