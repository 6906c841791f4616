"""``capcli train``: Hydra composes and launches the jobs; each job trains one run into the store.

Hydra owns composition, sweeps and launchers (basic, joblib, submitit); ``train_job`` is the
task it runs once per combination. A job never raises: it records its outcome in run.json
and in a small ``result.json`` in its Hydra job folder, which the CLI gathers into the sweep
table. Hydra's folders live under ``STORE/.hydra/`` so they stay out of the user's way.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from capcli.errors import UserError
from capcli.orchestration.config import checked_train_config, compose, conf_dir, describe_config_error
from capcli.orchestration.progress import TrainProgress
from capcli.orchestration.schema import TrainConfig
from capcli.provenance import versions
from capcli.store.atomic import atomic_write_json
from capcli.store.runs import CorruptRunError, RunDir, RunLockedError, write_config

# Keys that may differ between two invocations of the same run without changing its result.
_INCIDENTAL_KEYS = ("force", "store", "device", "torch_threads")


def run_dir_for(cfg: TrainConfig) -> RunDir:
    return RunDir.of(cfg.store.root, cfg.experiment.name, cfg.env.name, cfg.arch.name, cfg.seed)


def _config_diff(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    diffs = []
    for key in sorted(set(old) | set(new)):
        if not prefix and key in _INCIDENTAL_KEYS:
            continue
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += _config_diff(a, b, f"{prefix}{key}.")
        elif a != b:
            diffs.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return diffs


def _clear_run(run: RunDir) -> None:
    import shutil

    for sub in (run.checkpoints_dir, run.train_dir, run.eval_dir):
        shutil.rmtree(sub, ignore_errors=True)
    for f in (run.run_json_path, run.config_path):
        f.unlink(missing_ok=True)


class TrainInterrupted(KeyboardInterrupt):
    """Ctrl-C during training: the run is left resumable at its last checkpoint (``steps``)."""

    def __init__(self, steps: int):
        super().__init__(f"interrupted at step {steps}; run the same command again to resume")
        self.steps = steps


def train_run(cfg: TrainConfig, on_progress: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Train (or skip, or resume) one run; returns its outcome row. Never raises for a run's own failure."""
    run = run_dir_for(cfg)
    outcome: dict[str, Any] = {"run": run.name, "path": str(run.path), "status": "failed", "steps": 0,
                               "return": float("nan"), "wall_s": 0.0, "error": ""}
    started = time.time()
    try:
        with run.lock():
            try:
                record = run.read_run_json()
            except CorruptRunError as err:
                if not cfg.force:
                    outcome["error"] = str(err)
                    return outcome
                record = {}
            if cfg.force:
                _clear_run(run)
                record = {}
            new_config = asdict(cfg)
            if (record and record.get("status") != "done" and not run.latest_checkpoint.exists()
                    and run.config_path.exists() and _config_diff(run.config(), new_config)):
                _clear_run(run)  # a run that failed before its first checkpoint holds nothing to keep
                record = {}
            if record and run.config_path.exists():
                diffs = _config_diff(run.config(), new_config)
                if diffs:
                    outcome["error"] = (f"this run exists with a different config ({'; '.join(diffs[:4])}); "
                                        "retrain it with --force or use another experiment name")
                    return outcome
            if record.get("status") == "done" and (problem := run.checkpoint_problem()):
                outcome["error"] = problem
                return outcome
            if record.get("status") == "done":
                outcome.update(status="skipped", steps=record.get("steps", 0),
                               error="already done", **{"return": record.get("return", float("nan"))})
                return outcome
            resumed = run.latest_checkpoint.exists()
            if resumed and (problem := _unreadable_checkpoint(run.latest_checkpoint)):
                run.write_status("failed", error=problem)
                outcome["error"] = problem
                return outcome
            write_config(run.path, cfg)
            run.write_status("running", drop=("traceback", "finished"), started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                             pid=os.getpid(), resumed=resumed, error="", **versions())
            try:
                from capcli import ppo

                result = ppo.train(cfg, run, on_progress=on_progress)
            except KeyboardInterrupt:
                steps = _checkpointed_steps(run)
                run.write_status("interrupted", steps=steps, wall_s=time.time() - started)
                raise TrainInterrupted(steps) from None
            except Exception as err:  # the run's own failure: record it, let the sweep go on
                tail = traceback.format_exc(limit=8)
                message = f"{type(err).__name__}: {err}"
                run.write_status("failed", error=message, traceback=tail, wall_s=time.time() - started)
                outcome["error"] = message
                return outcome
            wall = time.time() - started
            run.write_status("done", steps=result.steps, updates=result.updates, wall_s=wall,
                             finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), **{"return": result.ep_return_mean})
            outcome.update(status="done", steps=result.steps, wall_s=wall, **{"return": result.ep_return_mean})
            return outcome
    except RunLockedError as err:
        outcome.update(status="locked", error=str(err))
        return outcome
    except OSError as err:
        outcome["error"] = f"cannot write the run folder {run.path}: {err.strerror or err}"
        return outcome


def _checkpointed_steps(run: RunDir) -> int:
    try:
        steps = run.read_run_json().get("steps", 0)
    except UserError:
        return 0
    return steps if run.latest_checkpoint.exists() else 0


