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


# --- a plugin's source: what a run records of its code, as it records capcli's revision ------------------------

ACCEPT_VARIABLE = "CAPCLI_ACCEPT_PLUGIN_CODE"
"""Set (to 1) by ``capcli train --accept-plugin-code``: a done run whose plugin's code changed keeps its results
(and records the code it now stands for) instead of being refused. An environment variable, so that a
launcher's worker processes see it as the parent does."""

_REF_FIELDS = ("builder", "config", "env_class", "pool", "new_robots", "summary", "geometry")


def _top_modules(spec: object) -> list[str]:
    """The top-level modules of a spec's own code: its module and every module its ``Ref`` fields name, less
    capcli's own (whose code its revision stands for)."""
    names = [str(getattr(spec, "source", ""))]
    for field in _REF_FIELDS:
        ref = getattr(spec, field, None)
        if isinstance(ref, str):
            names.append(ref.partition(":")[0] if ":" in ref else ref.rpartition(".")[0])
        elif ref is not None:
            names.append(str(getattr(ref, "__module__", "") or ""))
    tops = {n.split(".")[0] for n in names if n}
    return sorted(t for t in tops if t and t not in ("capcli", "builtins", "dataclasses", "torch"))


def _source_files(top: str) -> list[Path]:
    """The ``.py`` files of top-level module or package ``top`` (where it would be imported from)."""
    import importlib.util

    try:
        found = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        return []
    if found is None:
        return []
    if found.submodule_search_locations:
        return sorted(p for where in found.submodule_search_locations for p in Path(where).rglob("*.py")
                      if "__pycache__" not in p.parts)
    return [Path(found.origin)] if found.origin and found.origin.endswith(".py") else []


def source_digest(spec: object) -> str:
    """sha256 (hex) of a plugin spec's own source: each file of its module (a file plugin's one file; an installed
    plugin's whole package) and of the modules its ``Ref`` fields name, by name and content; '' when none is
    found (a spec made in a script)."""
    import hashlib

    digest, files = hashlib.sha256(), 0
    for top in _top_modules(spec):
        for path in _source_files(top):
            try:
                data = path.read_bytes()
            except OSError:
                continue
            root = path.parent if path.stem == top else next(p for p in path.parents if p.name == top).parent
            digest.update(str(path.relative_to(root)).encode() + b"\0" + data + b"\0")
            files += 1
    return digest.hexdigest() if files else ""


def code_label(entry: dict) -> str:
    """How a run's recorded plugin reads: 'ca_film (film_arch) 0.2.0, source 1a2b3c4d5e6f' ('?' for what is
    not recorded)."""
    version = str(entry.get("version") or "") or "no version"
    digest = str(entry.get("source_sha256") or "")
    return (f"{entry.get('name', '?')} ({entry.get('module', '?')}) {version}, "
            + (f"source {digest[:12]}" if digest else "source not recorded"))


def plugin_code_changes(recorded: object, current: dict[str, dict]) -> list[str]:
    """What differs between the plugin code a run recorded (run.json's ``plugins``) and the code it would run with
    now (``registry.provenance``): one phrase per plugin whose source digest changed. A run that recorded no
    digest (trained before capcli recorded them, or with capcli's own arch and env) has nothing to compare."""
    changes = []
    old_all = recorded if isinstance(recorded, dict) else {}
    for kind in ("envs", "archs"):
        old, new = old_all.get(kind), current.get(kind)
        if not isinstance(old, dict) or not isinstance(new, dict) or not old.get("source_sha256"):
            continue
        if old.get("source_sha256") != new.get("source_sha256"):
            what = "env" if kind == "envs" else "architecture"
            changes.append(f"its {what} plugin {old.get('name', '?')!r} was trained with {code_label(old)} and is "
                           f"now {code_label(new)}")
    return changes


def plugin_code_problem(run_name: str, recorded: object, current: dict[str, dict], accept: bool) -> str:
    """The refusal of a run whose plugin code changed (''  when it did not, or ``accept``)."""
    changes = plugin_code_changes(recorded, current)
    if not changes or accept:
        return ""
    return (f"run {run_name}: {'; '.join(changes)}, so its results may not be what this code learns; retrain it "
            "with --force, or keep its results with --accept-plugin-code (docs/extending.md)")


def accepting() -> bool:
    import os

    return os.environ.get(ACCEPT_VARIABLE, "") not in ("", "0")
