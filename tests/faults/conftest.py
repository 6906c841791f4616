"""The fault-injection tests' store: one done, evaluated smoke run, built once per session; each test breaks a
copy of it (``store``, which here replaces the empty store root of tests/conftest.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from faults_common import build_store, copy_store


@pytest.fixture(scope="session")
def fault_store(tmp_path_factory) -> Path:
    return build_store(tmp_path_factory.mktemp("trained") / "store")


@pytest.fixture
def store(fault_store, tmp_path) -> Path:
    """A copy of the trained-and-evaluated smoke store."""
    return copy_store(fault_store, tmp_path)
