"""The folder ``capcli report`` writes: built beside its target, then swapped in whole, and only ever over a
folder that was capcli's own report (its marker says so) or an empty one.

The swap renames the old folder away and deletes it, so the target must be one nothing else lives in: an
``--out`` at the store, a run folder or a user's folder would otherwise be deleted (issue 29 §1). The marker is
written into the folder with the report; a report from before markers is recognised only at its default place
(``STORE/<experiment>/report``) and only when every entry is a flat file of a kind a report writes.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
from pathlib import Path

from capcli.errors import UserError

MARKER = ".capcli-report"
"""Written into every report folder with the report: the folder may be replaced by the next report."""

_LEGACY_SUFFIXES = (".md", ".csv", ".parquet", ".png")
_STALE_AGE_S = 600.0


def write_marker(folder: Path, experiment: str) -> None:
    from capcli.store.atomic import atomic_write_json

    atomic_write_json(folder / MARKER, {"written_by": "capcli report", "experiment": experiment,
                                        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})


def _legacy_report(folder: Path) -> bool:
    entries = list(folder.iterdir())
    return (folder / "REPORT.md").is_file() and all(
        not e.is_symlink() and e.is_file() and e.suffix in _LEGACY_SUFFIXES for e in entries)


def check_replaceable(target: Path, default: bool) -> None:
    """``UserError`` unless ``target`` is missing, empty or a report capcli wrote (``default``: the report's own
    place in the store, where a report from before markers is recognised too)."""
    if target.is_symlink():
        raise UserError(f"--out {target} is a symbolic link (to {os.readlink(target)}); point --out at a real "
                        "folder: a new one, an empty one or an earlier report's")
    if not target.exists():
        return
    if not target.is_dir():
        raise UserError(f"--out {target} is a file; point --out at a folder (it is created if missing)")
    try:
        if (target / MARKER).is_file() or not any(target.iterdir()) or (default and _legacy_report(target)):
            return
    except OSError as err:
        raise UserError(f"cannot read --out {target} ({err.strerror or err}); choose another --out") from None
    where = "this report's folder" if default else f"--out {target}"
    raise UserError(f"{where} {target} holds files that are not a capcli report (no {MARKER} in it), and the "
                    "report replaces its folder whole; point --out at a new or empty folder, or move those files"
                    if default else
                    f"{where} holds files that are not a capcli report (no {MARKER} in it), and the report replaces "
                    "its folder whole; point --out at a new or empty folder (or an earlier report's)")


def building_folder(target: Path) -> Path:
    """Where the report is built: beside ``target``, named by host and pid so the next report can tell a dead
    builder's leftovers from a live one's (``remove_stale``)."""
    return target.parent / f".{target.name}.building-{socket.gethostname()}~{os.getpid()}"


def remove_stale(target: Path) -> None:
    """Remove the building and old folders of ``target`` left by reports that were killed: a process of this host
    that is gone, or (names without a host, from before) one that is gone and older than ten minutes."""
    from capcli.store.atomic import _alive

    host = socket.gethostname()
    try:
        leftovers = [p for p in target.parent.iterdir()
                     if p.name.startswith((f".{target.name}.building-", f".{target.name}.old-"))]
    except OSError:
        return
    for path in leftovers:
        owner = path.name[len(target.name) + 1:].split("-", 1)[1]  # after ".building-" or ".old-"
        who, sep, pid = owner.rpartition("~")
        try:
            if not pid.isdigit() or path.is_symlink() or not path.is_dir():
                continue
            if sep and (who != host or _alive(int(pid))):
                continue
            if not sep and (_alive(int(pid)) or time.time() - path.stat().st_mtime < _STALE_AGE_S):
                continue
        except OSError:
            continue
        shutil.rmtree(path, ignore_errors=True)


def swap_in(building: Path, target: Path, default: bool) -> None:
    """Replace ``target`` by ``building`` (two renames in one folder; the old one is removed after), after
    checking once more that ``target`` is replaceable."""
    check_replaceable(target, default)
    old = target.parent / f".{target.name}.old-{socket.gethostname()}~{os.getpid()}"
    if target.exists():
        os.rename(target, old)
    os.rename(building, target)
    shutil.rmtree(old, ignore_errors=True)
