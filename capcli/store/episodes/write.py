"""Writing episode files: ``EpisodeWriter`` streams batches; ``write_episode_file`` writes one at once."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from capcli import __version__, stopping
from capcli.store.atomic import open_temp, publish, remove_stale_temps
from capcli.store.episodes.format import (
    CHUNK_SIZE,
    EPISODE_SCHEMA,
    EPISODE_TOPIC,
    METADATA_NAME,
    SCENE_TOPIC,
    STATE_DECIMALS,
    STATE_SCHEMA,
    STATE_TOPIC,
    encode_json,
    metadata_strings,
)


@dataclass
class EpisodeSteps:
    """The per-step record of one episode of ``L`` steps with ``N`` robots (time-major)."""

    positions: np.ndarray  # (L+1, N, 2): reset state, then after each step
    velocities: np.ndarray  # (L+1, N, 2)
    actions: np.ndarray  # (L, N) int
    rewards: np.ndarray  # (L,) team reward
    loads: np.ndarray  # (L+1, N, K); K = 0 for HSN

    @property
    def length(self) -> int:
        return len(self.rewards)


class EpisodeWriter:
    """Streams episodes into ``path`` (a temporary sibling until ``close``; removed on error).

    ``with EpisodeWriter(path, metadata, step_seconds=dt) as w: w.write_batch(summaries, steps,
    scenes)``. ``metadata`` is the ``capcli`` record (capcli version and git revision are
    added); its ``env`` and ``world`` (arena, zones) shape the ``/scene`` frames. Each batch's
    ``/episode`` messages go into chunks of their own after its ``/state`` and ``/scene`` messages.
    """

    def __init__(self, path: str | Path, metadata: dict[str, Any], step_seconds: float = 1.0):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(self.path)  # a killed writer's leftovers, never a live one's
        self.world = metadata.get("world")
        self.env = str(metadata.get("env", ""))
        self.step_ns = int(round(step_seconds * 1e9))
        self.num_episodes = 0
        self._clock = 0
        self._scene_channel: int | None = None
        self._file: IO[bytes] | None = None
        self._tmp: Path | None = None
        self._closed = False
        # Everything from creating the file on is undone by abort: a SIGTERM raised at any point of it (ours
        # raise ``Terminated`` where the process is) must not leave a temporary file behind.
        try:
            with stopping.postponed():
                self._file, self._tmp = open_temp(self.path)
            self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library=f"capcli/{__version__}")
            self._writer.add_metadata(METADATA_NAME, metadata_strings(metadata))
            self._channels = {
                EPISODE_TOPIC: self._json_channel(EPISODE_TOPIC, EPISODE_SCHEMA),
                STATE_TOPIC: self._json_channel(STATE_TOPIC, STATE_SCHEMA),
            }
        except BaseException:
            self.abort()
            raise

    def _json_channel(self, topic: str, schema: dict[str, Any]) -> int:
        schema_id = self._writer.register_schema(schema["title"], "jsonschema", encode_json(schema).encode())
        return self._writer.register_channel(topic, "json", schema_id)

    def _scene(self) -> int:
        if self._scene_channel is None:
            from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
            from mcap_protobuf.schema import register_schema

            schema_id = register_schema(self._writer, SceneUpdate)
            self._scene_channel = self._writer.register_channel(SCENE_TOPIC, "protobuf", schema_id)
        return self._scene_channel

    def write_batch(
        self,
        summaries: Sequence[dict[str, Any]],
        steps: Sequence[EpisodeSteps | None] | None = None,
        scenes: Sequence[bool] | None = None,
    ) -> None:
        """Append episodes: ``summaries[i]`` and optionally its ``steps[i]`` (None: summary only;
        ``scenes[i]``: draw it)."""
        if steps is not None and len(steps) != len(summaries):
            raise ValueError(f"got {len(summaries)} summaries but {len(steps)} step records")
        records = []
        for i, summary in enumerate(summaries):
            length = int(summary.get("steps", 0))
            start = self._clock
            record = dict(
                summary,
                episode_index=self.num_episodes,
                log_time_start=start,
                log_time_end=start + length * self.step_ns,
            )
            episode_steps = steps[i] if steps is not None else None
            if episode_steps is not None:
                if episode_steps.length != length:
                    raise ValueError(
                        f"episode {self.num_episodes}: summary says {length} steps, record has {episode_steps.length}"
                    )
                self._write_states(record, episode_steps, scene=bool(scenes[i]) if scenes is not None else False)
            records.append(record)
            self.num_episodes += 1
            self._clock = record["log_time_end"] + self.step_ns
        # Close the open per-step chunk so the summaries land in chunks of their own.
        self._writer.flush()
        channel = self._channels[EPISODE_TOPIC]
        for record in records:
            t = record["log_time_end"]
            self._writer.add_message(channel, t, encode_json(record).encode(), t)
        self._writer.flush()

    def _write_states(self, record: dict[str, Any], steps: EpisodeSteps, scene: bool) -> None:
        k, start = record["episode_index"], record["log_time_start"]
        positions = np.round(steps.positions.astype(np.float64), STATE_DECIMALS).tolist()
        velocities = np.round(steps.velocities.astype(np.float64), STATE_DECIMALS).tolist()
        loads = np.round(steps.loads.astype(np.float64), STATE_DECIMALS).tolist()
        actions = [None, *np.asarray(steps.actions, dtype=np.int64).tolist()]
        rewards = [None, *np.asarray(steps.rewards, dtype=np.float64).tolist()]
        channel, add = self._channels[STATE_TOPIC], self._writer.add_message
        if scene:
            from capcli.store.episodes.scene import SceneFrames

            scene_channel, frames = self._scene(), SceneFrames(self.env, self.world, record.get("capabilities", []), k)
        for t in range(steps.length + 1):
            now = start + t * self.step_ns
            message = {
                "episode_index": k, "step": t, "positions": positions[t], "velocities": velocities[t],
                "actions": actions[t], "reward": rewards[t], "loads": loads[t],
            }
            add(channel, now, encode_json(message).encode(), now)
            if scene:
                add(scene_channel, now, frames.frame(now, t, positions[t], loads[t]), now)

    def close(self) -> None:
        """Finish the file (summary, indexes), fsync it and move it to its final name."""
        if self._closed:
            return
        assert self._file is not None and self._tmp is not None
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            with stopping.postponed():  # published means finished: the name and the flag change together
                publish(self._tmp, self.path)
                self._closed = True
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._file is not None:
                self._file.close()  # flushes: on a full disk this raises, and the file must still go
        except OSError:
            pass
        finally:
            if self._tmp is not None:
                self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_episode_file(
    path: str | Path,
    metadata: dict[str, Any],
    summaries: list[dict[str, Any]],
    steps: list[dict[str, Any]] | None = None,
    scenes: Sequence[bool] | str | None = None,
    step_seconds: float = 1.0,
) -> Path:
    """Write a whole file at once. ``steps[i]``: dict of ``EpisodeSteps`` fields for episode i;
    ``scenes``: per-episode flags, or 'all' / 'none'."""
    records = (
        [s if isinstance(s, EpisodeSteps) else EpisodeSteps(**{k: np.asarray(v) for k, v in s.items()}) for s in steps]
        if steps
        else None
    )
    if isinstance(scenes, str):
        scenes = [scenes == "all"] * len(summaries)
    with EpisodeWriter(path, metadata, step_seconds=step_seconds) as writer:
        writer.write_batch(summaries, records, scenes)
    return Path(path)

