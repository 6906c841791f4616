#!/usr/bin/env python3
"""requirements/lock.txt: the exact set that CI and the README's two commands install (`pip install -c ...`).

    python .ci/lock.py check    # every requirement of pyproject.toml (each extra included) is met by the lock's
                                # pin, and the lock pins every package that capcli[dev] needs (exit 1 if not)
    python .ci/lock.py write    # write the lock from the running environment: capcli[dev]'s whole dependency
                                # closure, each at its installed version (run it in the CI venv after a change)

Needs `packaging` (in capcli[dev]) and Python 3.11 (tomllib). A local version label is dropped from a pin
(torch 2.13.0+cpu is pinned as torch==2.13.0, which pip meets with the CPU wheel where one lies in --find-links).
"""

from __future__ import annotations

import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements" / "lock.txt"
LOCKED_EXTRAS = ("dev",)
"""The extras whose closure the lock pins (dev takes every other extra but ray)."""


def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def requirements(extra: str | None = None) -> list[Requirement]:
    """pyproject's requirements: the base list (extra None) or one extra's."""
    table = project()
    return [Requirement(r) for r in (table["dependencies"] if extra is None else table["optional-dependencies"][extra])]


def read_lock(path: Path = LOCK) -> dict[str, Version]:
    pins: dict[str, Version] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        spec = list(req.specifier)
        if len(spec) != 1 or spec[0].operator != "==" or req.marker or req.extras:
            raise SystemExit(f"{path}:{number}: {line!r} is not a plain NAME==VERSION pin")
        pins[canonicalize_name(req.name)] = Version(spec[0].version)
    return pins


def applies(req: Requirement, extras: set[str]) -> bool:
    if req.marker is None:
        return True
    return any(req.marker.evaluate({**default_environment(), "extra": e}) for e in (extras or {""}))


def closure(extras: tuple[str, ...] = LOCKED_EXTRAS) -> dict[str, set[str]]:
    """{package: extras asked of it} for capcli with ``extras``, through the installed packages' metadata."""
    self_name = canonicalize_name(project()["name"])
    wanted: dict[str, set[str]] = {}
    todo: list[tuple[Requirement, set[str]]] = [(r, set()) for r in requirements()]
    seen_extras: set[str] = set()
    pending = list(extras)
    while pending:  # capcli's own extras, capcli[pettingzoo,...] inside dev included
        extra = pending.pop()
        if extra in seen_extras:
            continue
        seen_extras.add(extra)
        for req in requirements(extra):
            if canonicalize_name(req.name) == self_name:
                pending.extend(req.extras)
            else:
                todo.append((req, set()))
    while todo:
        req, _ = todo.pop()
        name = canonicalize_name(req.name)
        asked = set(req.extras)
        if name in wanted and asked <= wanted[name]:
            continue
        wanted.setdefault(name, set()).update(asked)
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            raise SystemExit(f"{name} (needed by capcli[{','.join(extras)}]) is not installed here; "
                             "install capcli[dev] first") from None
        for line in dist.requires or []:
            dep = Requirement(line)
            if applies(dep, wanted[name]):
                todo.append((dep, set()))
    return wanted


def installed_version(name: str) -> Version:
    return Version(Version(metadata.version(name)).public)


def write() -> None:
    names = sorted(closure())
    lines = ["# capcli's locked set: what CI and the README's two commands install (pip install -c this file).",
             "# Written by `python .ci/lock.py write` from the CI venv; `python .ci/lock.py check` compares it with",
             "# pyproject.toml. torch==2.13.0 is the CPU build where pip finds one in --find-links (this project's",
             "# machines); elsewhere add --extra-index-url https://download.pytorch.org/whl/cpu (or install a torch",
             "# first and leave it out of the constraints).",
             *[f"{n}=={installed_version(n)}" for n in names]]
    LOCK.parent.mkdir(exist_ok=True)
    LOCK.write_text("\n".join(lines) + "\n")
    print(f"{LOCK.relative_to(ROOT)}: {len(names)} pins")


def problems(pins: dict[str, Version]) -> list[str]:
    """What keeps the lock and pyproject from agreeing: a requirement the lock's pin does not meet, or a
    package that capcli[dev] requires and the lock does not pin."""
    found = []
    extras = [None, *project()["optional-dependencies"]]
    self_name = canonicalize_name(project()["name"])
    for extra in extras:
        where = "dependencies" if extra is None else f"optional-dependencies.{extra}"
        for req in requirements(extra):
            name = canonicalize_name(req.name)
            if name == self_name:
                continue
            if name not in pins:
                if extra is None or extra in LOCKED_EXTRAS or _in_dev(extra):
                    found.append(f"{where}: {req} is not pinned in {LOCK.name}")
                continue
            if not req.specifier.contains(pins[name], prereleases=True):
                found.append(f"{where}: {req} is not met by the lock's {name}=={pins[name]}")
    return found


def _in_dev(extra: str) -> bool:
    self_name = canonicalize_name(project()["name"])
    return any(extra in r.extras for r in requirements("dev") if canonicalize_name(r.name) == self_name)


def check() -> int:
    issues = problems(read_lock())
    for line in issues:
        print(f"lock check: {line}", file=sys.stderr)
    if not issues:
        print(f"lock check: {LOCK.relative_to(ROOT)} meets every requirement of pyproject.toml")
    return 1 if issues else 0


if __name__ == "__main__":
    if sys.argv[1:] == ["write"]:
        write()
    elif sys.argv[1:] in (["check"], []):
        sys.exit(check())
    else:
        sys.exit(__doc__)
