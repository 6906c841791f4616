"""One Hydra session per ``capcli train``: the overrides parsed once, each job composed once, Hydra's launcher.

``capcli train`` used to check every job by composing it itself, then hand a swapped ``sys.argv`` to
``hydra.main``, whose sweeper parsed the overrides again, expanded the grid again and composed every job again
(issue 19 §5). Here capcli drives Hydra's own parts instead: ``Session`` parses the overrides once, composes the
master config (the ``hydra`` node: launcher, sweeper, folders) once, and composes each job's config once
(``compose``), which both checks it before anything runs and is the very config the launcher gives the job
(``ComposedOnce``). The job list is capcli's: the grid (``grid``) or, for a search, the trials that
``orchestration.search`` asks Optuna for batch by batch, which no list known up front could hold.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra._internal.config_loader_impl import ConfigLoaderImpl
from hydra._internal.hydra import Hydra
from hydra._internal.utils import create_config_search_path
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.core.plugins import Plugins
from hydra.core.utils import JobReturn, run_job
from hydra.errors import HydraException
from hydra.types import HydraContext, RunMode
from omegaconf import DictConfig, OmegaConf, open_dict, read_write
from omegaconf.errors import OmegaConfBaseException

from capcli import stopping
from capcli.errors import UserError
from capcli.orchestration.config import _user_dirs, checked_train_config, conf_dir, describe_config_error
from capcli.orchestration.run import _IN_PROCESS_RESULTS
from capcli.schema import TrainConfig

CONFIG_NAME = "config"


class ComposedOnce(ConfigLoaderImpl):
    """Hydra's config loader, except that a job capcli has composed already is handed over as composed.

    Every launcher asks ``load_sweep_config(master, overrides)`` for each job: the basic launcher and capcli's Ray
    launcher in this process, which gets each config as capcli composed it (``pop``: given once). Joblib and
    submitit ask in the worker they pickle this loader to, and the pickle leaves the configs out
    (``__getstate__``): every task would otherwise carry every job's config, O(jobs²) for a large sweep, so such
    a worker composes its own job from the same overrides, as Hydra always does there."""

    def __init__(self, config_search_path: Any) -> None:
        super().__init__(config_search_path=config_search_path)
        self.composed: dict[tuple[str, ...], DictConfig] = {}

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "composed": {}}

    def load_sweep_config(self, master_config: DictConfig, sweep_overrides: list[str]) -> DictConfig:
        cfg = self.composed.pop(tuple(sweep_overrides), None)
        return cfg if cfg is not None else super().load_sweep_config(master_config, sweep_overrides)


def parse(overrides: Sequence[str]) -> list[Override]:
    """The overrides, parsed (the only time capcli parses them); a syntax error is a ``UserError``."""
    try:
        return OverridesParser.create().parse_overrides(list(overrides))
    except HydraException as err:
        raise UserError(describe_config_error(err)) from None


def grid(task: Sequence[Override]) -> list[list[str]]:
    """Every job of the sweep the task overrides spell (comma lists, ``range()``, ``choice()``): Hydra's basic
    sweeper's own expansion, so a job's overrides read exactly as Hydra would have made them."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper

    try:
        (jobs,) = BasicSweeper.split_arguments(list(task), None)
    except HydraException as err:  # interval() needs a search: hydra/sweeper=optuna
        raise UserError(f"{err}; interval() is a search space: add hydra/sweeper=optuna (capcli[tune])") from None
    return jobs


