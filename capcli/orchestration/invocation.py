"""What made a job, recorded with its run: the ``capcli train`` command line and the job's own overrides (run.json,
and ``.hydra/overrides.yaml`` beside config.yaml where a Hydra user looks), and its place in the sweep."""

from __future__ import annotations

import os
from typing import Any

from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from capcli.schema import TrainConfig
from capcli.store.atomic import atomic_write_text
from capcli.store.runs import RunDir, write_config

COMMAND_VARIABLE = "CAPCLI_COMMAND"
"""The environment variable that hands a job the ``capcli train`` command line that launched it."""
JOBS_VARIABLE = "CAPCLI_JOBS"
"""... and how many runs the sweep trains (its progress says run k of N)."""


def job_invocation() -> dict[str, Any]:
    """What made this job: the command line and the job's own overrides, as Hydra's ``overrides.yaml`` holds them."""
    overrides = [str(o) for o in HydraConfig.get().overrides.task]
    return {"command": decoded_command(os.environ.get(COMMAND_VARIABLE, "")), "overrides": overrides}


def write_run_config(run: RunDir, cfg: TrainConfig, invocation: dict[str, Any] | None) -> None:
    """config.yaml, and beside it ``.hydra/overrides.yaml`` where a Hydra user looks for what made a run."""
    write_config(run.path, cfg)
    if invocation is not None:
        (run.path / ".hydra").mkdir(exist_ok=True)
        atomic_write_text(run.path / ".hydra" / "overrides.yaml",
                          OmegaConf.to_yaml(OmegaConf.create(list(invocation["overrides"]))))


def job_index() -> int:
    """Hydra's number of this job in its sweep (0-based); 0 for a single run, which Hydra does not number."""
    try:
        return int(HydraConfig.get().job.num)
    except (OmegaConfBaseException, TypeError, ValueError):
        return 0


def encoded_command(command: str) -> str:
    """The command line as it travels in a Hydra override: URL-safe base64, so that no character of a store path
    (quotes, ``=``, ``,``, ``${...}``) is parsed or interpolated by Hydra on its way to the job."""
    import base64

    return base64.urlsafe_b64encode(command.encode("utf-8", "surrogateescape")).decode("ascii")


def decoded_command(value: str) -> str:
    import base64
    import binascii

    try:
        return base64.urlsafe_b64decode(value.encode("ascii")).decode("utf-8", "surrogateescape")
    except (binascii.Error, ValueError):
        return value  # set by hand, not by capcli train: as it is
