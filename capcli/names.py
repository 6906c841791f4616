"""Names that become folders of the store (experiment, env, arch): one rule, in a leaf module that the
config schema and the store both import (neither imports the other for it)."""

from __future__ import annotations

import re

SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
"""Names that become folders of the store: letters, digits, ``_ . -``; no separators, no ``..``, no leading dot."""


def check_name(key: str, value: object) -> None:
    """Raise ``ValueError`` unless ``value`` is safe as one path part of the store (``key`` names it)."""
    if not isinstance(value, str) or not SAFE_NAME.fullmatch(value) or ".." in value:
        raise ValueError(
            f"{key}={value!r} cannot name a store folder: use letters, digits and _ . - only "
            "(no '/', no '..', not starting with '.')"
        )
