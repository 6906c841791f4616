"""A run lock that is safe on a cluster's shared file system (NFS and the like).

``RunDir.lock`` (capcli.store.runs) uses ``fcntl.flock``: the kernel drops it when its process
dies, which is exactly right on a local disk. On a network file system it may not protect:
NFS clients emulate ``flock`` with byte-range locks that depend on the lock manager being
set up (``nolock`` mounts, NFSv3 without ``lockd``: each host then sees only its own locks),
and CIFS, sshfs or Lustre without ``-o flock`` give local-only or no locks.

``LeaseLock`` is the fallback for those: a marker file created with an exclusive create (which
NFSv3 and later make atomic), holding the holder's pid, host, start time and a token, and
renewed by a heartbeat thread (``filelock.SoftFileLease``). A marker is stale when

* its host is this host (same pid namespace) and its pid is gone: it is taken over at once;
* its host is another one and the marker has not changed for ``lease_duration`` seconds (the
  holder died, or lost the file system for that long): a contender takes it over after
  watching it that long, so a second ``capcli train`` on another node waits up to
  ``lease_duration`` before it reports the run as busy.

``lock_kind(path)`` says which lock a store at ``path`` should use: ``CAPCLI_RUN_LOCK``
(``flock``, ``lease`` or ``auto``, the default) decides, and ``auto`` takes ``lease`` when
the path lies on a network file system (from ``/proc/self/mountinfo``), else ``flock``.
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

LockKind = Literal["flock", "lease"]
ENV_VAR = "CAPCLI_RUN_LOCK"
DEFAULT_LEASE_S = 60.0
"""How long an unchanged marker of another host must be watched before it is taken over."""

# File system types whose flock is not known to be coherent across hosts. ceph, gpfs and
# beegfs give cluster-wide flock; lustre only when mounted with ``flock`` (not ``localflock``).
NETWORK_FS = frozenset({
    "nfs", "nfs4", "cifs", "smb3", "smbfs", "fuse.sshfs", "sshfs", "9p", "afs", "ncpfs", "fuse.s3fs",
    "fuse.gcsfuse", "fuse.juicefs", "davfs", "fuse.davfs2",
})


class LeaseLockBusy(Exception):
    """Another live holder has the lock; ``holder`` describes it (``pid N on HOST``)."""

    def __init__(self, path: Path, holder: str) -> None:
        super().__init__(f"{path} is held by {holder}")
        self.path = path
        self.holder = holder


@dataclass(frozen=True)
class Mount:
    point: str
    fstype: str
    options: str


def _unescape(field: str) -> str:
    # mountinfo escapes space, tab, newline and backslash as \ooo
    out, i = [], 0
    while i < len(field):
        if field[i] == "\\" and i + 4 <= len(field) and field[i + 1:i + 4].isdigit():
            out.append(chr(int(field[i + 1:i + 4], 8)))
            i += 4
        else:
            out.append(field[i])
            i += 1
    return "".join(out)


def parse_mountinfo(text: str) -> list[Mount]:
    """The mounts of a ``/proc/self/mountinfo`` text (mount point, fs type, mount + super options)."""
    mounts = []
    for line in text.splitlines():
        left, sep, right = line.partition(" - ")
        fields, tail = left.split(), right.split()
        if not sep or len(fields) < 6 or len(tail) < 2:
            continue
        options = fields[5] + ("," + tail[2] if len(tail) > 2 else "")
        mounts.append(Mount(point=_unescape(fields[4]), fstype=tail[0], options=options))
    return mounts


def mount_of(path: str | Path, mountinfo: str | None = None) -> Mount | None:
    """The mount that holds ``path`` (its nearest existing ancestor), or None if unknown."""
    target = Path(os.path.normpath(Path(path).absolute()))
    if mountinfo is None:  # this machine: look at the real folder (or its nearest existing parent)
        try:
            mountinfo = Path("/proc/self/mountinfo").read_text()
        except OSError:
            return None
        while not target.exists() and target != target.parent:
            target = target.parent
        target = target.resolve()
    resolved = str(target)
    best: Mount | None = None
    for mount in parse_mountinfo(mountinfo):  # the last, longest match wins (later mounts hide earlier)
        point = mount.point.rstrip("/") or "/"
        if resolved == point or resolved.startswith(point if point.endswith("/") else point + "/"):
            if best is None or len(point) >= len(best.point.rstrip("/") or "/"):
                best = mount
    return best


def is_network_fs(mount: Mount | None) -> bool:
    if mount is None:
        return False
    if mount.fstype == "lustre":
        return "flock" not in mount.options.split(",")
    return mount.fstype in NETWORK_FS or mount.fstype.startswith("nfs")


def lock_kind(path: str | Path, mountinfo: str | None = None, env: dict[str, str] | None = None) -> LockKind:
    """Which run lock a store under ``path`` needs: ``flock`` on a local disk, ``lease`` on a network FS."""
    choice = (os.environ if env is None else env).get(ENV_VAR, "auto").strip().lower() or "auto"
    if choice in ("flock", "lease"):
        return choice  # type: ignore[return-value]
    if choice != "auto":
        raise ValueError(f"{ENV_VAR} must be flock, lease or auto, got {choice!r}")
    return "lease" if is_network_fs(mount_of(path, mountinfo)) else "flock"


def read_holder(path: str | Path) -> dict[str, str]:
    """The fields of a lease marker (pid, host, mode, token, duration, ...); {} if none or unreadable."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError):
        return {}
    fields = {}
    for line in text.splitlines()[1:]:
        key, sep, value = line.partition("=")
        if sep:
            fields[key] = value
    return fields


