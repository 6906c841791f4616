"""Reading episode files: a summary-first seeking reader that names the file when it is cut short.

Every reader checks the file ends in the MCAP magic and has a summary before touching
messages, so a truncated or corrupt file fails with ``EpisodeFileError`` (file name, what is
wrong, and ``capcli store repair FILE``) instead of a library traceback.
"""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from capcli.errors import UserError
from capcli.store.episodes_format import (
    EPISODE_TOPIC,
    IDENTITY_COLUMNS,
    MCAP_MAGIC,
    METADATA_NAME,
    STATE_TOPIC,
    EpisodeFileError,
    metadata_values,
)

_READ_ERRORS: tuple[type[BaseException], ...] = (struct.error, EOFError, ValueError, KeyError, UnicodeDecodeError)


def _read_errors() -> tuple[type[BaseException], ...]:
    from mcap.exceptions import McapError

    try:
        from zstandard import ZstdError

        return (McapError, ZstdError, *_READ_ERRORS)
    except ImportError:  # pragma: no cover
        return (McapError, *_READ_ERRORS)


class _Reader:
    """A seeking MCAP reader on an open file, after checking the file is complete."""

    def __init__(self, path: str | Path):
        from mcap.reader import make_reader

        self.path = Path(path)
        if not self.path.is_file():
            raise UserError(f"{self.path}: no such episode file (run `capcli evaluate --split ...` first)")
        self.file = open(self.path, "rb")
        try:
            size = self.file.seek(0, io.SEEK_END)
            self.file.seek(max(size - len(MCAP_MAGIC), 0))
            if size < 2 * len(MCAP_MAGIC) or self.file.read() != MCAP_MAGIC:
                raise EpisodeFileError(self.path, "it does not end with the MCAP magic bytes")
            self.file.seek(0)
            self.reader = make_reader(self.file)
            self.summary = self.reader.get_summary()
            if self.summary is None:
                raise EpisodeFileError(self.path, "it has no summary section")
        except _read_errors() as err:
            self.file.close()
            raise EpisodeFileError(self.path, f"{type(err).__name__}: {err}") from None
        except BaseException:
            self.file.close()
            raise

    def metadata(self) -> dict[str, Any]:
        for record in self.reader.iter_metadata():
            if record.name == METADATA_NAME:
                return metadata_values(record.metadata)
        raise EpisodeFileError(self.path, f"it has no '{METADATA_NAME}' metadata record")

    def messages(self, topic: str, **bounds: int) -> Iterator[bytes]:
        try:
            for _, _, message in self.reader.iter_messages(topics=[topic], log_time_order=False, **bounds):
                yield message.data
        except _read_errors() as err:
            raise EpisodeFileError(self.path, f"{type(err).__name__}: {err}") from None

    def __enter__(self) -> "_Reader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.file.close()


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``capcli`` metadata record, with config/teams/world decoded and seeds as ints."""
    with _Reader(path) as reader:
        return reader.metadata()


def read_summaries(path: str | Path) -> list[dict[str, Any]]:
    """The ``/episode`` messages of one file, in episode order."""
    with _Reader(path) as reader:
        return [json.loads(data) for data in reader.messages(EPISODE_TOPIC)]


def read_episodes(paths: Iterable[str | Path]) -> "pd.DataFrame":  # noqa: F821
    """One row per episode of every file, plus run identity columns and ``file``."""
    import pandas as pd

    rows: list[dict[str, Any]] = []
    for path in paths:
        with _Reader(path) as reader:
            meta = reader.metadata()
            identity = {key: meta.get(key) for key in IDENTITY_COLUMNS}
            identity["file"] = str(path)
            for data in reader.messages(EPISODE_TOPIC):
                row = json.loads(data)
                row.update(identity)
                rows.append(row)
    if not rows:
        return pd.DataFrame(columns=[*IDENTITY_COLUMNS, "file", "episode_index"])
    # Column lists, not a list of dicts: pandas infers list-valued columns from dict rows slowly.
    keys = list(dict.fromkeys(key for row in rows for key in row))
    return pd.DataFrame({key: [row.get(key) for row in rows] for key in keys})


def iter_steps(path: str | Path, episode: int) -> Iterator[dict[str, Any]]:
    """The ``/state`` messages of one episode (by ``episode_index``), arrays as numpy."""
    with _Reader(path) as reader:
        summaries = {s["episode_index"]: s for s in map(json.loads, reader.messages(EPISODE_TOPIC))}
        summary = summaries.get(episode)
        if summary is None:
            held = f"0..{max(summaries)}" if summaries else "none"
            raise UserError(f"{reader.path}: no episode {episode} in this file (it holds episodes {held})")
        bounds = {"starting_at": summary["log_time_start"], "ending_at": summary["log_time_end"]}
        for data in reader.messages(STATE_TOPIC, **bounds):
            step = json.loads(data)
            if step["episode_index"] != episode:
                continue
            for key in ("positions", "velocities", "loads"):
                step[key] = np.asarray(step[key], dtype=np.float64)
            if step["actions"] is not None:
                step["actions"] = np.asarray(step["actions"], dtype=np.int64)
            yield step


def count_episodes(path: str | Path) -> int:
    """Episodes in a file, from its summary statistics (nothing is decompressed)."""
    with _Reader(path) as reader:
        ids = [c.id for c in reader.summary.channels.values() if c.topic == EPISODE_TOPIC]
        return sum(reader.summary.statistics.channel_message_counts.get(i, 0) for i in ids)
