"""``capcli train -m hydra/sweeper=optuna ...``: a hyper-parameter search whose trials are runs in the store.

The syntax is that of Hydra's Optuna sweeper: ``KEY=interval(LOW,HIGH)``, ``tag(log, interval(...))``,
``range()``, ``choice()`` or comma lists, ``hydra.sweeper.params``, ``n_trials``, ``n_jobs``, ``sampler``,
``storage``, ``study_name``. capcli owns both halves of it that it used (issue 30): the ``hydra/sweeper=optuna``
config node (``conf/hydra/sweeper/``) and the translation of an override into an Optuna distribution
(``distribution_of``), so the extra ``capcli[tune]`` is Optuna alone (``optuna>=4,<6``, any SQLAlchemy) and not
hydra-optuna-sweeper, which caps Optuna below 3. capcli drives the ask-train-tell loop itself rather than through
the sweeper's ``sweep()``, because that loop cannot resume (hydra #1679: a rerun asks ``n_trials`` more, and a
killed search's trials stay RUNNING forever) and numbers its jobs from 0 again into the same folders (#3328):

- the study lives in ``STORE/<experiment>/search/optuna.db`` (Optuna's SQLite storage), named after what
  it searches, so rerunning the command finds it; ``n_trials`` is the study's total, not a number to add;
- a trial is an ordinary run, in its setting's folder (``<env>/<arch>/<setting>/seed_<k>``), so a trial
  of a killed search is trained on from its checkpoint by the rerun (the same trial, told then), and a
  setting Optuna asks for twice is trained once (the second is skipped and read from the store);
- the objective is read from the store (``--objective``: ``train/return`` by default, the training log's
  last value of an episode metric), never from a job's return value, so the study and the store agree;
- after every batch, ``search/<study>.json`` holds the trials for ``capcli report`` (no Optuna needed to read);
- a study file written by an older Optuna (2.10's schema) is upgraded in place on first use
  (``RDBStorage.upgrade()``, its trials kept), once, with one message and a copy of the old file beside it;
  ``optuna-dashboard sqlite:///STORE/<experiment>/search/optuna.db`` shows the study.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from hydra.core.override_parser.types import Override

from capcli import stopping
from capcli.errors import UserError
from capcli.orchestration.run import _IN_PROCESS_RESULTS, run_dir_for
from capcli.orchestration.search_space import (  # noqa: F401 (re-exported: the search's names for them)
    SEARCHABLE_GROUPS,
    Space,
    _suggest,
    build_space,
    described,
    distribution_of,
)
from capcli.schema import TrainConfig
from capcli.store.atomic import atomic_write_json

TUNE_EXTRA = "pip install 'capcli[tune]'"
DEFAULT_OBJECTIVE = "train/return"
SEARCH_DIR = "search"
STORAGE_FILE = "optuna.db"


def wants_search(parsed: Sequence[Override]) -> bool:
    return any(o.key_or_group == "hydra/sweeper" and "optuna" in str(o.value()) for o in parsed)


def check_requested(parsed: Sequence[Override], objective: str | None) -> None:
    """Before anything is composed: the extra that a search needs, and ``--objective`` only with a search."""
    if wants_search(parsed):
        if not _importable("optuna"):
            raise UserError(f"hydra/sweeper=optuna needs Optuna, which is not installed: {TUNE_EXTRA}; nothing was "
                            "trained")
        Objective.parse(objective or DEFAULT_OBJECTIVE)
    elif objective is not None:
        raise UserError(f"--objective {objective} is what a search optimises; add hydra/sweeper=optuna and a search "
                        "space (e.g. algo.ent_coef=interval(0.001,0.1)), or leave --objective out")


def _importable(module: str) -> bool:
    import importlib

    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


def is_search(hydra: Any) -> bool:
    return "optuna" in hydra.sweeper_target.lower()


class OptunaSearch:
    """The ``_target_`` of capcli's ``hydra/sweeper=optuna`` node: it marks a search, which ``search_command``
    runs; Hydra's own sweep loop is never used, so this is never instantiated."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError("capcli runs hydra/sweeper=optuna itself (capcli.orchestration.search.search_command)")


