"""Build step beside pyproject.toml: ship the top-level ``conf/`` inside the package, bake in the git revision.

``conf/`` stays at the repository's top level (the source of truth); a wheel gets a copy at
``capcli/conf/`` (found by ``capcli.orchestration.config.conf_dir`` through importlib.resources)
and ``capcli/_build.json`` with the commit it was built from (read by ``capcli.provenance``).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _git_revision() -> str:
    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class BuildWithConf(build_py):
    def run(self) -> None:
        super().run()
        package = Path(self.build_lib) / "capcli"
        target = package / "conf"
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(ROOT / "conf", target, ignore=shutil.ignore_patterns("*.pyc", "__pycache__"))
        (package / "_build.json").write_text(json.dumps({"git_revision": _git_revision()}) + "\n")


setup(cmdclass={"build_py": BuildWithConf})
