"""The episode-file format: topics, JSON Schemas, the ``capcli`` metadata record, and the error
every reader raises for a file it cannot read. Shared by the writer, readers and repair.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from capcli import __version__
from capcli.errors import UserError

EPISODE_TOPIC = "/episode"
STATE_TOPIC = "/state"
SCENE_TOPIC = "/scene"
METADATA_NAME = "capcli"
MCAP_MAGIC = b"\x89MCAP0\r\n"
CHUNK_SIZE = 1 << 20
STATE_DECIMALS = 4
"""Positions, velocities and loads are stored to 0.1 mm: plenty for replay, and compact."""

JSON_METADATA_KEYS = ("config", "teams", "world", "sizes", "env_seeds", "stochastic")
INT_METADATA_KEYS = ("seed", "split_seed", "episodes_per_team", "num_episodes", "checkpoint_steps")
IDENTITY_COLUMNS = ("experiment", "env", "arch", "seed", "split")

EPISODE_SCHEMA: dict[str, Any] = {
    "title": "capcli.Episode",
    "description": "Summary of one evaluation episode; env metrics and per-step series vary by env.",
    "type": "object",
    "properties": {
        "split": {"type": "string"},
        "team_index": {"type": "integer"},
        "team_size": {"type": "integer"},
        "episode": {"type": "integer", "description": "episode number within its team"},
        "episode_index": {"type": "integer", "description": "episode number within the file"},
        "capabilities": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "ids": {"type": "array", "items": {"type": "integer"}},
        "return": {"type": "number"},
        "steps": {"type": "integer"},
        "log_time_start": {"type": "integer"},
        "log_time_end": {"type": "integer"},
    },
    "required": ["episode_index", "team_index", "team_size", "return", "steps"],
    "additionalProperties": True,
}
_XY = {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}
STATE_SCHEMA = {
    "title": "capcli.State",
    "description": "State after `step` steps of one episode, and the actions/reward of that step.",
    "type": "object",
    "properties": {
        "episode_index": {"type": "integer"},
        "step": {"type": "integer"},
        "positions": _XY,
        "velocities": _XY,
        "actions": {"type": ["array", "null"], "items": {"type": "integer"}},
        "reward": {"type": ["number", "null"]},
        "loads": _XY,
    },
    "required": ["episode_index", "step", "positions", "velocities", "actions", "reward", "loads"],
}


def _numpy_to_json(value: Any) -> Any:
    """numpy scalars/arrays inside summaries -> JSON-ready Python values (called only for those)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot store {type(value).__name__} in an episode file: {value!r}")


encode_json = json.JSONEncoder(separators=(",", ":"), default=_numpy_to_json).encode
"""Compact JSON; numpy scalars and arrays inside summaries are converted."""


class EpisodeFileError(UserError):
    """An episode file that cannot be read: cut short or corrupt."""

    def __init__(self, path: Path, detail: str):
        super().__init__(
            f"{path}: episode file is truncated or corrupt ({detail}); salvage its complete "
            f"episodes with `capcli store repair {path}`, or re-run the evaluation with --force"
        )
        self.path = path


def metadata_strings(metadata: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata values are strings: JSON for structured values, plain text for the rest."""
    from capcli.provenance import git_revision

    out = {"capcli_version": __version__, "git_rev": git_revision()}
    for key, value in metadata.items():
        out[key] = value if isinstance(value, str) and key not in JSON_METADATA_KEYS else encode_json(value)
    return out


def metadata_values(strings: dict[str, str]) -> dict[str, Any]:
    """The metadata record's values (JSON ones decoded, ints as ints); ``ValueError`` naming the first key whose
    value is not what capcli writes there."""
    out: dict[str, Any] = dict(strings)
    for key in JSON_METADATA_KEYS:
        if key in out:
            try:
                out[key] = json.loads(out[key])
            except ValueError:
                raise ValueError(f"{key} is {out[key][:60]!r}, not JSON") from None
    for key in INT_METADATA_KEYS:
        if key in out:
            try:
                out[key] = int(out[key])
            except ValueError:
                raise ValueError(f"{key} is {out[key][:60]!r}, not an integer") from None
    for key in ("config", "world", "teams", "env_seeds"):
        if out.get(key) is not None and not isinstance(out[key], dict):
            raise ValueError(f"{key} is {str(out[key])[:60]!r}, not a mapping")
    # one level further, what the readers index into (a list where a mapping belongs was an AttributeError)
    sizes = out.get("sizes")
    if sizes is not None and (not isinstance(sizes, list) or not all(_is_int(v) for v in sizes)):
        raise ValueError(f"sizes is {str(sizes)[:60]!r}, not a list of team sizes")
    for size, team in (out.get("teams") or {}).items():
        if not isinstance(team, dict):
            raise ValueError(f"teams[{size!r}] is {str(team)[:60]!r}, not a mapping of capabilities and ids")
        for part in ("capabilities", "ids"):
            if part in team and not isinstance(team[part], list):
                raise ValueError(f"teams[{size!r}].{part} is {str(team[part])[:60]!r}, not a list")
    for size, seed in (out.get("env_seeds") or {}).items():
        if not _is_int(seed):
            raise ValueError(f"env_seeds[{size!r}] is {str(seed)[:60]!r}, not an integer")
    if "stochastic" in out and not isinstance(out["stochastic"], bool):
        raise ValueError(f"stochastic is {str(out['stochastic'])[:60]!r}, not true or false")
    return out


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


class EpisodeMetadataError(UserError):
    """An episode file whose metadata record is not what capcli writes (hand-edited, or not capcli's)."""

    def __init__(self, path: Path, detail: str):
        super().__init__(f"{path}: its metadata is not what capcli writes ({detail}); re-run the evaluation "
                         "with --force")
        self.path = path
