"""capcli installed from a wheel: the revision baked in at build time, and the whole wheel check (slow)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import capcli

ROOT = Path(__file__).resolve().parents[1]
REVISION = ("import sys; sys.path.insert(0, sys.argv[1]); "
            "from capcli.provenance import git_revision; print(git_revision())")


def _installed_copy(where: Path, build: dict | None) -> Path:
    """capcli's package alone in ``where`` (as in site-packages), with or without the build's _build.json."""
    site = where / "site-packages"
    shutil.copytree(Path(capcli.__file__).parent, site / "capcli", ignore=shutil.ignore_patterns("__pycache__"))
    if build is not None:
        (site / "capcli" / "_build.json").write_text(json.dumps(build))
    return site


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_git_revision_of_an_installed_copy_is_baked_in_or_unknown(tmp_path: Path) -> None:
    # the environment sits inside some other git repository: capcli must not report that one's commit
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    baked = _installed_copy(tmp_path / "a", {"git_revision": "abc123"})
    bare = _installed_copy(tmp_path / "b", None)
    ask = [sys.executable, "-c", REVISION]
    assert subprocess.run([*ask, str(baked)], capture_output=True, text=True, check=True).stdout.strip() == "abc123"
    assert subprocess.run([*ask, str(bare)], capture_output=True, text=True, check=True).stdout.strip() == "unknown"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("python3.11") is None, reason="needs python3.11 for a fresh venv")
def test_wheel_installs_and_trains_from_another_folder() -> None:
    """.ci/wheel-check: build the wheel, install it in a fresh venv, train -> evaluate -> report elsewhere."""
    proc = subprocess.run(["bash", str(ROOT / ".ci" / "wheel-check")], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "wheel check: ok" in proc.stdout
