"""capcli spells this host as filelock's lease markers do, without importing filelock's private _identity."""

from __future__ import annotations

import socket

import pytest

from capcli.store import nfs_lock


def test_host_name_is_spelled_as_filelock_writes_it():
    identity = pytest.importorskip("filelock._identity", reason="filelock's private module moved: compare by hand")
    assert nfs_lock.host_name() == identity.host_name()


def test_host_name_escapes_and_marks_the_pid_namespace(monkeypatch):
    monkeypatch.setattr(socket, "gethostname", lambda: "nöde?1 x")
    name = nfs_lock.host_name()
    assert name.startswith("n?c3?b6de?3f1?20x")
    monkeypatch.setattr(socket, "gethostname", lambda: "h" * 300)
    assert len(nfs_lock.host_name()) == 253


def test_a_marker_written_by_filelock_is_this_hosts(tmp_path):
    lock = nfs_lock.LeaseLock(tmp_path / "run.lock", lease_duration=5)
    with lock:
        assert nfs_lock.read_holder(tmp_path / "run.lock").get("host") == nfs_lock.host_name()
        assert not lock._foreign_host() and nfs_lock.lease_is_held(tmp_path / "run.lock")
    assert not nfs_lock.lease_is_held(tmp_path / "run.lock")
