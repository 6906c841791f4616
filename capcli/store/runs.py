"""Run folders of the result store: layout, status, config snapshot, and a per-run lock.

``STORE/<experiment>/<env>/<arch>/seed_<k>/`` holds everything of one run (docs/architecture.md,
"The result store"). ``RunDir`` is the only code that spells this layout; the names of the
training log's columns that the report reads are defined here too.
The lock is an ``fcntl.flock`` on ``.lock``: the kernel drops it when its process dies, so a
killed trainer never leaves a lock that blocks the next one.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capcli.errors import UserError
from capcli.store.atomic import atomic_write_json, atomic_write_text

STATUSES = ("running", "interrupted", "done", "failed", "corrupt", "missing")


class RunLockedError(UserError):
    """Another live process holds this run."""


class CorruptRunError(UserError):
    """run.json exists but cannot be read."""


PROGRESS_CSV = "progress.csv"
"""The training log in ``train/`` (SB3's CSV writer), one row per logged update."""
STEP_KEY = "time/total_timesteps"
"""Log column: env steps done."""
RETURN_KEY = "rollout/ep_return_mean"
"""Log column: mean team return of the episodes finished in the update's rollout."""
EPISODE_KEYS = {"return": RETURN_KEY, "length": "rollout/ep_len_mean", "episodes": "rollout/episodes"}
"""Log columns of the episode statistics; any other metric ``m`` is logged as ``rollout/m_mean``."""


@dataclass(frozen=True)
class RunDir:
    path: Path

    @classmethod
    def of(cls, root: str | Path, experiment: str, env: str, arch: str, seed: int) -> RunDir:
        """The run folder of (experiment, env, arch, seed) under the store ``root``."""
        return cls(Path(root) / experiment / env / arch / f"seed_{seed}")

    # --- identity, from the layout ---------------------------------------------------
    @property
    def experiment(self) -> str:
        return self.path.parts[-4]

    @property
    def env(self) -> str:
        return self.path.parts[-3]

    @property
    def arch(self) -> str:
        return self.path.parts[-2]

    @property
    def seed(self) -> int:
        return int(self.path.name.removeprefix("seed_"))

    @property
    def name(self) -> str:
        return f"{self.experiment}/{self.env}/{self.arch}/seed_{self.seed}"

    # --- files -----------------------------------------------------------------------
    @property
    def config_path(self) -> Path:
        return self.path / "config.yaml"

    @property
    def run_json_path(self) -> Path:
        return self.path / "run.json"

    @property
    def checkpoints_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def latest_checkpoint(self) -> Path:
        return self.checkpoints_dir / "latest.pt"

    @property
    def final_checkpoint(self) -> Path:
        return self.checkpoints_dir / "final.pt"

    @property
    def train_dir(self) -> Path:
        return self.path / "train"

    @property
    def eval_dir(self) -> Path:
        return self.path / "eval"

    @property
    def progress_csv(self) -> Path:
        return self.train_dir / PROGRESS_CSV

    def eval_path(self, split: str) -> Path:
        return self.eval_dir / f"{split}.mcap"

    @property
    def lock_path(self) -> Path:
        return self.path / ".lock"

    # --- status ----------------------------------------------------------------------
    def read_run_json(self) -> dict[str, Any]:
        """The run record; ``{}`` when there is none. Raises ``CorruptRunError`` when unreadable."""
        try:
            text = self.run_json_path.read_text()
        except FileNotFoundError:
            return {}
        try:
            record = json.loads(text)
        except json.JSONDecodeError as err:
            raise CorruptRunError(
                f"{self.run_json_path} is not valid JSON ({err.msg} at line {err.lineno}); "
                "fix or delete it, or retrain the run with --force"
            ) from None
        if not isinstance(record, dict) or "status" not in record:
            raise CorruptRunError(f"{self.run_json_path} has no 'status' field; retrain the run with --force")
        return record

    @property
    def status(self) -> str:
        try:
            record = self.read_run_json()
        except CorruptRunError:
            return "corrupt"
        if not record:
            return "missing"
        if record["status"] == "running" and not self.is_locked():
            return "interrupted"
        return str(record["status"])

    def write_status(self, status: str, **fields: Any) -> dict[str, Any]:
        """Merge ``fields`` into run.json with the new status (atomically); returns the record."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        try:
            record = self.read_run_json()
        except CorruptRunError:
            record = {}
        record.update(fields)
        record["status"] = status
        record["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        atomic_write_json(self.run_json_path, record)
        return record

    def config(self) -> dict[str, Any]:
        """The resolved config of this run as a nested dict."""
        from omegaconf import OmegaConf

        return OmegaConf.to_container(OmegaConf.load(self.config_path), resolve=True)  # type: ignore[return-value]

    # --- lock ------------------------------------------------------------------------
    def is_locked(self) -> bool:
        if not self.lock_path.exists():
            return False
        with open(self.lock_path, "a+") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f, fcntl.LOCK_UN)
            return False

    @contextmanager
    def lock(self) -> Iterator[None]:
        """Hold this run exclusively; a second process gets ``RunLockedError`` at once."""
        self.path.mkdir(parents=True, exist_ok=True)
        f = open(self.lock_path, "a+")
        try:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                holder = f.read().strip() or "another process"
                raise RunLockedError(
                    f"run {self.name} is being trained by {holder}; wait for it to finish "
                    "(a killed process releases the lock by itself)"
                ) from None
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()} on {socket.gethostname()}")
            f.flush()
            yield
        finally:
            f.close()


def write_config(path: str | Path, cfg: Any) -> None:
    """Snapshot a resolved config (dataclass or DictConfig) as ``config.yaml``."""
    from omegaconf import OmegaConf

    node = OmegaConf.structured(cfg) if not OmegaConf.is_config(cfg) else cfg
    atomic_write_text(Path(path) / "config.yaml", OmegaConf.to_yaml(node, resolve=True))


def find_runs(
    root: str | Path, experiment: str | None = None, env: str | None = None, arch: str | None = None
) -> list[RunDir]:
    """Every run folder under ``root`` matching the filters, in a stable order."""
    root = Path(root)
    pattern = f"{experiment or '*'}/{env or '*'}/{arch or '*'}/seed_*"
    runs = []
    for path in root.glob(pattern):
        if path.is_dir() and path.name.removeprefix("seed_").isdigit():
            runs.append(RunDir(path))
    return sorted(runs, key=lambda r: (r.experiment, r.env, r.arch, r.seed))

