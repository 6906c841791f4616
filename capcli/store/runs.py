"""Run folders of the result store: layout, status, config snapshot, and a per-run lock.

``STORE/<experiment>/<env>/<arch>/seed_<k>/`` holds everything of one run (docs/architecture.md,
"The result store"); a run of a sweep over other keys sits one level deeper, in its setting's folder:
``STORE/<experiment>/<env>/<arch>/<setting>/seed_<k>/`` (``setting_name``). ``RunDir`` is the only code
that spells this layout; the names of the training log's columns that the report reads are defined here too.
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
from typing import TYPE_CHECKING, Any

from capcli.errors import UserError
from capcli.names import SAFE_NAME, check_name  # noqa: F401 (re-exported: the store's naming rule)
from capcli.store.atomic import atomic_write_json, atomic_write_text
from capcli.store.folder_names import (  # noqa: F401 (re-exported: the names of the layout's folders and files)
    EVAL_VARIANT,
    eval_name,
    is_setting_name,
    parse_eval_name,
    setting_name,
)

if TYPE_CHECKING:
    from capcli.store.nfs_lock import LockKind

STATUSES = ("running", "interrupted", "done", "failed", "corrupt", "missing")
RECORDED_STATUSES = ("running", "interrupted", "done", "failed")
"""The statuses run.json may hold; the others are what a reader concludes."""

# run.json fields and the types they must have (other fields are free).
_RECORD_TYPES: dict[str, tuple[type, ...]] = {
    "steps": (int,), "updates": (int,), "return": (int, float, type(None)), "wall_s": (int, float),
    "error": (str,), "traceback": (str,), "pid": (int,), "resumed": (bool,), "started": (str,),
    "finished": (str,), "updated": (str,),
}

class RunLockedError(UserError):
    """Another live process holds this run."""


class CorruptRunError(UserError):
    """run.json exists but cannot be read."""


class OutsideStoreError(UserError):
    """A path capcli would write or delete is a symbolic link, so it may resolve outside the store."""


PROGRESS_CSV = "progress.csv"
"""The training log in ``train/`` (SB3's CSV writer), one row per logged update."""
STEP_KEY = "time/total_timesteps"
"""Log column: env steps done."""
RETURN_KEY = "rollout/ep_return_mean"
"""Log column: mean team return of the episodes finished in the update's rollout."""
EPISODE_KEYS = {"return": RETURN_KEY, "length": "rollout/ep_len_mean", "episodes": "rollout/episodes"}
"""Log columns of the episode statistics; any other metric ``m`` is logged as ``episode_key(m)``."""


def episode_key(name: str) -> str:
    """The training log's column of episode statistic ``name`` (a mean over the update's finished episodes)."""
    return EPISODE_KEYS.get(name, f"rollout/{name}_mean")


@dataclass(frozen=True)
class RunDir:
    path: Path

    @classmethod
    def of(cls, root: str | Path, experiment: str, env: str, arch: str, seed: int, setting: str = "") -> RunDir:
        """The run folder of (experiment, env, arch, [setting,] seed) under the store ``root``; every part must
        be a safe name (``check_name``; ``setting`` a ``setting_name``), so the folder is always inside ``root``."""
        for key, value in (("experiment.name", experiment), ("env.name", env), ("arch.name", arch)):
            check_name(key, value)
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
            raise ValueError(f"seed must be an integer in [0, 2**32), got {seed!r}")
        if setting and not is_setting_name(setting):
            raise ValueError(f"{setting!r} is not a setting's folder name (see setting_name)")
        base = Path(root) / experiment / env / arch
        return cls((base / setting if setting else base) / f"seed_{seed}")

    # --- identity, from the layout ---------------------------------------------------
    @property
    def setting(self) -> str:
        """The sweep setting's folder name ('' for a run that a sweep over other keys did not make)."""
        return self.path.parts[-2] if is_setting_name(self.path.parts[-2]) else ""

    @property
    def _depth(self) -> int:
        return 1 if self.setting else 0

    @property
    def experiment(self) -> str:
        return self.path.parts[-4 - self._depth]

    @property
    def env(self) -> str:
        return self.path.parts[-3 - self._depth]

    @property
    def arch(self) -> str:
        return self.path.parts[-2 - self._depth]

    @property
    def seed(self) -> int:
        return int(self.path.name.removeprefix("seed_"))

    @property
    def name(self) -> str:
        setting = f"{self.setting}/" if self.setting else ""
        return f"{self.experiment}/{self.env}/{self.arch}/{setting}seed_{self.seed}"

    @property
    def root(self) -> Path:
        """The store root this run folder sits in (``STORE`` of ``STORE/<experiment>/<env>/<arch>/[<setting>/]
        seed_<k>``)."""
        return self.path.parents[3 + self._depth]

    def link_problem(self) -> str:
        """'' when every path of this run that capcli may write or delete is a real file or folder inside the
        store (the root itself may be a link), else the first symbolic link, where it points, and what to do.

        A link anywhere below the root can take a write or a ``--force`` delete outside the store (a run
        folder linked elsewhere), or let old files survive a retrain (``checkpoints/`` or ``eval/`` linked to
        the previous run's), so commands leave such a run alone. ``os.walk`` never follows links."""
        candidates = [*reversed(self.path.parents[:3 + self._depth]), self.path]  # experiment/ down to the run
        for path in candidates:
            if path.is_symlink():
                return self._link_message(path)
        if not self.path.is_dir():
            return ""
        for folder, dirs, files in os.walk(self.path):
            for name in sorted(dirs + files):
                if (Path(folder) / name).is_symlink():
                    return self._link_message(Path(folder) / name)
        return ""

    def _link_message(self, path: Path) -> str:
        try:
            target = os.readlink(path)
        except OSError:
            target = "?"
        return (f"{path} is a symbolic link (to {target}): capcli writes and deletes only real files and folders "
                f"inside the store {self.root}, so it leaves run {self.name} alone; replace the link with a copy "
                "of what it points to (or remove it), then run the command again")

    def check_no_links(self) -> None:
        """Raise ``OutsideStoreError`` (the message of ``link_problem``) when the run has a link in it."""
        if problem := self.link_problem():
            raise OutsideStoreError(problem)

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
        """``eval/<split>.mcap``; ``split`` may carry an evaluation variant (``eval_name``). A name, never a path."""
        if "/" in split or split.startswith(".") or "\0" in split:
            raise ValueError(f"{split!r} is not a split's name (a path part cannot name an episode file)")
        return self.eval_dir / f"{split}.mcap"

    def eval_variants(self, split: str) -> list[str]:
        """The names of this run's episode files of ``split`` evaluated at other env settings, sorted."""
        if not self.eval_dir.is_dir():
            return []
        return sorted(p.stem for p in self.eval_dir.glob(f"{split}{EVAL_VARIANT}*.mcap") if parse_eval_name(p.stem))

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
        problems = [] if record["status"] in RECORDED_STATUSES else [
            f"status {record['status']!r} is not one of {', '.join(RECORDED_STATUSES)}"]
        for key, types in _RECORD_TYPES.items():
            value = record.get(key)
            if key in record and (not isinstance(value, types) or (isinstance(value, bool) and bool not in types)):
                problems.append(f"{key} is {value!r}, not {'/'.join(t.__name__ for t in types)}")
            elif key in ("steps", "updates") and isinstance(value, int) and value < 0:
                problems.append(f"{key} is negative ({value})")
        if problems:
            raise CorruptRunError(
                f"{self.run_json_path} is corrupt ({'; '.join(problems)}); fix or delete it, or retrain the run "
                "with --force"
            )
        return record

    def checkpoint_problem(self) -> str:
        """'' when the final checkpoint is intact, else what is wrong with it (see ``store.checksum``)."""
        from capcli.store.checksum import checkpoint_problem

        return checkpoint_problem(self.final_checkpoint)

    def outdated_checkpoint(self) -> Path | None:
        """The first of final.pt, latest.pt written by a capcli from before checkpoints carried checksums
        (``store.checksum.predates_checksums``: ``capcli store upgrade`` signs it), or None."""
        from capcli.store.checksum import predates_checksums

        return next((p for p in (self.final_checkpoint, self.latest_checkpoint) if predates_checksums(p)), None)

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
        if record["status"] == "done" and self.checkpoint_problem():
            return "corrupt"
        return str(record["status"])

    def write_status(self, status: str, drop: tuple[str, ...] = (), **fields: Any) -> dict[str, Any]:
        """Merge ``fields`` into run.json with the new status (atomically), without the keys ``drop``; returns
        the record."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        try:
            record = self.read_run_json()
        except CorruptRunError:
            record = {}
        for key in drop:
            record.pop(key, None)
        record.update(fields)
        record["status"] = status
        record["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        atomic_write_json(self.run_json_path, record)
        return record

    def config(self) -> dict[str, Any]:
        """The config of this run as a nested dict, as stored (stored resolved; an interpolation such as
        ``${oc.env:...}`` in a folder from elsewhere stays text and never reads this process's environment).

        ``StoredYamlError`` (a ``UserError`` naming config.yaml) when it cannot be read, is empty, too large, an
        alias bomb, not a mapping, or holds a value of the wrong type for a key the schema knows."""
        from capcli.schema import config_type_problem
        from capcli.store.stored_yaml import StoredYamlError, load_mapping

        fix = f"retrain run {self.name} with `capcli train --force` (it writes a new config.yaml)"
        config = load_mapping(self.config_path, fix)
        if problem := config_type_problem(config):
            raise StoredYamlError(self.config_path, f"has a value of the wrong type: {problem}", fix)
        return config

    # --- lock ------------------------------------------------------------------------
    @property
    def lease_path(self) -> Path:
        return self.path / ".lease"

    def lock_kind(self) -> LockKind:
        """'flock' on a local disk, 'lease' on a network file system (``capcli.store.nfs_lock.lock_kind``)."""
        from capcli.store.nfs_lock import lock_kind

        return lock_kind(self.path if self.path.exists() else self.path.parent)

    def is_locked(self) -> bool:
        """Whether a live process trains this run; opens ``.lock`` read-only, so a read-only store answers."""
        if self.lock_kind() == "lease":
            from capcli.store.nfs_lock import lease_is_held

            return lease_is_held(self.lease_path)
        try:
            f = open(self.lock_path)
        except FileNotFoundError:
            return False
        except PermissionError:
            return False  # cannot even read it: nothing of ours holds it
        with f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f, fcntl.LOCK_UN)
            return False

    @contextmanager
    def lock(self) -> Iterator[None]:
        """Hold this run exclusively; a second process gets ``RunLockedError`` at once.

        On a network file system, where ``flock`` may not reach other hosts, the lock is a lease
        marker ``.lease`` with pid and host inside and a heartbeat (docs/cluster.md)."""
        self.path.mkdir(parents=True, exist_ok=True)
        from capcli.store.nfs_lock import LeaseLockBusy, hold_run_lock

        kind = self.lock_kind()
        try:
            with hold_run_lock(self.lease_path if kind == "lease" else self.lock_path, kind):
                yield
        except LeaseLockBusy as err:
            if evaluator := self._evaluator():  # .lock still names the last trainer, long gone maybe
                raise RunLockedError(f"run {self.name} is being evaluated by {evaluator}; wait for it to finish, "
                                     "then run again") from None
            raise RunLockedError(
                f"run {self.name} is being trained by {err.holder}; wait for it to finish (a killed process "
                "releases the lock by itself; another host's lease is taken over after 60 s)"
            ) from None

    def _evaluator(self) -> str:
        """Who holds one of this run's split locks now ('' when nobody does), as its holder wrote it."""
        for path in sorted(self.eval_dir.glob(".*.lock")) if self.eval_dir.is_dir() else []:
            try:
                f = open(path)
            except OSError:
                continue
            with f:
                try:
                    fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
                except BlockingIOError:
                    return f.read().strip() or f"`capcli evaluate` ({path.name})"
                fcntl.flock(f, fcntl.LOCK_UN)
        return ""

    def eval_lock_path(self, split: str) -> Path:
        return self.eval_dir / f".{split}.lock"

    @contextmanager
    def eval_lock(self, split: str) -> Iterator[None]:
        """Hold (run, split) for ``capcli evaluate``: the split exclusively (two evaluates never both do the
        work) and the run shared (``capcli train --force`` cannot clear it meanwhile). ``RunLockedError`` at once
        when either is taken; ``OSError`` when the folder is not writable."""
        self.eval_dir.mkdir(parents=True, exist_ok=True)
        with open(self.eval_lock_path(split), "a+") as split_file:
            try:
                fcntl.flock(split_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunLockedError(f"{self.name} split {split} is being evaluated by another process") from None
            split_file.truncate(0)  # so a refused `train --force` can name who holds the run
            split_file.write(f"pid {os.getpid()} on {socket.gethostname()} (`capcli evaluate --split {split}`)")
            split_file.flush()
            with open(self.lock_path, "r" if self.lock_path.exists() else "a+") as run_file:
                try:
                    fcntl.flock(run_file, fcntl.LOCK_SH | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise RunLockedError(f"run {self.name} is being trained; evaluate it when it is done") from None
                yield


def write_config(path: str | Path, cfg: Any) -> None:
    """Snapshot a resolved config (dataclass or DictConfig) as ``config.yaml``."""
    from omegaconf import OmegaConf

    node = OmegaConf.structured(cfg) if not OmegaConf.is_config(cfg) else cfg
    atomic_write_text(Path(path) / "config.yaml", OmegaConf.to_yaml(node, resolve=True))


def find_runs(
    root: str | Path, experiment: str | None = None, env: str | None = None, arch: str | None = None
) -> list[RunDir]:
    """Every run folder under ``root`` matching the filters (with or without a setting), in a stable order."""
    root = Path(root)
    base = f"{experiment or '*'}/{env or '*'}/{arch or '*'}"
    plain = [p for p in root.glob(f"{base}/seed_*") if not is_setting_name(p.parent.name)]
    swept = [p for p in root.glob(f"{base}/*=*/seed_*") if is_setting_name(p.parent.name)]
    runs = [RunDir(path) for path in plain + swept
            if path.is_dir() and path.name.removeprefix("seed_").isdigit() and path.name.isascii()]
    return sorted(runs, key=lambda r: (r.experiment, r.env, r.arch, r.setting, r.seed))

