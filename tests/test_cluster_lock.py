"""The run lock for shared file systems (capcli.store.nfs_lock): exclusion, stale holders, choice of kind."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import pytest

from capcli.store.nfs_lock import (
    LeaseLock,
    LeaseLockBusy,
    describe_holder,
    hold_run_lock,
    lease_is_held,
    lock_kind,
    mount_of,
    read_holder,
)

MOUNTINFO = textwrap.dedent("""\
    22 1 8:1 / / rw,relatime shared:1 - ext4 /dev/sda1 rw
    30 22 0:40 / /scratch rw,relatime - lustre 10.0.0.1@tcp:/fs rw,flock
    31 22 0:41 / /lus rw,relatime - lustre 10.0.0.1@tcp:/fs2 rw,localflock
    40 22 0:50 / /home rw,relatime - nfs4 server:/home rw,vers=4.2
    41 40 0:51 / /home/me/local\\040disk rw - xfs /dev/sdb1 rw
    50 22 0:60 / /mnt/share rw - cifs //srv/share rw
""")


@pytest.mark.parametrize(("path", "kind"), [
    ("/tmp/x", "flock"),
    ("/home/me/runs", "lease"),
    ("/home/me/local disk/runs", "flock"),  # a local mount inside the NFS home (escaped space)
    ("/mnt/share/runs", "lease"),
    ("/scratch/runs", "flock"),  # lustre mounted with flock: coherent across clients
    ("/lus/runs", "lease"),  # lustre with localflock: each client sees only its own locks
])
def test_lock_kind_follows_the_file_system(path, kind):
    assert lock_kind(path, mountinfo=MOUNTINFO, env={}) == kind


def test_lock_kind_env_override():
    assert lock_kind("/home/me/runs", mountinfo=MOUNTINFO, env={"CAPCLI_RUN_LOCK": "flock"}) == "flock"
    assert lock_kind("/tmp/x", mountinfo=MOUNTINFO, env={"CAPCLI_RUN_LOCK": "lease"}) == "lease"
    with pytest.raises(ValueError, match="CAPCLI_RUN_LOCK"):
        lock_kind("/tmp/x", mountinfo=MOUNTINFO, env={"CAPCLI_RUN_LOCK": "nfs"})


def test_mount_of_this_machine(tmp_path):
    mount = mount_of(tmp_path / "not" / "yet")  # the nearest existing folder decides
    assert mount is not None and mount.fstype
    assert lock_kind(tmp_path, env={}) in ("flock", "lease")


def test_lease_excludes_a_second_holder_and_names_the_first(tmp_path):
    path = tmp_path / ".lease"
    with LeaseLock(path, lease_duration=5):
        fields = read_holder(path)
        assert fields["pid"] == str(os.getpid()) and fields["mode"] == "lease" and fields["host"]
        child = subprocess.run(
            [sys.executable, "-c", _TRY.format(path=str(path))], capture_output=True, text=True, timeout=60)
        assert child.returncode == 3, child.stderr
        assert f"pid {os.getpid()} on" in child.stdout
        assert lease_is_held(path)
    assert not path.exists() and not lease_is_held(path)


_TRY = """
import sys
from capcli.store.nfs_lock import LeaseLock, LeaseLockBusy
try:
    LeaseLock({path!r}, lease_duration=5).acquire()
except LeaseLockBusy as err:
    print(err.holder); sys.exit(3)
print("acquired"); sys.exit(0)
"""


def test_dead_holder_on_this_host_is_taken_over_at_once(tmp_path):
    path = tmp_path / ".lease"
    code = (f"from capcli.store.nfs_lock import LeaseLock; import os; lock = LeaseLock({str(path)!r}); "
            "lock.acquire(); os._exit(0)")  # dies holding it
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    assert path.exists() and not lease_is_held(path)  # the marker is left behind, its pid is gone
    start = time.monotonic()
    with LeaseLock(path, lease_duration=60):
        assert read_holder(path)["pid"] == str(os.getpid())
    assert time.monotonic() - start < 5


def _foreign_marker(path, host="othernode", pid=4242):
    """A marker as another host's holder would have left it."""
    with LeaseLock(path, lease_duration=2):
        text = path.read_text()
    fields = read_holder_text(text)
    path.write_text(text.replace(f"pid={fields['pid']}", f"pid={pid}").replace(f"host={fields['host']}",
                                                                             f"host={host}"))


def read_holder_text(text):
    return dict(line.split("=", 1) for line in text.splitlines()[1:] if "=" in line)


def test_stale_holder_of_another_host_is_taken_over_after_the_lease(tmp_path):
    path = tmp_path / ".lease"
    _foreign_marker(path)
    assert describe_holder(path) == "pid 4242 on othernode"
    assert lease_is_held(path)  # another host's holder cannot be probed: held until proven stale
    start = time.monotonic()
    with LeaseLock(path, lease_duration=2):
        assert read_holder(path)["pid"] == str(os.getpid())
    assert 1.5 < time.monotonic() - start < 10


_FOREIGN_HOLDER = """
import socket, sys, time
socket.gethostname = lambda: "othernode"   # this process plays a holder on another node
from capcli.store.nfs_lock import LeaseLock
lock = LeaseLock({path!r}, lease_duration=2, heartbeat_interval=0.3)
lock.acquire()
print("held", flush=True)
time.sleep(float(sys.argv[1]))
lock.release()
"""


def test_live_holder_of_another_host_keeps_its_lease(tmp_path):
    path = tmp_path / ".lease"
    holder = subprocess.Popen([sys.executable, "-c", _FOREIGN_HOLDER.format(path=str(path)), "8"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert read_holder(path)["host"].startswith("othernode")
        start = time.monotonic()
        with pytest.raises(LeaseLockBusy, match="othernode"):
            LeaseLock(path, lease_duration=2).acquire()  # watched it for a lease: the heartbeat renewed it
        assert time.monotonic() - start > 2
    finally:
        holder.wait(timeout=60)


def test_only_one_of_many_contenders_wins(tmp_path):
    path = tmp_path / ".lease"
    code = (
        "import sys, time\n"
        "from capcli.store.nfs_lock import LeaseLock, LeaseLockBusy\n"
        f"lock = LeaseLock({str(path)!r}, lease_duration=30)\n"
        "try:\n    lock.acquire()\nexcept LeaseLockBusy:\n    sys.exit(3)\n"
        "time.sleep(3)\nlock.release()\n"
    )
    procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(4)]
    codes = sorted(p.wait(timeout=120) for p in procs)
    assert codes == [0, 3, 3, 3]


def test_hold_run_lock_both_kinds(tmp_path):
    for kind in ("flock", "lease"):
        path = tmp_path / f".{kind}"
        with hold_run_lock(path, kind):
            with pytest.raises(LeaseLockBusy, match=f"pid {os.getpid()}"):
                with hold_run_lock(path, kind):
                    pass
        with hold_run_lock(path, kind):  # released: free again
            pass
