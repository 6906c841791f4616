"""A small Hydra launcher that runs each job of a sweep as a Ray task (``hydra/launcher=capcli_ray``).

It does what the published hydra-ray-launcher's ``ray`` launcher does, with Ray's own API
(``ray.init`` + ``ray.remote`` tasks + ``ray.get``): Ray schedules the tasks on its cluster,
capcli schedules nothing. Differences that make it work with a current Ray (see docs/cluster.md):

* it never passes ``object_store_memory`` to ``ray.init`` when connecting to an existing
  cluster (Ray 2.x refuses that; hydra-ray-launcher 1.2.2 always sets it);
* each task runs in the driver's working directory when that folder exists on the worker's
  node (a shared file system), so relative paths mean the same as with the basic launcher;
* no cloudpickle<3 pin, no boto3: Ray pickles the task with its own cloudpickle.

Every node needs capcli installed (the same version) and the store on a shared file system.
Hydra finds this launcher through ``hydra_plugins/capcli_ray_launcher``; ``ray`` is imported
only when a sweep is launched, never at Hydra's plugin scan.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from hydra.core.singleton import Singleton
from hydra.core.utils import JobReturn, configure_log, filter_overrides, run_job, setup_globals
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict

log = logging.getLogger(__name__)


@dataclass
class CapcliRayLauncherConf:
    # Hydra instantiates launchers only from the hydra_plugins package
    _target_: str = "hydra_plugins.capcli_ray_launcher.capcli_ray_launcher.CapcliRayLauncher"
    address: Optional[str] = "auto"
    """Ray cluster to join: ``auto`` (the one ``ray start --head`` started here, or RAY_ADDRESS),
    ``host:port``, ``ray://host:10001``, or null to start a private local Ray for this sweep."""
    init: dict[str, Any] = field(default_factory=dict)
    """More keyword arguments for ``ray.init`` (e.g. ``runtime_env``, ``namespace``)."""
    remote: dict[str, Any] = field(default_factory=lambda: {"num_cpus": 1})
    """Options of each job's Ray task (``ray.remote``): num_cpus, num_gpus, resources, max_retries..."""
    chdir: bool = True
    """Run each job in the driver's working directory when it exists on the worker's node."""


def _run_job_on_worker(hydra_context: HydraContext, sweep_config: DictConfig, task_function: TaskFunction,
                       singleton_state: dict[Any, Any], cwd: str | None) -> JobReturn:
    from hydra.core.hydra_config import HydraConfig

    if cwd and os.path.isdir(cwd):
        os.chdir(cwd)
    setup_globals()
    Singleton.set_state(singleton_state)
    HydraConfig.instance().set_config(sweep_config)
    return run_job(hydra_context=hydra_context, task_function=task_function, config=sweep_config,
                   job_dir_key="hydra.sweep.dir", job_subdir_key="hydra.sweep.subdir")


class RayTaskLauncher(Launcher):
    """The launcher; Hydra sees it as ``hydra_plugins.capcli_ray_launcher...CapcliRayLauncher``."""

    def __init__(self, address: Optional[str] = "auto", init: Optional[dict] = None,
                 remote: Optional[dict] = None, chdir: bool = True) -> None:
        self.address = address
        self.init = dict(init or {})
        self.remote = dict(remote or {})
        self.chdir = chdir
        self.config: Optional[DictConfig] = None
        self.hydra_context: Optional[HydraContext] = None
        self.task_function: Optional[TaskFunction] = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.config = config
        self.hydra_context = hydra_context
        self.task_function = task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        import ray

        assert self.config is not None and self.hydra_context is not None and self.task_function is not None
        setup_globals()
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        init = {k: (OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v)
                for k, v in self.init.items()}
        started_here = not ray.is_initialized()
        if started_here:
            ray.init(address=self.address, **init)
        remote = {k: (OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v)
                  for k, v in self.remote.items()}
        task = ray.remote(_run_job_on_worker).options(**remote) if remote else ray.remote(_run_job_on_worker)
        log.info(f"capcli Ray launcher: {len(job_overrides)} job(s) on {ray.get_runtime_context().gcs_address}, "
                 f"sweep dir {sweep_dir}")
        cwd = os.getcwd() if self.chdir else None
        refs = []
        try:
            for offset, overrides in enumerate(job_overrides):
                idx = initial_job_idx + offset
                log.info(f"\t#{idx} : {' '.join(filter_overrides(overrides))}")
                sweep_config = self.hydra_context.config_loader.load_sweep_config(self.config, list(overrides))
                with open_dict(sweep_config):
                    sweep_config.hydra.job.id = f"ray_{idx}"
                    sweep_config.hydra.job.num = idx
                refs.append(task.remote(self.hydra_context, sweep_config, self.task_function,
                                        Singleton.get_state(), cwd))
            return ray.get(refs)
        finally:
            if started_here:
                ray.shutdown()
