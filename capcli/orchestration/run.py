"""One run of ``capcli train``: ``train_job`` is the task Hydra's launcher runs once per job, ``train_run`` trains
(or skips, or resumes) one run into the store.

A job never raises: it records its outcome in run.json and in a small ``result.json`` in its Hydra job folder,
which ``capcli train`` (``orchestration.sweep``) gathers into the sweep table. ``train_job`` is a plain function
(no ``hydra.main``): ``orchestration.launch`` hands it to the launcher with each job's config composed once.
"""

from __future__ import annotations

import os
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from capcli import stopping
from capcli.errors import UserError
from capcli.orchestration.checkpoint_checks import missing_config_problem, unreadable_checkpoint
from capcli.orchestration.config import checked_train_config
from capcli.orchestration.invocation import JOBS_VARIABLE, job_index, job_invocation, write_run_config
from capcli.orchestration.progress import TrainProgress
from capcli.provenance import versions
from capcli.schema import TrainConfig, incidental_paths
from capcli.store.atomic import atomic_write_json
from capcli.store.identity import with_defaults
from capcli.store.runs import CorruptRunError, RunDir, RunLockedError, setting_name, write_config

if TYPE_CHECKING:
    from capcli.ppo.callbacks import Callback

# Keys that may differ between two invocations of the same run without changing what it learns (the schema's
# incidental marks, every generation): a resume ignores them.
_INCIDENTAL = frozenset(incidental_paths())


IDENTITY_KEYS = ("experiment", "env", "arch", "seed")
"""Keys (and config groups) that already name a run's folder: a sweep over them needs no setting."""


def setting_of(cfg: TrainConfig) -> dict[str, Any]:
    """{dotted key: value} of the keys the sweep varies (``cfg.sweep_keys``); a config group stands for its
    option's name (``algo`` -> ``algo.name``)."""
    config = asdict(cfg)
    setting = {}
    for key in cfg.sweep_keys:
        value: Any = config
        for part in key.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        setting[key] = value.get("name") if isinstance(value, dict) else value
    return setting


def run_dir_for(cfg: TrainConfig) -> RunDir:
    return RunDir.of(cfg.store.root, cfg.experiment.name, cfg.env.name, cfg.arch.name, cfg.seed,
                     setting_name(setting_of(cfg)))