@dataclass(frozen=True)
class Objective:
    """What a trial scores: ``train/<metric>``, the last logged value of an episode metric in the training log
    (``return``, ``length`` or one of the env's episode metrics: ``train/connected``...)."""

    source: str
    metric: str

    @classmethod
    def parse(cls, text: str) -> Objective:
        source, sep, metric = text.partition("/")
        if source != "train" or not sep or not metric:
            raise UserError(f"--objective {text}: give train/METRIC, e.g. {DEFAULT_OBJECTIVE} (the training log's "
                            "last value of an episode metric: return, length, or one of the env's own)")
        return cls(source, metric)

    @property
    def text(self) -> str:
        return f"{self.source}/{self.metric}"

    def check(self, cfg: TrainConfig) -> None:
        """``UserError`` for a metric the env's training log does not have, naming those it has."""
        known = train_metrics(cfg)
        if self.metric not in known:
            raise UserError(f"--objective {self.text}: the training log of {cfg.env.name} has no episode metric "
                            f"{self.metric!r}; it has {', '.join(known)} (e.g. --objective train/{known[0]})")

    def higher_is_better(self) -> bool:
        from capcli.report.spec import train_metric_higher_is_better

        return train_metric_higher_is_better(self.metric)

    def read(self, cfg: TrainConfig) -> float:
        """The trial's score from its run folder (``ValueError`` saying why there is none)."""
        import math

        import pandas as pd

        from capcli.store.runs import episode_key
        from capcli.store.training_log import read_training_log

        run = run_dir_for(cfg)
        log = read_training_log(run.progress_csv)[0] if run.progress_csv.exists() else pd.DataFrame()
        column = episode_key(self.metric)
        values = log[column].dropna() if column in log else pd.Series(dtype=float)
        if values.empty or not math.isfinite(float(values.iloc[-1])):
            raise ValueError(f"{run.name}'s training log has no finished episode's {self.metric} ({column}); "
                             "train longer (algo.total_steps) so that episodes finish")
        return float(values.iloc[-1])


def train_metrics(cfg: TrainConfig) -> list[str]:
    """The episode metrics an env's training log holds (``ppo.rollout.EpisodeStats``'s names)."""
    from capcli.envs import make_env

    env = make_env(cfg.env.name, 1, cfg.env.team_size, variant=cfg.env.variant)
    extra = ["steps_to_quota"] if "quota_met" in getattr(env, "final_metrics", ()) else []
    return ["return", "length", *env.metric_names, *extra]


def search_command(hydra: Any, task: Sequence[Override], flags: Sequence[str], objective_text: str | None,
                   hydra_dir: Path) -> int:
    """Run (or resume) the search; returns the exit code (1 when a trial failed)."""
    import optuna

    from capcli.orchestration.launch import finish, launch_jobs, open_folder, probe

    objective = Objective.parse(objective_text or DEFAULT_OBJECTIVE)
    space = build_space(hydra, task, flags)
    ends = [hydra.compose(space.job(params)) for params in space.ends()]  # a bad key or value: nothing trained
    probe(ends)
    first = ends[0]
    objective.check(first)
    sweeper = hydra.master.hydra.sweeper
    direction = _direction(hydra, objective)
    shared = sorted(o for o in space.fixed if not o.lstrip("+~").startswith("store."))  # a moved store is the same
    identity = {"env": first.env.name, "seed": first.seed, "fixed": shared,
                "space": {k: described(d) for k, d in sorted(space.distributions.items())}, "objective": objective.text,
                "direction": direction}
    digest = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:8]
    name = str(sweeper.get("study_name") or f"{first.env.name}.{first.arch.name}.{digest}")
    folder = Path(first.store.root) / first.experiment.name / SEARCH_DIR
    open_folder(hydra_dir)
    folder.mkdir(parents=True, exist_ok=True)
    own_file = folder / STORAGE_FILE
    storage = str(sweeper.get("storage") or f"sqlite:///{own_file.resolve()}")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        rdb = open_storage(storage, own_file if not sweeper.get("storage") else None)
        study = optuna.create_study(study_name=name, storage=rdb, sampler=_sampler(sweeper, name, rdb),
                                    direction=direction, load_if_exists=True)
    except Exception as err:  # a cut, overwritten or zeroed optuna.db, or a folder in its place (SQLAlchemy's)
        if not type(err).__module__.startswith("sqlalchemy"):
            raise
        raise UserError(f"the search's storage {storage} cannot be read as an Optuna study database ("
                        f"{str(getattr(err, 'orig', None) or err).splitlines()[0][:160]}); move it away to start this "
                        "experiment's searches afresh, or put back a copy") from None
    held = study.user_attrs.get("capcli")
    if held is None:
        study.set_user_attr("capcli", identity)
    elif held != identity:
        changed = sorted(k for k in identity if identity[k] != held.get(k))
        raise UserError(f"study {name} in {storage} searches something else (it differs in {', '.join(changed)}); "
                        "give this search another hydra.sweeper.study_name, or rerun the study's own command")
    _IN_PROCESS_RESULTS.clear()
    launched = 0
    with stopping.deferred(write=hydra_dir / stopping.STOP_FILE):
        while not stopping.received():
            batch = _next_batch(study, space, int(sweeper.n_trials), max(1, int(sweeper.n_jobs)))
            if not batch:
                break
            jobs = []
            for trial in list(batch):
                try:
                    cfg = hydra.compose(space.job(trial.params))
                except UserError as err:  # a sampled value the schema refuses: that trial fails, others go on
                    _note(study, trial.number, error=str(err))
                    study.tell(trial.number, state=optuna.trial.TrialState.FAIL)
                    batch.remove(trial)
                    continue
                _note(study, trial.number, run=run_dir_for(cfg).name, owner=_owner())
                jobs.append((trial, space.job(trial.params), cfg))
            if not jobs:
                continue
            launch_jobs(hydra, [job for _, job, _ in jobs], first_index=launched)
            paused = [_tell(study, trial.number, cfg, objective, hydra_dir / f"job_{index}" / "result.json")
                    for index, (trial, _, cfg) in enumerate(jobs, start=launched)]
            launched += len(jobs)
            write_summary(study, folder, space, objective, storage)
            if any(paused):  # interrupted or locked: left RUNNING for the rerun, not retried in a loop here
                break
    write_summary(study, folder, space, objective, storage)
    code = finish(hydra_dir, launched) if launched else 0
    _print_best(study, name, storage, int(sweeper.n_trials))
    return code


