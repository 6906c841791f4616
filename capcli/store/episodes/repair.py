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

    from capcli.store.episodes.format import EPISODE_TOPIC, METADATA_NAME, metadata_values

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    out = Path(out) if out is not None else path.with_suffix(".repaired.mcap")
    if out.resolve() == path.resolve():
        raise UserError(f"--out must differ from the file being repaired ({path})")
    if not out.parent.is_dir():
        what = "is a file" if out.parent.exists() else "does not exist"
        raise UserError(f"cannot write {out}: the folder {out.parent} {what}; choose another --out")
    records, complete = _salvage(path)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    metadata = next((r.metadata for r in records if isinstance(r, Metadata) and r.name == METADATA_NAME), None)
    if metadata is None:
        what = "not even its header survived" if not records else "its metadata record did not survive"
        raise UserError(f"{path}: nothing to salvage ({what}, and it names the run and split); re-run the "
                        "evaluation with --force")
    try:
        metadata_values(metadata)
    except ValueError as err:  # the salvaged file would be refused by every reader
        raise UserError(f"{path}: its metadata is not what capcli writes ({err}); a salvaged copy would be "
                        "refused too: re-run the evaluation with --force") from None
    if not channels:  # channels are registered in the first chunk: the file was cut inside it
        raise UserError(f"{path}: its header and metadata survived, but no complete chunk of episodes did (the "
                        f"file is {path.stat().st_size:,} bytes, cut inside its first chunk); re-run the "
                        "evaluation with --force")
    episode_channel = next((c.id for c in channels.values() if c.topic == EPISODE_TOPIC), None)
    messages = [r for r in records if isinstance(r, Message) and r.channel_id in channels]
    summaries, unreadable = [], 0
    for m in messages:
        if m.channel_id == episode_channel:
            if _time_range(m.data) is None:
                unreadable += 1  # without its time range, its steps cannot be found: not salvageable
            else:
                summaries.append(m)
    if not summaries:
        why = f" ({unreadable} /episode summaries without a readable time range)" if unreadable else ""
        raise UserError(f"{path}: its metadata survived, but no complete episode did{why}; re-run the "
                        "evaluation with --force")

    ranges = np.array(sorted(_time_range(m.data) for m in summaries))  # type: ignore[type-var]
    others = [m for m in messages if m.channel_id != episode_channel]
    keep = _in_ranges(np.array([m.log_time for m in others], dtype=np.int64), ranges)
    steps = [m for m, k in zip(others, keep) if k]

    expected = metadata.get("num_episodes", "?")
    metadata = dict(metadata, repaired_from=str(path), num_episodes=str(len(summaries)))
    try:
        _write(out, metadata, schemas, channels, steps, summaries)
    except OSError as err:
        raise UserError(f"cannot write {out}: {err.strerror or err}; choose another --out (in a folder you can "
                        "write)") from None
    state = "was complete" if complete else "was truncated"
    dropped = f"; dropped {unreadable} /episode summaries without a readable time range" if unreadable else ""
    return (
        f"{path} {state}: salvaged {len(summaries)} of {expected} episodes ({len(steps)} step/scene "
        f"messages) into {out}{dropped}; to use it in place of the original: mv {out} {path}"
    )


def _time_range(data: bytes) -> tuple[int, int] | None:
    """An /episode summary's (log_time_start, log_time_end), or None when it has no readable one."""
    try:
        summary = json.loads(data)
        start, end = summary["log_time_start"], summary["log_time_end"]
    except (ValueError, KeyError, TypeError):
        return None
    ok = all(isinstance(t, int) and not isinstance(t, bool) for t in (start, end)) and start <= end
    return (start, end) if ok else None


def _write(out: Path, metadata: dict, schemas: dict, channels: dict, steps: list, summaries: list) -> None:
    from mcap.writer import CompressionType, Writer

    from capcli.store.episodes.format import CHUNK_SIZE, METADATA_NAME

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


def _in_ranges(times: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Which of ``times`` fall inside one of the sorted, disjoint closed ``ranges`` (E, 2)."""
    i = np.searchsorted(ranges[:, 0], times, side="right") - 1
    return (i >= 0) & (times <= ranges[np.maximum(i, 0), 1])
