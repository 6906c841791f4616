"""capcli installed from a wheel: the revision baked in at build time, the whole wheel check (slow), the lock file
against pyproject's ranges, and a wheel that leaves a researcher's own torch 2.x in place (issue 30)."""

from __future__ import annotations

import base64
import hashlib
import json
import runpy
import shutil
import subprocess
import sys
import zipfile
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


LOCK_TOOL = ROOT / ".ci" / "lock.py"


def test_the_lock_file_meets_every_requirement_of_pyproject():
    """What .ci/run checks: requirements/lock.txt pins a version inside every range pyproject.toml declares."""
    proc = subprocess.run([sys.executable, str(LOCK_TOOL), "check"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lock = runpy.run_path(str(LOCK_TOOL))
    pins = lock["read_lock"]()
    assert str(pins["torch"]) == "2.13.0"  # the local CPU wheel: the README's commands never fetch a CUDA build
    assert pins["optuna"].major >= 4 and "mlflow-skinny" in pins and "hydra-optuna-sweeper" not in pins
    # the check does catch a disagreement: a pin outside a range, and a requirement the lock leaves out
    from packaging.version import Version

    bad = {**pins, "torch": Version("3.0.0")}
    del bad["optuna"]
    found = lock["problems"](bad)
    assert any("torch" in line and "not met" in line for line in found), found
    assert any("optuna" in line and "not pinned" in line for line in found), found


def _fake_torch(version: str, where: Path) -> Path:
    """A wheel of a torch that is only metadata: what pip's resolver sees of a researcher's installed torch."""
    info = f"torch-{version}.dist-info"
    files = {f"{info}/METADATA": f"Metadata-Version: 2.1\nName: torch\nVersion: {version}\n",
             f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: capcli-test\nRoot-Is-Purelib: true\nTag: py3-none-any\n"}
    wheel = where / f"torch-{version}-py3-none-any.whl"
    record = []
    with zipfile.ZipFile(wheel, "w") as archive:
        for name, text in files.items():
            archive.writestr(name, text)
            digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
            record.append(f"{name},sha256={digest},{len(text.encode())}")
        archive.writestr(f"{info}/RECORD", "\n".join([*record, f"{info}/RECORD,,"]) + "\n")
    return wheel


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("python3.11") is None, reason="needs python3.11 for a fresh venv")
def test_the_wheel_keeps_another_torch_2_that_is_installed(tmp_path: Path) -> None:
    """`pip install capcli` into a venv with another torch 2.x keeps it: the wheel's Requires-Dist admits every
    torch 2 release from 2.8 on, and pip's resolver (--dry-run --report, against the index) installs no torch."""
    from packaging.requirements import Requirement
    from packaging.version import Version

    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"), str(ROOT)],
                   check=True, capture_output=True, timeout=600)
    (wheel,) = (tmp_path / "dist").glob("capcli-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        (metadata,) = [n for n in archive.namelist() if n.endswith(".dist-info/METADATA")]
        requires = [Requirement(line.split(":", 1)[1].strip()) for line in archive.read(metadata).decode().splitlines()
                    if line.startswith("Requires-Dist:")]
    (torch,) = [r for r in requires if r.name == "torch" and r.marker is None]
    assert all(torch.specifier.contains(Version(v)) for v in ("2.8.0", "2.9.1", "2.13.0", "2.14.1", "2.16.0"))
    assert not torch.specifier.contains(Version("3.0.0"))
    pinned = [str(r) for r in requires if r.marker is None and any(s.operator == "==" for s in r.specifier)]
    assert not pinned, f"runtime requirements pinned exactly: {pinned}"

    venv = tmp_path / "venv"
    subprocess.run(["python3.11", "-m", "venv", str(venv)], check=True, timeout=300)
    pip = [str(venv / "bin" / "python"), "-m", "pip"]
    subprocess.run([*pip, "install", "-q", "--no-deps", str(_fake_torch("2.9.1", tmp_path))], check=True,
                   capture_output=True, timeout=300)
    report = tmp_path / "report.json"
    proc = subprocess.run([*pip, "install", "-q", "--dry-run", "--report", str(report), str(wheel)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from packaging.utils import canonicalize_name

    installs = {canonicalize_name(item["metadata"]["name"]): item["metadata"]["version"]
                for item in json.loads(report.read_text())["install"]}
    assert "capcli" in installs and "stable-baselines3" in installs
    assert "torch" not in installs, f"pip would replace the venv's torch 2.9.1 with {installs.get('torch')}"
