"""The names inside a run's layout that carry settings: a sweep's setting folder (``setting_name``) and an
episode file evaluated at other env settings (``eval_name``). ``store.runs`` re-exports them."""

from __future__ import annotations

import json
import re
from typing import Any

SETTING_VALUE = re.compile(r"[A-Za-z0-9_.+-]{1,40}")
"""Values spelled out in a setting's folder name; any other value (or too long a name) gives a digest."""
MAX_SETTING_NAME = 120


def setting_name(setting: dict[str, Any]) -> str:
    """The folder name of a sweep's setting ({dotted key: value}): ``algo.ent_coef=0.05,env.variant=paper``
    (keys sorted), or ``setting=<sha256[:12]>`` when a value is not a plain word or the name would be long
    (run.json's ``setting`` then says which values it stands for). '' for no setting. Always holds '=',
    which no experiment, env or arch name may, so the layout stays unambiguous."""
    if not setting:
        return ""
    parts = [f"{k}={_spelled(v)}" for k, v in sorted(setting.items())]
    name = ",".join(parts)
    if len(name) <= MAX_SETTING_NAME and all(SETTING_VALUE.fullmatch(p.split("=", 1)[1]) for p in parts):
        return name
    import hashlib

    return "setting=" + hashlib.sha256(json.dumps(setting, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _spelled(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    return str(value)


EVAL_VARIANT = "@"
"""Separates a split from the env settings it was evaluated at: ``new-teams@comm_radius=0.6``."""


def eval_name(split: str, comm_radius: float | None | str = "as-trained") -> str:
    """An episode file's stem: the split, and the communication radius it was evaluated at when that is not
    the one the run was trained with (``None``: all pairs, spelled ``full``)."""
    if comm_radius == "as-trained":
        return split
    return f"{split}{EVAL_VARIANT}comm_radius={'full' if comm_radius is None else _spelled(float(comm_radius))}"


def parse_eval_name(name: str) -> tuple[str, dict[str, float | None]] | None:
    """``eval_name``'s inverse: (split, {env key: value}), or None for a name it did not make."""
    split, sep, rest = name.partition(EVAL_VARIANT)
    if not sep:
        return split, {}
    key, eq, value = rest.partition("=")
    if key != "comm_radius" or not eq:
        return None
    if value == "full":
        return split, {"env.comm_radius": None}
    try:
        radius = float(value)
    except ValueError:
        return None
    return (split, {"env.comm_radius": radius}) if radius > 0 and _spelled(radius) == value else None


def is_setting_name(part: str) -> bool:
    return "=" in part and "/" not in part and not part.startswith(".") and ".." not in part
