"""Atomic file writes: a temporary file in the same folder, fsync, then ``os.replace``.

A crash leaves either the old file or the new one under the final name, never half of one.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from capcli import stopping


def publish(tmp: str | Path, path: str | Path) -> None:
    """Give a finished temporary file (mkstemp makes it 0600) the usual permissions and its final name."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def temp_prefix(path: str | Path) -> str:
    """Prefix of the temporary siblings of ``path`` this process writes: ``.<name>.<host>~<pid>.`` so the
    next writer can tell a dead writer's leftovers from a live one's."""
    import socket

    return f".{Path(path).name}.{socket.gethostname()}~{os.getpid()}."


LEGACY_TEMP_AGE_S = 600.0
"""A temporary file without a writer's pid (written before pids were in the name) is stale after this."""


def remove_stale_temps(path: str | Path) -> list[Path]:
    """Remove the temporary siblings of ``path`` (``.<name>.*.tmp``) whose writer is dead: a process of this
    host that no longer exists, or a nameless one older than ``LEGACY_TEMP_AGE_S``. Returns what was removed."""
    import socket
    import time

    path = Path(path)
    host, removed = socket.gethostname(), list[Path]()
    try:
        candidates = list(path.parent.glob(f".{glob_escape(path.name)}.*.tmp"))
    except OSError:
        return removed
    for tmp in candidates:
        owner = tmp.name[len(path.name) + 2:].rsplit(".", 2)[0]
        who, sep, pid = owner.rpartition("~")
        try:
            if sep and pid.isdigit():
                if who != host or _alive(int(pid)):
                    continue
            elif time.time() - tmp.stat().st_mtime < LEGACY_TEMP_AGE_S:
                continue
            tmp.unlink()
            removed.append(tmp)
        except OSError:
            continue
    return removed


def glob_escape(name: str) -> str:
    import glob

    return glob.escape(name)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def open_temp(path: Path, mode: str = "wb") -> tuple[IO[Any], Path]:
    """A new temporary sibling of ``path``, open, and its name. Call it inside ``stopping.postponed()`` and
    keep both before the block ends: a stop signal landing inside ``mkstemp`` would otherwise leave a file
    whose name nobody has."""
    fd, name = tempfile.mkstemp(prefix=temp_prefix(path), suffix=".tmp", dir=path.parent)
    return os.fdopen(fd, mode), Path(name)


@contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary sibling of ``path``; on clean exit it replaces ``path``, on error it is removed.
    Leftovers of dead writers of ``path`` are removed first (``remove_stale_temps``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    tmp, f = None, None
    try:
        with stopping.postponed():
            f, tmp = open_temp(path, mode)
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        publish(tmp, path)
    except BaseException as err:
        if f is not None:
            f.close()
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and not err.filename:  # a full disk's ENOSPC at flush or fsync names no file
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def atomic_torch_save(obj: dict[str, Any], path: str | Path) -> None:
    """Save a state-dict-like object (tensors, numbers, strings, nested dicts/lists) atomically."""
    import torch  # here, not at the top: the light commands (runs, report, store repair) never load torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())
