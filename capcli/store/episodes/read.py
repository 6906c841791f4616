"""Reading episode files: a summary-first seeking reader that names the file when it is cut short.

Every reader checks the file ends in the MCAP magic and has a summary before touching
messages, so a truncated or corrupt file fails with ``EpisodeFileError`` (file name, what is
wrong, and ``capcli store repair FILE``) instead of a library traceback.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from capcli.errors import UserError
from capcli.store.episodes.format import (
    EPISODE_SCHEMA,
    EPISODE_TOPIC,
    IDENTITY_COLUMNS,
    MCAP_MAGIC,
    METADATA_NAME,
    STATE_TOPIC,
    EpisodeFileError,
    EpisodeMetadataError,
    metadata_values,
)

if TYPE_CHECKING:  # pandas and pyarrow load only when a reader needs them
    import pandas as pd
    import pyarrow as pa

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
            self.reader = make_reader(self.file, validate_crcs=True)
            summary = self.reader.get_summary()
            if summary is None:
                raise EpisodeFileError(self.path, "it has no summary section")
            self.summary = summary
        except _read_errors() as err:
            self.file.close()
            raise EpisodeFileError(self.path, f"{type(err).__name__}: {err}") from None
        except BaseException:
            self.file.close()
            raise

    def metadata(self) -> dict[str, Any]:
        for record in self.reader.iter_metadata():
            if record.name == METADATA_NAME:
                try:
                    return metadata_values(record.metadata)
                except ValueError as err:
                    raise EpisodeMetadataError(self.path, str(err)) from None
        raise EpisodeFileError(self.path, f"it has no '{METADATA_NAME}' metadata record")

    def messages(self, topic: str, starting_at: int | None = None, ending_at: int | None = None) -> Iterator[bytes]:
        try:
            for _, _, message in self.reader.iter_messages(topics=[topic], log_time_order=False,
                                                           starting_at=starting_at, ending_at=ending_at):
                yield message.data
        except _read_errors() as err:
            raise EpisodeFileError(self.path, f"{type(err).__name__}: {err}") from None

    def all_messages(self, topic: str) -> list[bytes]:
        """Every message of ``topic``, in file order, as ``messages`` gives them: each chunk's
        records are split in one tight loop (the library builds an object per record, which was
        most of a report's reading time). Layouts other than the writer's take ``messages``."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk

        ids = {c.id for c in self.summary.channels.values() if c.topic == topic}
        indexes = self.summary.chunk_indexes
        if (
            not ids
            or not indexes
            or any(not c.message_index_offsets or c.compression not in ("zstd", "") for c in indexes)
        ):
            return list(self.messages(topic))
        out: list[bytes] = []
        try:
            import zstandard

            for index in indexes:
                if ids.isdisjoint(index.message_index_offsets):
                    continue
                self.file.seek(index.chunk_start_offset + 1 + 8)  # past the record's opcode and length
                chunk = Chunk.read(ReadDataStream(self.file))
                try:
                    data = (
                        zstandard.decompress(chunk.data, chunk.uncompressed_size)
                        if chunk.compression == "zstd"
                        else chunk.data
                    )
                except zstandard.ZstdError as err:
                    raise EpisodeFileError(
                        self.path, f"the chunk at byte {index.chunk_start_offset} does not decompress ({err})"
                    ) from None
                if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                    raise EpisodeFileError(
                        self.path,
                        f"the chunk at byte {index.chunk_start_offset} fails its CRC check (stored "
                        f"{chunk.uncompressed_crc:08x}, computed {zlib.crc32(data):08x})",
                    )
                out += _chunk_messages(data, ids)
        except _read_errors() as err:
            raise EpisodeFileError(self.path, f"{type(err).__name__}: {err}") from None
        return out

    def __enter__(self) -> _Reader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.file.close()


_RECORD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_OPCODE = 0x05
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_messages(data: bytes, channels: set[int]) -> list[bytes]:
    """The data of the message records of ``channels`` in a decompressed chunk, in order."""
    out, pos, end = [], 0, len(data)
    while pos < end:
        opcode, length = _RECORD.unpack_from(data, pos)
        start, pos = pos + _RECORD.size, pos + _RECORD.size + length
        if pos > end:
            raise ValueError(f"a chunk record of {length} bytes runs past the end of its chunk")
        if opcode == _MESSAGE_OPCODE:
            if length < _MESSAGE_HEADER.size:
                raise ValueError(f"a message record of {length} bytes is shorter than its header")
            if _MESSAGE_HEADER.unpack_from(data, start)[0] in channels:
                out.append(data[start + _MESSAGE_HEADER.size:pos])
    return out


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``capcli`` metadata record, with config/teams/world decoded and seeds as ints."""
    with _Reader(path) as reader:
        return reader.metadata()


def read_summaries(path: str | Path) -> list[dict[str, Any]]:
    """The ``/episode`` messages of one file, in episode order."""
    with _Reader(path) as reader:
        messages = reader.all_messages(EPISODE_TOPIC)
    return _objects(messages, Path(path))


def read_episode_table(path: str | Path) -> pa.Table:
    """One file's episodes as an Arrow table: a row per ``/episode`` message (list fields as Arrow
    lists), then the run identity columns from its metadata and ``file``.

    The messages are parsed by Arrow in one pass (several times faster than ``json.loads`` per
    message). Arrow infers each file's types on its own; identity columns get fixed types here and
    ``concat_episode_tables`` reconciles the rest, so files concatenate however their values fell.
    """
    import pyarrow as pa

    with _Reader(path) as reader:
        meta = reader.metadata()
        messages = reader.all_messages(EPISODE_TOPIC)
    table = _parse_messages(messages, Path(path))
    _check_numbers(table, Path(path))
    for key in IDENTITY_COLUMNS:
        value = meta.get(key)
        column = pa.array([value] * table.num_rows, pa.int64() if key == "seed" else pa.string())
        if key in table.column_names:  # the metadata is the file's identity, as for every row
            table = table.set_column(table.column_names.index(key), key, column)
        else:
            table = table.append_column(key, column)
    return table.append_column("file", pa.array([str(path)] * table.num_rows, pa.string()))


NUMERIC_FIELDS = tuple(k for k, v in EPISODE_SCHEMA["properties"].items() if v.get("type") in ("integer", "number"))
"""The ``/episode`` fields the schema declares as numbers: what the statistics compute on."""


def _check_numbers(table: pa.Table, path: Path) -> None:
    """``UserError`` naming the file and the field when a field the schema declares numeric holds anything else
    (text, true/false): one such file made the whole report fail on a type, so readers skip it by name."""
    import pyarrow as pa

    for name in NUMERIC_FIELDS:
        if name in table.column_names:
            kind = table[name].type
            if not (pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_null(kind)):
                example = next((v for v in map(_json_value, table[name].to_pylist())
                                if not isinstance(v, (int, float)) or isinstance(v, bool)), table[name][0].as_py())
                raise UserError(f"{path}: /episode field {name!r} holds {example!r} where the format has a number; "
                                "the file was not written by capcli as it is: re-run the evaluation with --force")


def _json_value(value: Any) -> Any:
    """A value as the message held it (``_table_from_rows`` keeps a column of mixed kinds as JSON text)."""
    try:
        return json.loads(value) if isinstance(value, str) else value
    except ValueError:
        return value


def _parse_messages(messages: list[bytes], path: Path) -> pa.Table:
    import pyarrow as pa
    import pyarrow.json as pj

    if not messages:
        return pa.table({})
    try:
        table = pj.read_json(io.BytesIO(b"\n".join(messages)))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):  # NaN / Infinity, ragged values, ...
        return _table_from_rows(_objects(messages, path))
    if table.num_rows != len(messages) or any(_inferred_from_text(f.type) for f in table.schema):
        return _table_from_rows(_objects(messages, path))
    return table


def _objects(messages: list[bytes], path: Path) -> list[dict[str, Any]]:
    """Each ``/episode`` message decoded; ``UserError`` naming the file and the message that is not a JSON
    object (a list there was a TypeError deep in the table builder)."""
    out = []
    for k, data in enumerate(messages):
        try:
            value = json.loads(data)
        except ValueError as err:
            raise UserError(f"{path}: /episode message {k} is not JSON ({err}); the file was not written by capcli "
                            "as it is: re-run the evaluation with --force") from None
        if not isinstance(value, dict):
            kinds = {list: "an array", str: "text", bool: "true or false", type(None): "null"}
            kind = kinds.get(type(value), "a number")
            raise UserError(f"{path}: /episode message {k} is {kind}, not a JSON object; the file was not written by "
                            "capcli as it is: re-run the evaluation with --force")
        out.append(value)
    return out


def _inferred_from_text(t: pa.DataType) -> bool:
    """Arrow turns ISO-date-like strings into timestamps; such a file takes the exact path."""
    import pyarrow as pa

    if pa.types.is_timestamp(t):
        return True
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return _inferred_from_text(t.value_type)
    if pa.types.is_struct(t):
        return any(_inferred_from_text(t.field(i).type) for i in range(t.num_fields))
    return False


def _table_from_rows(rows: list[dict[str, Any]]) -> pa.Table:
    """The exact (slow) path: Python values per column; a column Arrow cannot type (ragged
    nesting, mixed kinds) is kept as JSON text."""
    import pyarrow as pa

    keys = list(dict.fromkeys(key for row in rows for key in row))
    columns = {}
    for key in keys:
        values = [row.get(key) for row in rows]
        try:
            columns[key] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
            columns[key] = pa.array([None if v is None else json.dumps(v) for v in values], pa.string())
    return pa.table(columns)


def concat_episode_tables(tables: list[pa.Table]) -> pa.Table:
    """Tables of several files as one: numeric types promoted (int + float -> float), a field of
    nulls takes the others' type; a list field whose nesting differs between files (capabilities
    of 1-D and 2-D robots) becomes JSON text in every file."""
    import pyarrow as pa

    types: dict[str, set] = {}
    for t in tables:
        for f in t.schema:
            types.setdefault(f.name, set()).add(f.type)
    nested = {name for name, ts in types.items() if any(pa.types.is_list(x) for x in ts)}
    clash = {name for name in nested if len({d for d in map(_list_depth, types[name]) if d is not None}) > 1}
    if clash:
        tables = [_as_json_text(t, clash) for t in tables]
    return pa.concat_tables(tables, promote_options="permissive")


def _list_depth(t: pa.DataType) -> int | None:
    """How deep lists nest; None where nulls leave it open (all values null or empty lists)."""
    import pyarrow as pa

    if pa.types.is_null(t):
        return None
    if not pa.types.is_list(t):
        return 0
    inner = _list_depth(t.value_type)
    return None if inner is None else 1 + inner


def _as_json_text(table: pa.Table, names: set[str]) -> pa.Table:
    import pyarrow as pa

    for name in names & set(table.column_names):
        if pa.types.is_string(table[name].type):  # already text (the exact path's ragged values)
            continue
        text = pa.array([None if v is None else json.dumps(v) for v in table[name].to_pylist()], pa.string())
        table = table.set_column(table.column_names.index(name), name, text)
    return table


def read_episodes(paths: Iterable[str | Path]) -> pd.DataFrame:
    """One row per episode of every file, plus run identity columns and ``file``; list fields
    as Python lists (``read_episode_table`` keeps them as Arrow lists)."""
    import pandas as pd
    import pyarrow as pa

    tables = [t for t in map(read_episode_table, paths) if t.num_rows]
    if not tables:
        return pd.DataFrame(columns=[*IDENTITY_COLUMNS, "file", "episode_index"])
    table = concat_episode_tables(tables)
    frame = table.to_pandas(types_mapper=lambda t: pd.ArrowDtype(t) if pa.types.is_list(t) else None)
    for name, t in zip(table.column_names, table.schema.types):
        if pa.types.is_list(t):
            frame[name] = pd.Series(table[name].to_pylist(), index=frame.index, dtype=object)
    return frame


def iter_steps(path: str | Path, episode: int) -> Iterator[dict[str, Any]]:
    """The ``/state`` messages of one episode (by ``episode_index``), arrays as numpy."""
    summaries = {s.get("episode_index"): s for s in read_summaries(path)}
    summary = summaries.get(episode)
    if summary is None:
        numbers = [k for k in summaries if isinstance(k, int)]
        held = f"0..{max(numbers)}" if numbers else "none"
        raise UserError(f"{path}: no episode {episode} in this file (it holds episodes {held})")
    start, end = summary.get("log_time_start"), summary.get("log_time_end")
    if not (isinstance(start, int) and isinstance(end, int)) or isinstance(start, bool) or isinstance(end, bool):
        raise UserError(f"{path}: episode {episode}'s summary has no log_time_start/log_time_end (where its steps "
                        "are), not what capcli writes; re-run the evaluation with --force")
    with _Reader(path) as reader:
        for data in reader.messages(STATE_TOPIC, starting_at=start, ending_at=end):
            try:
                step = json.loads(data)
                if step["episode_index"] != episode:
                    continue
                for key in ("positions", "velocities", "loads"):
                    step[key] = np.asarray(step[key], dtype=np.float64)
                if step["actions"] is not None:
                    step["actions"] = np.asarray(step["actions"], dtype=np.int64)
            except (KeyError, TypeError, ValueError) as err:
                raise UserError(f"{path}: a /state message of episode {episode} is not what capcli writes "
                                f"({type(err).__name__}: {err}); re-run the evaluation with --force") from None
            yield step


def count_episodes(path: str | Path) -> int:
    """Episodes in a file, from its summary statistics (nothing is decompressed)."""
    with _Reader(path) as reader:
        ids = [c.id for c in reader.summary.channels.values() if c.topic == EPISODE_TOPIC]
        statistics = reader.summary.statistics
        if statistics is None:  # capcli's writer always writes one
            raise EpisodeFileError(reader.path, "its summary has no statistics record")
        return sum(statistics.channel_message_counts.get(i, 0) for i in ids)