@dataclass
class Session:
    """The Hydra of one ``capcli train``: the config loader, the master config and the task function."""

    app: Hydra
    loader: ComposedOnce
    master: DictConfig
    task_function: Any
    user_dirs: list[Path] = field(default_factory=list)

    @property
    def sweeper_target(self) -> str:
        return str(OmegaConf.select(self.master, "hydra.sweeper._target_", default="") or "")

    def place(self, hydra_dir: Path) -> None:
        """Put Hydra's folders (run and sweep) in ``hydra_dir``, for every job composed from now on: set on the
        master and added to its Hydra overrides, which Hydra applies to each job's config."""
        from capcli.orchestration.output_keys import hydra_quoted, omegaconf_escaped

        folders = [f"hydra.run.dir={hydra_quoted(str(hydra_dir))}", f"hydra.sweep.dir={hydra_quoted(str(hydra_dir))}"]
        with open_dict(self.master.hydra), read_write(self.master.hydra):
            self.master.hydra.run.dir = omegaconf_escaped(str(hydra_dir))
            self.master.hydra.sweep.dir = omegaconf_escaped(str(hydra_dir))
            self.master.hydra.overrides.hydra = [*self.master.hydra.overrides.hydra, *folders]

    def set_job_env(self, name: str, value: str) -> None:
        """``name=value`` in each job's environment, under every launcher alike: Hydra's ``hydra.job.env_set``
        travels with the job's config into a joblib, Slurm or Ray worker (the jobs composed already get it too)."""
        from capcli.orchestration.output_keys import hydra_quoted, omegaconf_escaped

        for cfg in [self.master, *self.loader.composed.values()]:
            with open_dict(cfg.hydra), read_write(cfg.hydra):
                cfg.hydra.job.env_set[name] = omegaconf_escaped(value)
                # the list as stored, unresolved: reading its items would interpolate a ${...} in a store path
                # within hydra.run.dir's override, and the jobs would then write outside the store
                kept = OmegaConf.to_container(cfg.hydra.overrides.hydra, resolve=False)
                cfg.hydra.overrides.hydra = [*(kept if isinstance(kept, list) else []),
                                             f"++hydra.job.env_set.{name}={hydra_quoted(value)}"]

    def compose(self, job: Sequence[str]) -> TrainConfig:
        """Compose one job (``UserError`` naming a bad override), keep its config for the launcher, return it typed."""
        try:
            cfg = self.loader.load_sweep_config(self.master, list(job))
        except (HydraException, OmegaConfBaseException) as err:
            raise UserError(describe_config_error(err, self.user_dirs)) from None
        typed = checked_train_config(cfg)
        self.loader.composed[tuple(job)] = cfg
        return typed

    def launch(self, jobs: Sequence[Sequence[str]], first_index: int = 0) -> Sequence[JobReturn]:
        """Run ``jobs`` through the configured launcher (``hydra/launcher=...``), in parallel where it runs so."""
        from hydra.core.utils import setup_globals

        setup_globals()
        context = HydraContext(config_loader=self.loader, callbacks=_callbacks(self.master))
        try:
            launcher = Plugins.instance().instantiate_launcher(
                hydra_context=context, task_function=self.task_function, config=self.master)
        except (HydraException, ImportError, ModuleNotFoundError) as err:
            raise UserError(f"Hydra could not start the launcher ({err}); no run was started") from None
        return launcher.launch([list(j) for j in jobs], initial_job_idx=first_index)

    def run_one(self, job: Sequence[str]) -> JobReturn:
        """One job in this process, in ``hydra.run.dir`` (``capcli train`` without -m and without a sweep)."""
        cfg = self.loader.load_sweep_config(self.master, list(job))
        with open_dict(cfg.hydra), read_write(cfg.hydra):
            cfg.hydra.mode = RunMode.RUN
        return run_job(hydra_context=HydraContext(config_loader=self.loader, callbacks=_callbacks(cfg)),
                       task_function=self.task_function, config=cfg, job_dir_key="hydra.run.dir",
                       job_subdir_key=None)

    def show(self, overrides: Sequence[str], what: str) -> None:
        """``capcli train --cfg job|hydra|all``: the composed config as Hydra prints it (the job's resolved)."""
        if what != "job":  # Hydra's default (outputs/${now:...}) is not where a run of capcli writes: say where it does
            print("# capcli writes each run to STORE/<experiment>/<env>/<arch>/seed_<k> and Hydra's job folders to\n"
                  "# STORE/.hydra/<time>_<pid>_<token> (hydra.run.dir, hydra.sweep.dir); STORE: --store or store.root")
            folder = "'${store.root}/.hydra/<time>_<pid>_<token>'"
            overrides = [*overrides, f"hydra.run.dir={folder}", f"hydra.sweep.dir={folder}"]
        try:
            self.app.show_cfg(config_name=CONFIG_NAME, overrides=list(overrides), cfg_type=what, package=None,
                              resolve=what == "job")
        except (HydraException, OmegaConfBaseException) as err:
            raise UserError(describe_config_error(err, self.user_dirs)) from None


def _callbacks(cfg: DictConfig) -> Any:
    from hydra._internal.callbacks import Callbacks

    return Callbacks(cfg)


@contextmanager
def session(overrides: Sequence[str], task_function: Any, compose_master: bool = True) -> Iterator[Session]:
    """A ``Session`` for ``overrides`` (all of them: the task's and Hydra's own). Hydra's global state is cleared
    on the way out, so ``config.compose`` works after it. ``compose_master=False`` for ``show`` alone."""
    loader = ComposedOnce(create_config_search_path(str(conf_dir())))
    GlobalHydra.instance().clear()
    app = Hydra(task_name="train", config_loader=loader)
    GlobalHydra.instance().initialize(app)
    try:
        master = OmegaConf.create({})
        if compose_master:
            try:
                master = app.compose_config(config_name=CONFIG_NAME, overrides=list(overrides),
                                            run_mode=RunMode.MULTIRUN, with_log_configuration=True)
            except (HydraException, OmegaConfBaseException) as err:
                raise UserError(describe_config_error(err, _user_dirs(overrides))) from None
        yield Session(app, loader, master, task_function, _user_dirs(overrides))
    finally:
        GlobalHydra.instance().clear()


