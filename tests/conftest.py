"""Shared test set-up: one torch thread (2-core machines run several test processes), tmp stores."""

from __future__ import annotations

import os

import pytest
import torch

torch.set_num_threads(1)
os.environ.setdefault("HYDRA_FULL_ERROR", "0")


@pytest.fixture
def store(tmp_path):
    """An empty result store root."""
    root = tmp_path / "store"
    return root

