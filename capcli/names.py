"""Names that become folders of the store (experiment, env, arch): one rule, in a leaf module that the
config schema and the store both import (neither imports the other for it)."""

from __future__ import annotations

import re

SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
"""Names that become folders of the store: letters, digits, ``_ . -``; no separators, no ``..``, no leading dot."""
NAME_MAX = 255
"""Bytes in one folder name on the file systems a store lives on (ext4, xfs, NFS, tmpfs)."""


def check_name(key: str, value: object) -> None:
    """Raise ``ValueError`` unless ``value`` is safe as one path part of the store (``key`` names it): the safe
    characters, and no longer than a folder name may be (longer, the job died at its first mkdir, and the
    sweep's "re-run the same command to resume" could not help; issue 29 §17)."""
    if not isinstance(value, str) or not SAFE_NAME.fullmatch(value) or ".." in value:
        raise ValueError(
            f"{key}={value!r} cannot name a store folder: use letters, digits and _ . - only "
            "(no '/', no '..', not starting with '.')"
        )
    if len(value.encode("utf-8")) > NAME_MAX:
        raise ValueError(f"{key} is {len(value.encode('utf-8'))} bytes long, and it names a folder of the store, "
                         f"which may be at most {NAME_MAX}; give a shorter {key}")