def probe(jobs: Sequence[TrainConfig]) -> None:
    """Build every (env, arch) of the sweep once and check its shapes (``policies.probe``), so a broken plugin
    fails here, before a run folder exists."""
    if not jobs:
        return  # nothing to train (a re-run of a finished sweep): not even torch is imported
    from capcli.policies.probe import probe

    seen = set()
    for job in jobs:
        key = (repr(job.env), repr(job.arch))
        if key not in seen:
            seen.add(key)
            probe(job.env, job.arch)


def _check_store(root: str) -> None:
    path = Path(root)
    if path.exists() and not path.is_dir():
        raise UserError(f"store.root={root} is a file; point store.root at a folder (default: runs)")
    if (path / ".hydra").is_symlink():
        raise UserError(f"{path / '.hydra'} is a symbolic link (to {os.readlink(path / '.hydra')}): capcli writes "
                        f"only inside the store {root}; replace it with a real folder (or remove it)")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise UserError(
            f"store.root={root} is not writable ({err.strerror or err}); choose another with store.root=PATH"
        ) from None


def launch_jobs(hydra: Any, jobs: Sequence[Sequence[str]], multirun: bool = True, first_index: int = 0) -> int:
    """Run the jobs (one in this process without a sweep); 1 when the launcher itself failed after starting."""
    try:
        if not multirun and len(jobs) == 1:
            hydra.run_one(jobs[0])
        else:
            hydra.launch(jobs, first_index)
    except UserError:
        raise
    except Exception as err:  # a launcher's own failure (a lost worker): what did finish is still reported
        print(f"error: the launcher failed: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    return 0


def finish(hydra_dir: Path, expected: int, code: int = 0, known: Sequence[dict[str, Any]] = ()) -> int:
    """Gather the jobs' outcomes (their result.json, and ``known``: those decided without launching a job) into
    the sweep table; returns the exit code. Raises ``stopping.Terminated`` when a run was left interrupted or the
    sweep was stopped."""
    from capcli.orchestration.progress import print_sweep_table

    outcomes = [*known, *(_read_json(p) for p in sorted(hydra_dir.glob("**/result.json"))), *_IN_PROCESS_RESULTS]
    missing = expected - len(outcomes)
    if any(o.get("status") in ("interrupted", "not started") for o in outcomes) or (
            stopping.received() and (missing or not outcomes)):
        raise stopping.Terminated(_stopped_line(outcomes, missing), stopping.exit_code())
    if code and not outcomes:
        raise UserError("Hydra could not launch the jobs (its message is above); no run was started")
    print_sweep_table(outcomes, missing=missing)
    failed = [o for o in outcomes if o.get("status") in ("failed", "locked")]
    return 1 if failed or missing or code else 0


def hydra_dir_for(root: str) -> Path:
    """Where this invocation's Hydra job folders go (``STORE/.hydra/<time>_<pid>_<token>``); made by
    ``open_folder`` once the jobs are composed, so a refused command leaves nothing behind."""
    import secrets

    return Path(root) / ".hydra" / f"{time.strftime('%Y-%m-%d_%H-%M-%S')}_{os.getpid()}_{secrets.token_hex(3)}"


def open_folder(hydra_dir: Path) -> None:
    """Check the store (``_check_store``) and make this invocation's Hydra folder in it."""
    _check_store(str(hydra_dir.parent.parent))
    hydra_dir.mkdir(parents=True)


def _stopped_line(outcomes: list[dict[str, Any]], missing: int) -> str:
    """The one line ``capcli train`` ends with after SIGTERM or Ctrl-C: what each run was left at."""
    def at(o: dict[str, Any]) -> str:
        steps = int(o.get("steps") or 0)
        return f"{o.get('run')} at step {steps:,}" if steps else f"{o.get('run')} before its first checkpoint"

    interrupted = [at(o) for o in outcomes if o.get("status") == "interrupted"]
    how = stopping.how() if stopping.received() else "stopped by SIGTERM"  # a job got it, not this process
    if len(interrupted) == 1 and len(outcomes) == 1 and not missing and how == "interrupted":
        return f"interrupted at step {int(outcomes[0].get('steps') or 0)}; run the same command again to resume"
    parts = []
    if len(interrupted) == 1 and len(outcomes) == 1:
        parts.append(f"{interrupted[0]} (status interrupted)")
    elif interrupted:
        shown = ", ".join(interrupted[:4]) + (f" and {len(interrupted) - 4} more" if len(interrupted) > 4 else "")
        parts.append(f"{len(interrupted)} run(s) left interrupted ({shown})")
    for status in ("not started", "done", "skipped", "failed", "locked"):
        if count := sum(o.get("status") == status for o in outcomes):
            parts.append(f"{count} {status}")
    if missing:
        parts.append(f"{missing} without a result")
    return f"{how}: {'; '.join(parts) or 'no run started'}; run the same command again to resume"


def _read_json(path: Path) -> dict[str, Any]:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {"run": str(path.parent), "status": "failed", "error": "unreadable result.json"}
