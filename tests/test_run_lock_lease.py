"""RunDir's lock on a network file system: the lease fallback, chosen by CAPCLI_RUN_LOCK (or the mount)."""

import pytest

from capcli.store.runs import RunDir, RunLockedError


@pytest.mark.parametrize("kind", ["lease", "flock"])
def test_run_lock_excludes_a_second_holder_and_is_seen_by_is_locked(tmp_path, monkeypatch, kind):
    monkeypatch.setenv("CAPCLI_RUN_LOCK", kind)
    run = RunDir.of(tmp_path, "e", "hsn", "ca_mlp", 0)
    assert run.lock_kind() == kind
    assert not run.is_locked()
    with run.lock():
        assert run.is_locked()
        with pytest.raises(RunLockedError, match="ca_mlp"):
            with run.lock():
                pass
    assert not run.is_locked()
    if kind == "flock":
        assert not run.lease_path.exists()
