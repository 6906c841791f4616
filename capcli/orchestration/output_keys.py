"""The Hydra keys that would move what a job writes out of the store, refused before anything runs (issue 29 §3, §5).

capcli places Hydra's folders itself (``launch.Session.place``: ``STORE/.hydra/<invocation>/``) and writes each run
to its folder of the store; Hydra's own output keys would put its config copies, a job's working folder, its logs
or its result.json elsewhere: another run's config.yaml, a folder the docs call safe to delete, outside the store.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import TYPE_CHECKING

from capcli.errors import UserError

if TYPE_CHECKING:  # the CLI imports hydra_quoted before any command runs: Hydra is loaded only when checking
    from hydra.core.override_parser.types import Override
    from omegaconf import DictConfig

    from capcli.schema import TrainConfig

MOVES_OUTPUT = ("hydra.run", "hydra.sweep", "hydra.output_subdir", "hydra.job.chdir", "hydra.job.name",
                "hydra.runtime", "hydra.job_logging", "hydra.hydra_logging", "hydra.launcher.submitit_folder")
"""Key prefixes (a key or anything below it) that decide where Hydra writes. Choosing a group
(``hydra/launcher=joblib``, ``hydra/job_logging=none``) moves nothing and stays allowed."""

_DEFAULTS = {"hydra.output_subdir": None, "hydra.job.chdir": False, "hydra.sweep.subdir": "job_${hydra.job.num}"}
"""What conf/config.yaml sets these to; a --config-dir file that changes one moves output as an override would."""


def _where(root: str) -> str:
    return (f"capcli writes each run to {root}/<experiment>/<env>/<arch>/seed_<k> and Hydra's job folders to "
            f"{root}/.hydra/ (the store: --store or store.root)")


def check_output_keys(parsed: Sequence[Override], master: DictConfig) -> None:
    """``UserError`` naming the first override (or composed value) that would move Hydra's output."""
    from omegaconf import OmegaConf

    root = str(OmegaConf.select(master, "store.root", default="runs"))
    for override in parsed:
        key = override.get_key_element().lstrip("+~")
        if key == "store.root" and override.is_sweep_override():
            raise UserError(f"{override.input_line} sweeps over the store; one train writes into one store: give "
                            "store.root=PATH once (or --store PATH, which is read as a path, commas and all)")
        if "/" not in key and any(key == k or key.startswith(k + ".") for k in MOVES_OUTPUT):
            raise UserError(f"{override.input_line} would move what Hydra writes, and is not allowed: {_where(root)}; "
                            "drop it")
    raw = OmegaConf.to_container(master.hydra, resolve=False) if "hydra" in master else {}
    for key, default in _DEFAULTS.items():
        node: object = {"hydra": raw}
        for part in key.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node != default and not (default is False and node is None):
            raise UserError(f"{key}={node} (from a config file) would move what Hydra writes, and is not allowed: "
                            f"{_where(root)}; remove it from the file")


def omegaconf_escaped(text: str) -> str:
    """``text`` as an OmegaConf string value that reads back as exactly ``text`` (``${`` is not interpolated)."""
    return re.sub(r"(\\*)\$\{", lambda m: m.group(1) * 2 + "\\${", text)


def hydra_quoted(text: str) -> str:
    """``text`` as a Hydra override value that reads back as exactly ``text``: single-quoted, so a comma, ``=``,
    brackets or quotes are no syntax (``a,b`` is not a sweep), with ``${`` escaped so it is not interpolated."""
    value = re.sub(r"(\\*)('|$)", lambda m: m.group(1) * 2 + ("\\'" if m.group(2) else ""), omegaconf_escaped(text))
    return f"'{value}'"


NAME_MAX = 255
"""Bytes in one folder name on the file systems a store lives on (ext4, xfs, NFS, tmpfs)."""


def check_folder_lengths(cfg: TrainConfig) -> None:
    """``UserError`` when a name that becomes a store folder is longer than a folder name may be: the job would
    die at its first mkdir, and a re-run could not help (issue 29 §17)."""
    for key, value in (("experiment.name", cfg.experiment.name), ("env.name", cfg.env.name),
                       ("arch.name", cfg.arch.name)):
        size = len(str(value).encode("utf-8"))
        if size > NAME_MAX:
            raise UserError(f"{key} is {size} bytes long, and it names a folder of the store, which may be at most "
                            f"{NAME_MAX}; give a shorter {key}")