def describe_holder(path: str | Path) -> str:
    fields = read_holder(path)
    if "pid" not in fields:
        return "another process"
    host = fields.get("host", "?").split("?pidns-")[0]  # filelock marks a container's pid namespace
    return f"pid {fields['pid']} on {host}"


def host_name() -> str:
    """This host as filelock's ``SoftFileLease`` spells it in its markers (filelock 4.7's rule, owned here rather
    than imported from its private ``filelock._identity``): the hostname, bytes outside printable ASCII and ``?``
    escaped as ``?xx``, then ``?pidns-<inode>`` outside the initial pid namespace (containers that share a hostname
    but not pids), cut to 253 characters with a digest of the rest. Were filelock to change its spelling, this
    host's markers would look foreign: a dead holder here would be taken over after one lease instead of at once
    (and listed as running meanwhile), never wrongly; tests/test_lock_host.py compares the two spellings."""
    import hashlib

    verbatim = set(range(0x21, 0x7F)) - {ord("?")}
    namespace = initial = 0xEFFFFFFC  # Linux's inode of the initial pid namespace
    if sys.platform in ("linux", "android"):
        try:
            namespace = Path("/proc/self/ns/pid").stat().st_ino
        except OSError:
            pass
    raw = socket.gethostname().encode("utf-8", "surrogateescape")
    name = "".join(chr(b) if b in verbatim else f"?{b:02x}" for b in raw)
    name += "" if namespace == initial else f"?pidns-{namespace:x}"
    if len(name) > 253:
        keep = 253 - 8 - 1
        name = f"{name[:keep]}-{hashlib.sha256(name[keep:].encode()).hexdigest()[:8]}"
    return name or "?"


class LeaseLock:
    """An exclusive lease on ``path`` for one holder at a time, across hosts of a shared file system.

    ``acquire()`` returns at once when the lock is free or its holder is provably gone (same host,
    dead pid); when the marker belongs to another host it watches it for ``lease_duration``
    seconds and takes it over if nothing renewed it. Raises ``LeaseLockBusy`` otherwise.
    """

    def __init__(self, path: str | Path, lease_duration: float = DEFAULT_LEASE_S,
                 heartbeat_interval: float | None = None) -> None:
        from filelock import SoftFileLease

        self.path = Path(path)
        self.lease_duration = float(lease_duration)
        self._lease = SoftFileLease(self.path, lease_duration=self.lease_duration,
                                    heartbeat_interval=heartbeat_interval, thread_local=False)

    def _foreign_host(self) -> bool:
        host = read_holder(self.path).get("host")
        return host is not None and host != host_name()

    def acquire(self) -> None:
        from filelock import Timeout

        try:
            self._lease.acquire(timeout=0)
            return
        except Timeout:
            pass
        if self._foreign_host():
            # only watching it for a lease proves another host's holder gone
            try:
                self._lease.acquire(timeout=self.lease_duration * 1.2 + 1.0)
                return
            except Timeout:
                pass
        raise LeaseLockBusy(self.path, describe_holder(self.path))

    def release(self) -> None:
        self._lease.release()

    @property
    def held(self) -> bool:
        return self._lease.is_locked

    def __enter__(self) -> LeaseLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lease_is_held(path: str | Path) -> bool:
    """Whether a live holder has the lease at ``path`` (for ``RunDir.status``'s running vs interrupted).

    Same host: the recorded pid is alive. Another host: the marker exists (its liveness can only
    be judged by watching it for a lease, which a status listing should not do).
    """
    fields = read_holder(path)
    if not fields:
        return False
    if fields.get("host") != host_name():
        return True
    try:
        os.kill(int(fields.get("pid", "0")), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return int(fields.get("pid", "0")) > 0


@contextmanager
def hold_run_lock(path: str | Path, kind: LockKind, lease_duration: float = DEFAULT_LEASE_S) -> Iterator[None]:
    """Hold the run lock at ``path`` with the given kind; raises ``LeaseLockBusy`` if another holder has it.

    ``flock`` is the behaviour of ``RunDir.lock`` today (kept here so both kinds have one entry point).
    """
    if kind == "lease":
        with LeaseLock(path, lease_duration=lease_duration):
            yield
        return
    import fcntl

    f = open(path, "a+")
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            raise LeaseLockBusy(Path(path), f.read().strip() or "another process") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}")
        f.flush()
        yield
    finally:
        f.close()