def _unreadable_checkpoint(path: Path) -> str:
    """'' if ``path`` matches its checksum and loads as a state dict, else why not (the run is failed, never
    silently retrained)."""
    import torch

    from capcli.store.checksum import checkpoint_problem

    if problem := checkpoint_problem(path):
        return problem
    try:
        torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:
        return (f"checkpoint {path} cannot be read ({type(err).__name__}: {str(err)[:120]}); delete it to "
                "restart the run from scratch, or retrain with --force")
    return ""


def _launcher_is_in_process() -> bool:
    try:
        return "BasicLauncher" in str(HydraConfig.get().launcher._target_)
    except Exception:
        return False


@hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
def train_job(cfg: DictConfig) -> dict[str, Any]:
    """Hydra's task: one combination of the sweep. Never raises for a run's own failure or a full disk."""
    result_path = Path(HydraConfig.get().runtime.output_dir) / "result.json"
    try:
        train_cfg = checked_train_config(cfg)  # before any file or lock of the run exists
    except UserError as err:
        return _record_result(result_path, {"run": "?", "status": "failed", "steps": 0, "return": float("nan"),
                                            "wall_s": 0.0, "error": str(err)})
    if train_cfg.torch_threads > 0:
        import torch

        torch.set_num_threads(train_cfg.torch_threads)
    run = run_dir_for(train_cfg)
    progress = TrainProgress(run.name, rich=_launcher_is_in_process())
    with progress:
        outcome = progress.finish(train_run(train_cfg, on_progress=progress.update))
    return _record_result(result_path, outcome)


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


def _is_sweep(overrides: Sequence[str]) -> bool:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(list(overrides))
    return any(o.is_sweep_override() for o in parsed)


def _validate(overrides: Sequence[str]) -> list[TrainConfig]:
    """Compose every job of the sweep before launching any, so a bad override fails at once."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except HydraException as err:
        raise UserError(describe_config_error(err)) from None
    grid: list[list[str]] = [[]]
    for override in parsed:
        key = override.get_key_element()
        values = (
            list(override.sweep_string_iterator())
            if override.is_sweep_override()
            else [override.get_value_element_as_str()]
        )
        grid = [job + [f"{key}={v}"] for job in grid for v in values]
    return [compose(job) for job in grid]


def _check_store(root: str) -> None:
    path = Path(root)
    if path.exists() and not path.is_dir():
        raise UserError(f"store.root={root} is a file; point store.root at a folder (default: runs)")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise UserError(
            f"store.root={root} is not writable ({err.strerror or err}); choose another with store.root=PATH"
        ) from None


def train_command(overrides: Sequence[str], multirun: bool, force: bool, cfg_only: str | None = None) -> int:
    """What ``capcli train`` does; returns the exit code."""
    from capcli.orchestration.progress import print_sweep_table

    overrides = list(overrides)
    if cfg_only is not None and cfg_only not in ("job", "hydra", "all"):
        raise UserError(f"--cfg must be job, hydra or all, got {cfg_only!r}")
    if cfg_only:
        # the job's own config resolves alone (e.g. experiment=paper's per-env budget); Hydra's
        # node refers to keys outside itself, so it is shown as written
        argv = overrides + ["--cfg", cfg_only] + (["--resolve"] if cfg_only == "job" else [])
        return _call_hydra(argv)
    from capcli.launchers.checks import check_launcher

    check_launcher(overrides)  # Slurm or Ray asked for but not installed or not reachable: one message
    jobs = _validate(overrides)
    multirun = multirun or _is_sweep(overrides)
    _check_store(jobs[0].store.root)
    hydra_root = Path(jobs[0].store.root) / ".hydra"
    hydra_root.mkdir(parents=True, exist_ok=True)
    hydra_dir = Path(tempfile.mkdtemp(prefix=time.strftime("%Y-%m-%d_%H-%M-%S_"), dir=hydra_root))
    argv = overrides + [f"hydra.run.dir={hydra_dir}", f"hydra.sweep.dir={hydra_dir}"]
    if force:
        argv.append("force=true")
    if multirun:
        argv.insert(0, "--multirun")
    _IN_PROCESS_RESULTS.clear()
    code = _call_hydra(argv)
    outcomes = [_read_json(p) for p in sorted(hydra_dir.glob("**/result.json"))] + _IN_PROCESS_RESULTS
    if code and not outcomes:
        raise UserError("Hydra could not launch the jobs (its message is above); no run was started")
    missing = len(jobs) - len(outcomes)
    print_sweep_table(outcomes, missing=missing)
    failed = [o for o in outcomes if o.get("status") in ("failed", "locked")]
    return 1 if failed or missing or code else 0


def _read_json(path: Path) -> dict[str, Any]:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {"run": str(path.parent), "status": "failed", "error": "unreadable result.json"}


def _call_hydra(argv: list[str]) -> int:
    saved = sys.argv
    sys.argv = ["capcli train", *argv]
    try:
        train_job()
    except SystemExit as exit_:
        return int(exit_.code or 0)
    finally:
        sys.argv = saved
    return 0
