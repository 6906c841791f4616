"""``capcli store repair``: salvage the complete episodes of an episode file that was cut short.

A file cut short has no summary, so it is read front to back; every complete chunk comes out.
An episode is complete when its ``/episode`` summary survived: summaries follow the per-step
messages of their batch, so its ``/state`` and ``/scene`` messages (found by the summary's
log-time range) are all there too. Those are copied into a new, valid file; nothing is
decoded but the summaries.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from capcli.errors import UserError
from capcli.store.atomic import atomic_open


def _salvage(path: Path) -> tuple[list[Any], bool]:
    """Every record readable from the front of ``path``, and whether the file was complete."""
    from mcap.exceptions import McapError
    from mcap.records import Footer
    from mcap.stream_reader import StreamReader
    from zstandard import ZstdError

    records: list[Any] = []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                records.append(record)
            return records, any(isinstance(r, Footer) for r in records)
        except (McapError, ZstdError, struct.error, EOFError, ValueError, UnicodeDecodeError):
            return records, False


def repair(path: str | Path, out: str | Path | None = None) -> str:
    """Write the complete episodes of ``path`` to ``out`` (default ``FILE.repaired.mcap``)."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    from capcli.store.episodes.format import CHUNK_SIZE, EPISODE_TOPIC, METADATA_NAME

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    out = Path(out) if out is not None else path.with_suffix(".repaired.mcap")
    if out.resolve() == path.resolve():
        raise UserError(f"--out must differ from the file being repaired ({path})")
    records, complete = _salvage(path)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    metadata = next((r.metadata for r in records if isinstance(r, Metadata) and r.name == METADATA_NAME), None)
    if metadata is None or not channels:
        raise UserError(
            f"{path}: nothing to salvage (not even its header and metadata survived); re-run the evaluation"
        )
    episode_channel = next((c.id for c in channels.values() if c.topic == EPISODE_TOPIC), None)
    messages = [r for r in records if isinstance(r, Message) and r.channel_id in channels]
    summaries = [m for m in messages if m.channel_id == episode_channel]
    if not summaries:
        raise UserError(f"{path}: no complete episode survived; re-run the evaluation with --force")

    ranges = np.array(sorted((s["log_time_start"], s["log_time_end"]) for s in (json.loads(m.data) for m in summaries)))
    others = [m for m in messages if m.channel_id != episode_channel]
    keep = _in_ranges(np.array([m.log_time for m in others], dtype=np.int64), ranges)
    steps = [m for m, k in zip(others, keep) if k]

    expected = metadata.get("num_episodes", "?")
    metadata = dict(metadata, repaired_from=str(path), num_episodes=str(len(summaries)))
    with atomic_open(out, "wb") as f:
        writer = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start(profile="", library="capcli repair")
        writer.add_metadata(METADATA_NAME, metadata)
        schema_ids = {old: writer.register_schema(s.name, s.encoding, s.data) for old, s in schemas.items()}
        channel_ids = {
            old: writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata)
            for old, c in channels.items()
        }
        for m in steps:
            writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        writer.flush()  # summaries in chunks of their own, as the evaluator writes them
        for m in summaries:
            writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        writer.finish()
    state = "was complete" if complete else "was truncated"
    return (
        f"{path} {state}: salvaged {len(summaries)} of {expected} episodes ({len(steps)} step/scene "
        f"messages) into {out}; to use it in place of the original: mv {out} {path}"
    )


def _in_ranges(times: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Which of ``times`` fall inside one of the sorted, disjoint closed ``ranges`` (E, 2)."""
    i = np.searchsorted(ranges[:, 0], times, side="right") - 1
    return (i >= 0) & (times <= ranges[np.maximum(i, 0), 1])
