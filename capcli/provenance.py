"""Where a result came from: versions and the git revision of the capcli source."""

from __future__ import annotations

import functools
import json
import platform
import socket
import subprocess
from pathlib import Path

from capcli import __version__


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """The commit capcli runs from (``+dirty`` with local changes), or 'unknown'.

    A source checkout (or editable install) asks git about its own folder; an installed wheel reads
    the revision baked in by setup.py's build step (``capcli/_build.json``), and never asks git about
    whatever folder the environment happens to sit in.
    """
    package = Path(__file__).resolve().parent
    src = package.parent
    if (src / ".git").exists() and (src / "pyproject.toml").is_file():
        return _ask_git(src)
    try:
        return str(json.loads((package / "_build.json").read_text())["git_revision"]) or "unknown"
    except (OSError, ValueError, KeyError, TypeError):
        return "unknown"


def _ask_git(src: Path) -> str:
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
