"""Where a result came from: versions and the git revision of the capcli source."""

from __future__ import annotations

import functools
import platform
import socket
import subprocess
from pathlib import Path

from capcli import __version__


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """The capcli checkout's commit (``+dirty`` with local changes), or 'unknown' outside git."""
    src = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        )
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def versions() -> dict[str, str]:
    import torch

    return {
        "capcli": __version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "git_rev": git_revision(),
        "host": socket.gethostname(),
    }
