"""Shared parts of the fault-injection tests (test_faults*.py): the trained-and-evaluated smoke store that
conftest.py builds once and each test breaks a copy of, and the ways to break its files."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.orchestration.config import compose
from capcli.orchestration.sweep import train_run
from capcli.store.runs import RunDir, find_runs

runner = CliRunner()
SMOKE = ["experiment=smoke", "hydra/job_logging=none", "hydra/hydra_logging=none"]
SPLIT = "new-teams"
EVAL_ARGS = ["--split", SPLIT, "--teams", "2", "--episodes", "2", "--sizes", "4"]


def cli(*args: str):
    return runner.invoke(app, list(args))


def train_in_process(root: Path, *overrides: str) -> dict:
    return train_run(compose(["experiment=smoke", f"store.root={root}", *overrides]))


def evaluate(root: Path, *extra: str):
    return cli("evaluate", "--store", str(root), *EVAL_ARGS, *extra)


def build_store(root: Path) -> Path:
    """A store with one done, evaluated smoke run (conftest.py's ``fault_store`` builds it once)."""
    assert train_in_process(root)["status"] == "done"
    result = evaluate(root)
    assert result.exit_code == 0, result.output
    return root


def copy_store(template: Path, tmp_path: Path) -> Path:
    root = tmp_path / "store"
    shutil.copytree(template, root)
    return root


def the_run(root: Path) -> RunDir:
    (run,) = find_runs(root)
    return run


def flip_checkpoint_bit(path: Path) -> int:
    """Flip an exponent bit of the output head's bias (storage data/9) in a real checkpoint; returns the offset."""
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if i.filename.endswith("/data/9"))
    raw = bytearray(path.read_bytes())
    name_len = int.from_bytes(raw[info.header_offset + 26:info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28:info.header_offset + 30], "little")
    offset = info.header_offset + 30 + name_len + extra_len + 3
    raw[offset] ^= 0x40
    path.write_bytes(bytes(raw))
    return offset


def flip_episode_bit(path: Path) -> int:
    """Flip bit 0 of the byte 70 bytes into the compressed data of the ``/episode`` chunk; returns the offset."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ids = {c.id for c in summary.channels.values() if c.topic == "/episode"}
    index = next(i for i in summary.chunk_indexes if not ids.isdisjoint(i.message_index_offsets))
    # opcode, length, start, end, uncompressed size, crc, compression string, records length
    offset = index.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(index.compression) + 8 + 70
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x01
    path.write_bytes(bytes(raw))
    return offset


def rewrite_episode_file(path: Path, metadata: dict[str, str] | None = None, summary=None) -> None:
    """Rewrite an episode file record by record: metadata strings replaced by ``metadata``, each /episode
    summary passed through ``summary`` (a function of the decoded dict): valid CRCs, hostile content."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    with open(path, "rb") as f:
        records = list(StreamReader(f).records)
    channels = {r.id: r for r in records if isinstance(r, Channel)}  # the summary section repeats them
    episode = next(c.id for c in channels.values() if c.topic == "/episode")
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start()
        unique = {r.id: r for r in records if isinstance(r, Schema)}
        schemas = {i: writer.register_schema(r.name, r.encoding, r.data) for i, r in unique.items()}
        ids = {c.id: writer.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata)
               for c in channels.values()}
        for r in records:
            if isinstance(r, Metadata):
                writer.add_metadata(r.name, {**r.metadata, **(metadata or {})})
            elif isinstance(r, Message):
                data = r.data
                if r.channel_id == episode and summary is not None:
                    data = json.dumps(summary(json.loads(data))).encode()
                writer.add_message(ids[r.channel_id], r.log_time, data, r.publish_time, r.sequence)
        writer.finish()


def no_traceback(result) -> None:
    assert "Traceback" not in result.output, result.output


def flat_text(text: str) -> str:
    """Table output without its borders and wrapping."""
    return "".join(ch for ch in text if not ch.isspace() and ch not in "│┃")


def bind_read_only(path: Path):
    """Make ``path`` read-only: a read-only bind mount when root, else permissions. Returns an undo function."""
    if os.geteuid() == 0:
        try:
            subprocess.run(["mount", "--bind", str(path), str(path)], check=True, capture_output=True)
        except (OSError, subprocess.CalledProcessError) as err:
            pytest.skip(f"root, but cannot bind-mount here ({err}); a read-only store cannot be made")
        try:
            subprocess.run(["mount", "-o", "remount,ro,bind", str(path)], check=True, capture_output=True)
        except subprocess.CalledProcessError as err:
            subprocess.run(["umount", str(path)], check=False)
            pytest.skip(f"cannot remount read-only ({err.stderr!r})")
        return lambda: subprocess.run(["umount", str(path)], check=False)
    modes = {}
    for p in [path, *path.rglob("*")]:
        modes[p] = p.stat().st_mode
        p.chmod(modes[p] & ~0o222)
    return lambda: [p.chmod(m) for p, m in modes.items()]


HOLD_EVAL_LOCK = """
import sys, time
from capcli.store.runs import RunDir
with RunDir(__import__('pathlib').Path(sys.argv[1])).eval_lock(sys.argv[2]):
    print('held', flush=True)
    time.sleep(60)
"""