def open_storage(url: str, own_file: Path | None) -> Any:
    """Optuna's RDB storage at ``url``. A study file that an older Optuna wrote (2.10's schema, before Optuna 3's
    distributions) is upgraded in place when it is the search's own file (``own_file``), with one message and a
    copy of the old file beside it (``optuna.db.v2.6.0.a.bak``: older Optuna reads only that); a storage the user
    named is not changed behind their back: ``UserError`` naming ``optuna storage upgrade``."""
    import logging
    import shutil
    import sys
    import warnings

    import optuna
    from optuna.storages import RDBStorage

    storage = RDBStorage(url, skip_compatibility_check=True)
    current, head = storage.get_current_version(), storage.get_head_version()
    if current == head:
        return storage
    if current not in storage.get_all_versions():
        raise UserError(f"the search's storage {url} was written by a newer Optuna (schema {current}) than this "
                        "one; upgrade Optuna (pip install -U optuna) to go on with it")
    if own_file is None:
        raise UserError(f"the search's storage {url} was written by an older Optuna (schema {current}); upgrade it "
                        f"with `optuna storage upgrade --storage '{url}'` (it keeps the trials), then rerun")
    backup = own_file.with_name(f"{own_file.name}.{current}.bak")
    shutil.copy2(own_file, backup)
    # the migration's INFO lines and deprecation warnings are Alembic's and Optuna's, not the user's news; a handler
    # on the root logger also keeps Optuna's migration script from calling logging.config.fileConfig, which would
    # reconfigure (and disable) every logger of this process
    root, alembic, quiet = logging.getLogger(), logging.getLogger("alembic"), logging.NullHandler()
    level = alembic.level
    root.addHandler(quiet)
    alembic.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            storage.upgrade()
    finally:
        alembic.setLevel(level)
        root.removeHandler(quiet)
    trials = sum(s.n_trials for s in optuna.get_all_study_summaries(storage))
    print(f"search: {own_file} was written by an older Optuna (schema {current}); upgraded to this Optuna's "
          f"({head}), its {trials} trials kept; the old file is kept as {backup.name}", file=sys.stderr)
    return RDBStorage(url)


def _sampler(sweeper: Any, name: str, storage: Any) -> Any:
    """The configured sampler; a seeded one resumed is seeded past the trials the study holds, because the same
    seed would ask for the settings of the first trials again (each trained once, but the search gains nothing)."""
    import optuna
    from hydra.utils import instantiate
    from omegaconf import open_dict, read_write

    config = sweeper.sampler
    seed = config.get("seed")
    if seed is not None:
        try:
            held = len(optuna.load_study(study_name=name, storage=storage).trials)
        except KeyError:  # no such study yet
            held = 0
        with open_dict(config), read_write(config):
            config.seed = int(seed) + held
    return instantiate(config)


