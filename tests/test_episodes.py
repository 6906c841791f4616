"""Episode files: round trips through real MCAP files, the official readers, truncation and repair."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capcli.errors import UserError
from capcli.store.episodes import (
    EPISODE_TOPIC,
    EpisodeFileError,
    EpisodeSteps,
    EpisodeWriter,
    iter_steps,
    read_episodes,
    read_metadata,
    repair,
    write_episode_file,
)

META = {
    "env": "hmt", "arch": "ca_gnn", "seed": 3, "split": "new-robots", "experiment": "exp",
    "split_seed": 2023, "config": {"env": {"name": "hmt"}, "seed": 3}, "num_episodes": 60,
    "teams": {"3": {"capabilities": [[[0.2, 0.8]] * 3], "ids": [[-1, -1, -1]]}},
}


def _episode(rng: np.random.Generator, index: int, n: int = 3) -> tuple[dict, EpisodeSteps]:
    length = int(rng.integers(5, 12))
    steps = EpisodeSteps(
        positions=rng.uniform(-1, 1, (length + 1, n, 2)),
        velocities=rng.uniform(-0.2, 0.2, (length + 1, n, 2)),
        actions=rng.integers(0, 5, (length, n)),
        rewards=rng.normal(size=length),
        loads=rng.uniform(0, 1, (length + 1, n, 2)),
    )
    summary = {
        "split": "new-robots", "team_index": index // 2, "team_size": n, "episode": index % 2,
        "capabilities": rng.uniform(0, 1, (n, 2)).tolist(), "ids": [-1] * n,
        "return": float(steps.rewards.sum()), "steps": length, "quota_met": bool(index % 3),
        "lumber_remaining_by_step": rng.uniform(-0.5, 1, 100).tolist(),
    }
    return summary, steps


def _write(path: Path, batches: int = 3, per_batch: int = 20, scenes: bool = True) -> list[tuple[dict, EpisodeSteps]]:
    rng = np.random.default_rng(0)
    episodes = []
    with EpisodeWriter(path, META, step_seconds=0.1) as writer:
        for b in range(batches):
            batch = [_episode(rng, b * per_batch + i) for i in range(per_batch)]
            writer.write_batch(
                [s for s, _ in batch], [st for _, st in batch], [scenes and i % 2 == 0 for i in range(per_batch)]
            )
            episodes += batch
    return episodes


def test_round_trip_summaries_steps_and_metadata(tmp_path: Path) -> None:
    path = tmp_path / "eval" / "new-robots.mcap"
    episodes = _write(path)
    df = read_episodes([path])
    assert len(df) == 60 and list(df["episode_index"]) == list(range(60))
    for (summary, _), (_, row) in zip(episodes, df.iterrows()):
        assert row["return"] == summary["return"] and row["steps"] == summary["steps"]
        assert row["capabilities"] == summary["capabilities"]
        assert row["lumber_remaining_by_step"] == summary["lumber_remaining_by_step"]
    assert set(df["arch"]) == {"ca_gnn"} and set(df["seed"]) == {3} and set(df["file"]) == {str(path)}
    # log time is simulated time, increasing through the file, one step of gap between episodes
    assert (df["log_time_start"].diff().dropna() > 0).all()
    assert (df["log_time_start"].iloc[1:].to_numpy() == df["log_time_end"].iloc[:-1].to_numpy() + 100_000_000).all()

    meta = read_metadata(path)
    assert meta["config"] == META["config"] and meta["teams"] == META["teams"] and meta["seed"] == 3
    assert meta["capcli_version"] and meta["git_rev"]

    k = 37
    summary, steps = episodes[k]
    got = list(iter_steps(path, k))
    assert [s["step"] for s in got] == list(range(steps.length + 1))
    assert got[0]["actions"] is None and got[0]["reward"] is None
    np.testing.assert_allclose(np.stack([s["positions"] for s in got]), steps.positions, atol=1e-4)
    np.testing.assert_allclose(np.stack([s["loads"] for s in got]), steps.loads, atol=1e-4)
    np.testing.assert_array_equal(np.stack([s["actions"] for s in got[1:]]), steps.actions)
    assert sum(s["reward"] for s in got[1:]) == pytest.approx(summary["return"])
    with pytest.raises(UserError, match="no episode 60"):
        list(iter_steps(path, 60))


def test_official_reader_statistics_and_topic_separated_chunks(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path = tmp_path / "f.mcap"
    episodes = _write(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    counts = {topics[c]: n for c, n in summary.statistics.channel_message_counts.items()}
    n_states = sum(st.length + 1 for _, st in episodes)
    n_scenes = sum(st.length + 1 for i, (_, st) in enumerate(episodes) if i % 2 == 0)
    assert counts == {"/episode": 60, "/state": n_states, "/scene": n_scenes}
    assert {s.name for s in summary.schemas.values()} == {"capcli.Episode", "capcli.State", "foxglove.SceneUpdate"}
    # reading /episode must touch no chunk holding per-step data
    for chunk in summary.chunk_indexes:
        chunk_topics = {topics[c] for c in chunk.message_index_offsets}
        assert chunk_topics == {"/episode"} or EPISODE_TOPIC not in chunk_topics
        assert chunk.compression == "zstd"


def test_scene_decodes_as_official_foxglove_scene_update(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "f.mcap"
    episodes = _write(path, batches=1, per_batch=2)
    with open(path, "rb") as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/scene"]))
    assert len(decoded) == episodes[0][1].length + 1  # only episode 0 has a scene
    schema, _, message, update = decoded[3]
    assert schema.name == "foxglove.SceneUpdate" and type(update).DESCRIPTOR.full_name == "foxglove.SceneUpdate"
    world, robots = update.entities
    assert world.timestamp.ToNanoseconds() == message.log_time == robots.timestamp.ToNanoseconds()
    assert len(world.cylinders) == 3  # lumber depot, concrete depot, site
    assert len(robots.spheres) == 3
    np.testing.assert_allclose(
        [s.pose.position.x for s in robots.spheres], episodes[0][1].positions[3, :, 0], atol=1e-4
    )


def test_hsn_scene_has_sensing_discs_of_diameter_two_radii(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "hsn.mcap"
    radii = [[0.2], [0.45]]
    summary = {"team_index": 0, "team_size": 2, "capabilities": radii, "ids": [0, 1], "return": 0.0, "steps": 1}
    steps = {"positions": np.zeros((2, 2, 2)), "velocities": np.zeros((2, 2, 2)), "actions": np.zeros((1, 2)),
             "rewards": np.zeros(1), "loads": np.zeros((2, 2, 0))}
    write_episode_file(path, {**META, "env": "hsn"}, [summary], [steps], scenes="all")
    with open(path, "rb") as f:
        update = next(
            make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/scene"])
        ).decoded_message
    robots = update.entities[1]
    assert [c.size.x for c in robots.cylinders] == pytest.approx([0.4, 0.9])


def test_exception_mid_write_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "eval" / "train.mcap"
    rng = np.random.default_rng(1)
    with pytest.raises(RuntimeError):
        with EpisodeWriter(path, META) as writer:
            summary, steps = _episode(rng, 0)
            writer.write_batch([summary], [steps])
            raise RuntimeError("killed")
    assert list(path.parent.iterdir()) == []


def test_truncated_file_is_named_and_repair_recovers_complete_episodes(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path = tmp_path / "eval" / "new-robots.mcap"
    episodes = _write(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    episode_chunks = [c for c in summary.chunk_indexes if {topics[i] for i in c.message_index_offsets} == {"/episode"}]
    assert len(episode_chunks) == 3
    # cut the file in the middle of the third batch's summaries
    cut = episode_chunks[2].chunk_start_offset + episode_chunks[2].chunk_length // 2
    data = path.read_bytes()
    path.write_bytes(data[:cut])

    for reader in (read_episodes, read_metadata):
        with pytest.raises(EpisodeFileError) as err:
            reader([path]) if reader is read_episodes else reader(path)
        assert str(path) in str(err.value) and "truncated" in str(err.value) and "capcli store repair" in str(err.value)

    message = repair(path)
    out = path.with_suffix(".repaired.mcap")
    assert out.exists() and "40 of 60 episodes" in message and str(out) in message
    df = read_episodes([out])
    assert list(df["episode_index"]) == list(range(40))
    assert list(df["return"]) == [s["return"] for s, _ in episodes[:40]]
    got = list(iter_steps(out, 39))
    np.testing.assert_allclose(np.stack([s["positions"] for s in got]), episodes[39][1].positions, atol=1e-4)
    with open(out, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats.message_count == 40 + sum(st.length + 1 for _, st in episodes[:40]) + sum(
        st.length + 1 for i, (_, st) in enumerate(episodes[:40]) if i % 2 == 0
    )
    assert read_metadata(out)["num_episodes"] == 40


def test_repair_of_nothing_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    _write(path, batches=1, per_batch=2)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(UserError, match="nothing to salvage|no complete episode"):
        repair(path)
    with pytest.raises(UserError, match="no such"):
        read_episodes([tmp_path / "missing.mcap"])


def test_read_episodes_of_several_files_and_of_none(tmp_path: Path) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    summary = {
        "team_index": 0,
        "team_size": 3,
        "capabilities": [[0.5, 0.5]] * 3,
        "ids": [0, 1, 2],
        "return": 1.5,
        "steps": 4,
    }
    write_episode_file(a, META, [summary, summary])
    write_episode_file(b, {**META, "arch": "id_mlp", "seed": 1}, [summary])
    df = read_episodes([a, b])
    assert list(df["arch"]) == ["ca_gnn", "ca_gnn", "id_mlp"] and list(df["seed"]) == [3, 3, 1]
    assert list(df["episode_index"]) == [0, 1, 0]
    assert len(read_episodes([])) == 0 and "arch" in read_episodes([]).columns
    assert json.loads(json.dumps(df.iloc[0]["capabilities"])) == summary["capabilities"]


def _library_messages(path: Path, topic: str) -> list[bytes]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [m.data for _, _, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False)]


def test_fast_chunk_split_gives_the_official_readers_messages(tmp_path: Path) -> None:
    from mcap.writer import CompressionType, Writer

    from capcli.store.episodes import read_summaries
    from capcli.store.episodes.read import _Reader

    path = tmp_path / "f.mcap"
    _write(path, batches=3, per_batch=7)
    summaries = read_summaries(path)
    assert summaries == [json.loads(m) for m in _library_messages(path, EPISODE_TOPIC)]
    assert [s["episode_index"] for s in summaries] == list(range(21))
    with _Reader(path) as reader:  # /state chunks also hold /scene messages: split by channel
        assert reader.all_messages("/state") == _library_messages(path, "/state")

    # Another writer's layout: uncompressed chunks, topics interleaved in one chunk.
    mixed = tmp_path / "mixed.mcap"
    with open(mixed, "wb") as f:
        w = Writer(f, chunk_size=300, compression=CompressionType.NONE)
        w.start()
        w.add_metadata("capcli", {"env": "hsn", "arch": "ca_mlp", "seed": "2", "split": "train"})
        schema = w.register_schema("s", "jsonschema", b"{}")
        episode, state = w.register_channel(EPISODE_TOPIC, "json", schema), w.register_channel("/state", "json", schema)
        for k in range(12):
            w.add_message(state, k, json.dumps({"step": k}).encode(), k)
            w.add_message(episode, k, json.dumps({"episode_index": k, "team_size": 3, "return": k / 3}).encode(), k)
        w.finish()
    df = read_episodes([mixed])
    assert list(df["episode_index"]) == list(range(12)) and df["return"].tolist() == [k / 3 for k in range(12)]
    assert set(df["seed"]) == {2} and set(df["arch"]) == {"ca_mlp"}


def test_corrupt_episode_chunk_is_named(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path = tmp_path / "f.mcap"
    _write(path, batches=2, per_batch=5, scenes=False)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    chunk = next(c for c in summary.chunk_indexes if {topics[i] for i in c.message_index_offsets} == {EPISODE_TOPIC})
    data = bytearray(path.read_bytes())
    end = chunk.chunk_start_offset + chunk.chunk_length
    data[end - 40:end - 8] = b"\xff" * 32  # inside the compressed records
    path.write_bytes(bytes(data))
    with pytest.raises(EpisodeFileError) as err:
        read_episodes([path])
    assert str(path) in str(err.value) and "capcli store repair" in str(err.value)


def test_arrow_decoding_keeps_values_exact_and_types_consistent(tmp_path: Path) -> None:
    base = {"team_index": 0, "team_size": 2, "ids": [0, 1], "steps": 4}
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    # a: integer returns, 2-D capabilities, an ISO-date-like string (Arrow would read a timestamp);
    # b: float returns, NaN (not JSON to Arrow), 1-D capabilities; c: fields of nulls only.
    write_episode_file(
        a,
        META,
        [{**base, "return": 1, "capabilities": [[0.5, 0.5]] * 2, "tag": t} for t in ("2023-01-02", "2023-01-03")],
    )
    write_episode_file(b, {**META, "seed": 4}, [
        {**base, "return": 0.1 + 0.2, "capabilities": [0.5, 0.5], "tag": "x"},
        {**base, "return": float("nan"), "capabilities": [0.25, 0.5], "tag": "y"},
    ])
    write_episode_file(c, {**META, "seed": 5}, [{**base, "return": 2.5, "capabilities": None, "tag": None}])
    df = read_episodes([a, b, c])
    assert df["return"].dtype == np.float64
    assert df["return"].iloc[:3].tolist() == [1.0, 1.0, 0.1 + 0.2] and np.isnan(df["return"].iloc[3])
    assert df["tag"].tolist()[:4] == ["2023-01-02", "2023-01-03", "x", "y"] and df["tag"].isna().iloc[4]
    assert df["team_size"].dtype == np.int64 and list(df["seed"]) == [3, 3, 4, 4, 5]
    # nesting differs between files: JSON text in all of them, values intact
    assert [json.loads(v) for v in df["capabilities"].iloc[:4]] == [
        [[0.5, 0.5]] * 2,
        [[0.5, 0.5]] * 2,
        [0.5, 0.5],
        [0.25, 0.5],
    ]
    assert df["capabilities"].isna().iloc[4]
    assert read_episodes([a])["capabilities"].tolist() == [[[0.5, 0.5]] * 2] * 2  # lists when they agree