def _config_diff(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """'key: old -> new' for each key that differs, incidental keys aside. A key either config lacks counts at the
    schema's default: a key a later capcli added is no change to a run made before it existed (issue 29 §15)."""
    if not prefix:
        old, new = with_defaults(old), with_defaults(new)
    diffs = []
    for key in sorted(set(old) | set(new)):
        if f"{prefix}{key}" in _INCIDENTAL:
            continue
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += _config_diff(a, b, f"{prefix}{key}.")
        elif a != b:
            diffs.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return diffs


_EXTENDABLE = ("algo.total_steps", "experiment.description")
"""What ``--extend`` may change: the budget (and the note that describes it)."""


def _extension_problem(diffs: list[str], old: dict[str, Any], new: dict[str, Any], record: dict[str, Any],
                       run: RunDir) -> str:
    """'' when the config change ``diffs`` is a budget extension that ``--extend`` asked for and that continues
    exactly (the result equals a run trained to the new budget from the start), else the refusal."""
    changed = [d.split(":", 1)[0] for d in diffs]
    shown = "; ".join(diffs[:4])
    steps = int(record.get("steps", 0) or 0)
    new_total = int(new["algo"]["total_steps"])
    only_budget = set(changed) <= set(_EXTENDABLE) and "algo.total_steps" in changed
    if not new.get("extend"):
        hint = (" or train it further from its checkpoint with --extend" if only_budget and new_total > steps
                else "")
        return (f"this run exists with a different config ({shown}); retrain it with --force{hint}, or use "
                "another experiment name")
    if not only_budget:
        others = [c for c in changed if c not in _EXTENDABLE]
        return (f"--extend continues a run to a larger algo.total_steps and changes nothing else, but this run's "
                f"config also differs in {', '.join(others) or 'nothing but its description'} ({shown}); "
                "retrain it with --force or use another experiment name")
    if new_total <= steps:
        return (f"--extend needs algo.total_steps above the {steps:,} env steps this run already has "
                f"(got {new_total:,})")
    if old["algo"].get("anneal_lr") or new["algo"].get("anneal_lr"):
        return ("cannot extend: algo.anneal_lr=true ties the learning rate to algo.total_steps, so a longer run "
                "would not be the run trained to that budget from the start; retrain it with --force")
    if not run.latest_checkpoint.exists():
        return f"cannot extend: {run.latest_checkpoint} is missing, so there is nothing to continue from"
    return ""


def _clear_run(run: RunDir) -> None:
    """Remove what a retrain replaces, all or nothing; ``UserError`` naming what could not be removed (the run is
    then not trained: old weights or episodes must never survive under a new config).

    Each part is first renamed into ``.cleared-<pid>/`` in the run folder (one rename each, undone if a later
    one fails, so a run is never left half-cleared with its old checkpoints resumable), then deleted."""
    import shutil

    run.check_no_links()  # never delete through a link (checked again here: the caller holds the lock now)
    trash = run.path / f".cleared-{os.getpid()}"
    parts = [p for p in (run.checkpoints_dir, run.train_dir, run.eval_dir, run.config_path, run.run_json_path)
             if p.exists() or p.is_symlink()]
    moved: list[Path] = []
    try:
        trash.mkdir(exist_ok=True)
        for part in parts:
            os.rename(part, trash / part.name)
            moved.append(part)
    except OSError as err:
        for part in reversed(moved):  # put back what was moved: the run stays as it was
            try:
                os.rename(trash / part.name, part)
            except OSError:
                pass
        try:
            trash.rmdir()
        except OSError:
            pass
        raise UserError(f"--force could not clear run {run.name}: cannot remove {err.filename or run.path} "
                        f"({err.strerror or err}); nothing was changed and nothing was trained (fix the permissions "
                        "or remove it by hand, then run again)") from None
    problems: list[str] = []
    for old in [trash, *run.path.glob(".cleared-*")]:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, onerror=lambda fn, path, info: problems.append(
                f"{path} ({getattr(info[1], 'strerror', None) or info[1]})"))
    if problems:
        raise UserError(f"--force cleared run {run.name} but could not delete {'; '.join(problems[:5])}"
                        + (f" and {len(problems) - 5} more" if len(problems) > 5 else "")
                        + "; nothing was trained (remove these by hand, then run again)")


class TrainInterrupted(KeyboardInterrupt):
    """Ctrl-C (or a second SIGTERM) during training: the run is left resumable at its last checkpoint
    (``steps``); ``exit_code`` 130 for Ctrl-C, ``stopping.EXIT_CODE`` for SIGTERM."""

    def __init__(self, steps: int, exit_code: int = 130):
        super().__init__(f"{stopping.how(exit_code - 128)} at step {steps}; run the same command again to resume")
        self.steps = steps
        self.exit_code = exit_code


def done_outcome(cfg: TrainConfig) -> dict[str, Any] | None:
    """The ``skipped`` outcome of a run that is done with this very config and an intact final checkpoint, or
    None when the job must run (to train, resume, extend, or fail with its own reason).

    ``capcli train`` asks this of every job before it launches any, so a finished run costs a lock and a
    checksum instead of a launcher job (Hydra's job folder, and with joblib a worker's torch import): a re-run
    of a finished sweep takes well under a second per run. The same conditions are ``train_run``'s skip."""
    if cfg.force:
        return None
    run = run_dir_for(cfg)
    if not run.run_json_path.exists() or run.link_problem():
        return None  # nothing finished here; and taking the lock would make the run's folder before its job
    try:
        with run.lock():
            record = run.read_run_json()
            if record.get("status") != "done" or not run.config_path.exists():
                return None
            if _config_diff(run.config(), asdict(cfg)) or run.checkpoint_problem() or _plugin_changes(record, cfg):
                return None  # (a changed plugin: the job refuses it, or records the code --accept-plugin-code kept)
    except (CorruptRunError, RunLockedError, UserError, OSError):
        return None  # the job itself says what is wrong, as it always has
    return {"run": run.name, "path": str(run.path), "status": "skipped", "steps": record.get("steps", 0),
            "return": record.get("return", float("nan")), "wall_s": 0.0, "error": "already done"}