def _direction(hydra: Any, objective: Objective) -> Literal["minimize", "maximize"]:
    """The metric's own direction (return: maximize), unless ``hydra.sweeper.direction`` was given."""
    given = [o for o in hydra.master.hydra.overrides.hydra if str(o).startswith("hydra.sweeper.direction=")]
    if given:
        direction = str(hydra.master.hydra.sweeper.direction).lower().replace("direction.", "")
        if direction == "minimize":
            return "minimize"
        if direction == "maximize":
            return "maximize"
        raise UserError(f"hydra.sweeper.direction={direction}: give minimize or maximize (or leave it out: "
                        f"{objective.text}'s own direction)")
    return "maximize" if objective.higher_is_better() else "minimize"


def _owner() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _alive(owner: str) -> bool:
    """Whether the process that asked for a RUNNING trial still runs (another host's: assumed so)."""
    host, _, pid = owner.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return bool(owner)
    if int(pid) == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _next_batch(study: Any, space: Space, n_trials: int, n_jobs: int) -> list[Any]:
    """Up to ``n_jobs`` trials to run now: first those a killed search left RUNNING (their runs resume from their
    checkpoints, and the same trial is told), then new ones asked of Optuna, up to ``n_trials`` in all."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    running = [t for t in trials if t.state == TrialState.RUNNING]
    stale = [t for t in running if not _alive(str(t.user_attrs.get("owner", "")))]
    batch = stale[:n_jobs]
    room = n_trials - sum(t.state != TrialState.RUNNING for t in trials) - len(running)
    while len(batch) < n_jobs and room > 0:
        trial = study.ask()
        for key, dist in space.distributions.items():
            _suggest(trial, key, dist)
        batch.append(_frozen(study, trial.number))
        room -= 1
    return batch


def _frozen(study: Any, number: int) -> Any:
    return next(t for t in study.get_trials(deepcopy=False) if t.number == number)


def _note(study: Any, number: int, **attrs: str) -> None:
    """User attributes of a trial that is still RUNNING (Optuna refuses them once it is told)."""
    from optuna.trial import Trial

    trial = Trial(study, _frozen(study, number)._trial_id)
    for key, value in attrs.items():
        trial.set_user_attr(key, value)


def _tell(study: Any, number: int, cfg: TrainConfig, objective: Objective, result: Path) -> bool:
    """Tell the trial's score (read from its run) or its failure; True for a run left interrupted (or held by
    another process), whose trial stays RUNNING for the rerun to train on."""
    from optuna.trial import TrialState

    try:
        outcome = json.loads(result.read_text())
    except (OSError, ValueError):
        outcome = {"status": "failed", "error": f"no readable {result.name} ({result.parent})"}
    status = outcome.get("status")
    if status in ("interrupted", "not started", "locked"):
        return True
    if status in ("done", "skipped"):
        try:
            study.tell(number, objective.read(cfg))
            return False
        except ValueError as err:
            outcome["error"] = str(err)
    _note(study, number, error=str(outcome.get("error") or status))
    study.tell(number, state=TrialState.FAIL)
    return False


def write_summary(study: Any, folder: Path, space: Space, objective: Objective, storage: str) -> Path:
    """``search/<study>.json``: the study's trials, its best and what it searched, for ``capcli report``."""
    from optuna.trial import TrialState

    trials = [{"number": t.number, "state": t.state.name.lower(), "params": t.params, "value": t.value,
               "run": t.user_attrs.get("run", ""), "error": t.user_attrs.get("error", "")}
              for t in study.get_trials(deepcopy=False)]
    done = [t for t in trials if t["state"] == TrialState.COMPLETE.name.lower()]
    maximize = study.direction.name.lower() == "maximize"
    best = max(done, key=lambda t: t["value"] if maximize else -t["value"]) if done else None
    record = {"study": study.study_name, "storage": storage, "objective": objective.text,
              "direction": study.direction.name.lower(), "fixed": space.fixed,
              "space": {k: {"distribution": described(d).partition("(")[0], **_bounds(d)}
                        for k, d in space.distributions.items()},
              "trials": trials, "best": best}
    path = folder / f"{study.study_name}.json"
    atomic_write_json(path, record)
    return path


def _bounds(dist: Any) -> dict[str, Any]:
    if hasattr(dist, "choices"):
        return {"choices": list(dist.choices)}
    return {"low": dist.low, "high": dist.high, "log": bool(dist.log), "step": dist.step}


def _print_best(study: Any, name: str, storage: str, n_trials: int) -> None:
    trials = study.get_trials(deepcopy=False)
    done = sum(t.state.name == "COMPLETE" for t in trials)
    line = f"search {name}: {done} of {n_trials} trials complete ({len(trials)} in the study, {storage})"
    if done:
        best = study.best_trial
        line += f"; best {best.value:.4g} with " + ", ".join(f"{k}={v}" for k, v in sorted(best.params.items()))
    print(line)