def train_run(cfg: TrainConfig, on_progress: Callable[[dict], None] | None = None,
              should_stop: Callable[[], bool] | None = None,
              invocation: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train (or skip, or resume) one run; returns its outcome row. Never raises for a run's own failure.

    ``should_stop`` (``stopping.requested``): asked at every update boundary; when it says yes the run
    writes latest.pt there and is recorded ``interrupted`` with its steps (outcome status ``interrupted``,
    ``error`` saying how and where)."""
    run = run_dir_for(cfg)
    outcome: dict[str, Any] = {"run": run.name, "path": str(run.path), "status": "failed", "steps": 0,
                               "return": float("nan"), "wall_s": 0.0, "error": ""}
    started = time.time()
    if problem := run.link_problem():  # before the lock: even .lock must not be written through a link
        outcome["error"] = problem
        return outcome
    try:
        with run.lock():
            try:
                record = run.read_run_json()
            except CorruptRunError as err:
                if not cfg.force:
                    outcome["error"] = str(err)
                    return outcome
                record = {}
            new_config = asdict(cfg)
            try:
                if cfg.force:
                    _clear_run(run)
                    record = {}
                if (record and record.get("status") != "done" and not run.latest_checkpoint.exists()
                        and run.config_path.exists() and _config_diff(run.config(), new_config)):
                    _clear_run(run)  # a run that failed before its first checkpoint holds nothing to keep
                    record = {}
                old_config = run.config() if record and run.config_path.exists() else None
                if record and old_config is None and (problem := missing_config_problem(run, new_config)):
                    outcome["error"] = problem
                    return outcome
            except UserError as err:  # a link, what --force could not clear, a config.yaml that cannot be used
                outcome["error"] = str(err)
                return outcome
            extended_from = None
            checked_config = new_config  # what the checkpoint to resume from must have been made with
            if old_config is not None:
                diffs = _config_diff(old_config, new_config)
                problem = _extension_problem(diffs, old_config, new_config, record, run) if diffs else ""
                if problem:
                    outcome["error"] = problem
                    return outcome
                if diffs:
                    extended_from, checked_config = int(record.get("steps", 0)), old_config
            if record.get("status") == "done" and (problem := run.checkpoint_problem()):
                outcome["error"] = problem
                return outcome
            if record and (problem := _plugin_problem(run, record, cfg)):  # its plugin's code changed
                outcome["error"] = problem
                return outcome
            if record.get("status") == "done" and extended_from is None:
                if old_config is None:  # lost, and the checkpoint says this is its config: put it back
                    write_config(run.path, cfg)
                outcome.update(status="skipped", steps=record.get("steps", 0),
                               error="already done", **{"return": record.get("return", float("nan"))})
                return outcome
            resumed = run.latest_checkpoint.exists()
            if resumed and (problem := unreadable_checkpoint(run.latest_checkpoint, run, checked_config)) and (
                    extended_from is None or unreadable_checkpoint(run.latest_checkpoint, run, new_config)):
                run.write_status("failed", error=problem)
                outcome["error"] = problem
                return outcome
            # an extension's config.yaml is written with its first checkpoint (``_record_checkpoints``): until then
            # latest.pt is the old budget's, and a run killed in between must still read as the old run
            if extended_from is None:
                write_run_config(run, cfg, invocation)
            extension: dict[str, Any] = {} if extended_from is None else {"extended_from": extended_from}
            if cfg.sweep_keys:
                extension["setting"] = setting_of(cfg)
            from capcli import registry

            loaded = registry.provenance(cfg.env.name, cfg.arch.name)  # a plugin's module and version
            run.write_status("running", drop=("traceback", "finished"), started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                             pid=os.getpid(), resumed=resumed, error="", **extension, **versions(),
                             **(invocation or {}), **({"plugins": loaded} if loaded else {}))
            try:
                from capcli import ppo

                result = ppo.train(cfg, run, on_progress=on_progress, should_stop=should_stop,
                                   callbacks=[_record_checkpoints(run, cfg if extended_from is not None else None)])
            except KeyboardInterrupt as err:
                steps = _checkpointed_steps(run)
                run.write_status("interrupted", steps=steps, wall_s=time.time() - started)
                raise TrainInterrupted(steps, getattr(err, "exit_code", 130)) from None
            except Exception as err:  # the run's own failure: record it, let the sweep go on
                tail = traceback.format_exc(limit=8)
                message = f"{type(err).__name__}: {err}"
                if isinstance(err, OSError) and not err.filename:  # a write cut by a full disk names no file
                    message += f" (while training into {run.path})"
                run.write_status("failed", error=message, traceback=tail, wall_s=time.time() - started)
                outcome["error"] = message
                return outcome
            wall = time.time() - started
            if result.stopped:
                steps = result.steps if run.latest_checkpoint.exists() else 0
                note = (f"{stopping.how()} at step {steps:,} (checkpoint written)" if steps else
                        f"{stopping.how()} before its first update (no checkpoint)")
                run.write_status("interrupted", steps=steps, updates=result.updates if steps else 0, wall_s=wall,
                                 error=note)
                outcome.update(status="interrupted", steps=steps, wall_s=wall, error=note)
                return outcome
            if extended_from is not None:
                write_run_config(run, cfg, invocation)  # (written with its checkpoints already; once more, to be sure)
            returned: dict[str, Any] = {"return": result.ep_return_mean}  # a keyword Python reserves
            run.write_status("done", steps=result.steps, updates=result.updates, wall_s=wall,
                             finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), **returned)
            outcome.update(status="done", steps=result.steps, wall_s=wall, **returned)
            return outcome
    except RunLockedError as err:
        outcome.update(status="locked", error=str(err))
        return outcome
    except OSError as err:
        outcome["error"] = f"cannot write the run folder {run.path}: {err.strerror or err}"
        return outcome


def _plugin_changes(record: dict[str, Any], cfg: TrainConfig) -> list[str]:
    from capcli import registry
    from capcli.provenance import plugin_code_changes

    if not record.get("plugins"):  # capcli's own arch and env: its revision, not a plugin's code
        return []
    return plugin_code_changes(record.get("plugins"), registry.provenance(cfg.env.name, cfg.arch.name))


def _plugin_problem(run: RunDir, record: dict[str, Any], cfg: TrainConfig) -> str:
    """The refusal of a run whose plugin's source changed since it was trained (``provenance``), as a changed
    config is refused; with ``--accept-plugin-code`` the run keeps its results and records the code it now stands
    for (and what it was trained with, ``plugins_trained``)."""
    from capcli import registry
    from capcli.provenance import accepting, plugin_code_problem

    if not record.get("plugins"):
        return ""
    current = registry.provenance(cfg.env.name, cfg.arch.name)
    if problem := plugin_code_problem(run.name, record.get("plugins"), current, accepting()):
        return problem
    if _plugin_changes(record, cfg):
        run.write_status(str(record.get("status")), plugins=current,
                         plugins_trained=record.get("plugins_trained") or record.get("plugins"))
    return ""


def _record_checkpoints(run: RunDir, config: TrainConfig | None = None) -> Callback:
    """The trainer's callback that keeps run.json's ``steps`` at what latest.pt holds (what a resume would start
    from, and what ``capcli runs`` shows of a killed run): run.json is orchestration's, never the trainer's.
    Built here, not at import: importing ``capcli.ppo`` loads torch, which ``capcli train --cfg`` never does."""
    from capcli.ppo.callbacks import Callback, TrainInfo

    class RecordCheckpoints(Callback):
        def on_checkpoint(self, info: TrainInfo) -> None:
            if config is not None:  # an extension: its config.yaml goes with its first checkpoint
                write_config(run.path, config)
            run.write_status("running", steps=info.steps, updates=info.updates)

    return RecordCheckpoints()


def _checkpointed_steps(run: RunDir) -> int:
    try:
        steps = run.read_run_json().get("steps", 0)
    except UserError:
        return 0
    return steps if run.latest_checkpoint.exists() else 0


def _launcher_target() -> str:
    try:
        return str(HydraConfig.get().launcher._target_)
    except Exception:
        return ""


def _launcher_is_in_process() -> bool:
    return "BasicLauncher" in _launcher_target()


def train_job(cfg: DictConfig) -> dict[str, Any]:
    """Hydra's task: one combination of the sweep. Never raises for a run's own failure or a full disk.

    SIGTERM (to this process, or to the sweep's parent, which writes the sweep's stop file) stops the run at
    its next update boundary with a checkpoint (``stopping``); a job that starts after it trains nothing. A
    joblib worker also stops when the ``capcli train`` that started it is gone."""
    # as Hydra stored it, unresolved: Hydra assigns the folder's resolved path to this key, so a store path with
    # ${...} in it would be interpolated a second time here (and the result land outside the store)
    runtime = OmegaConf.to_container(HydraConfig.get().runtime, resolve=False)
    result_path = Path(str(runtime["output_dir"] if isinstance(runtime, dict) else "")) / "result.json"
    stop_file = Path(str(HydraConfig.get().sweep.dir)) / stopping.STOP_FILE
    in_worker = "JoblibLauncher" in _launcher_target()
    with stopping.deferred(watch=stop_file, parent=os.getppid() if in_worker else None, keep=in_worker):
        return _train_job(cfg, result_path)


def _train_job(cfg: DictConfig, result_path: Path) -> dict[str, Any]:
    try:
        _load_config_dir_plugins()  # a launcher's worker process has not seen them
        train_cfg = checked_train_config(cfg)  # before any file or lock of the run exists
    except UserError as err:
        return _record_result(result_path, {"run": "?", "status": "failed", "steps": 0, "return": float("nan"),
                                            "wall_s": 0.0, "error": str(err)})
    run = run_dir_for(train_cfg)
    if stopping.requested():
        return _record_result(result_path, {"run": run.name, "path": str(run.path), "status": "not started",
                                            "steps": 0, "return": float("nan"), "wall_s": 0.0,
                                            "error": f"{stopping.how()} before it started"})
    total = int(os.environ.get(JOBS_VARIABLE) or 1)
    index = job_index() if total > 1 else 0
    progress = TrainProgress(run.name, rich=_launcher_is_in_process(), index=index, total=total)
    with progress:
        outcome = progress.finish(train_run(train_cfg, on_progress=progress.update, should_stop=stopping.requested,
                                            invocation=job_invocation()))
    return _record_result(result_path, outcome)


def _load_config_dir_plugins() -> None:
    from capcli import registry

    for entry in HydraConfig.get().searchpath:
        if str(entry).startswith("file://"):
            registry.load_config_dir(str(entry)[len("file://"):])


_IN_PROCESS_RESULTS: list[dict[str, Any]] = []
"""Outcomes of in-process jobs whose result.json could not be written (a full disk)."""


def _record_result(path: Path, outcome: dict[str, Any]) -> dict[str, Any]:
    try:
        atomic_write_json(path, outcome)
    except OSError as err:
        print(f"error: cannot write {path} ({err.strerror or err}); the run's outcome is in the table below "
              "when the job ran in this process", file=sys.stderr)
        _IN_PROCESS_RESULTS.append(outcome)
    return outcome
