"""Episode files: one MCAP per run and split, the canonical record of every evaluation episode.

Layout (docs/architecture.md, "Episode files"). Topics, JSON-encoded with JSON Schema schemas except ``/scene``:

- ``/episode``: one summary per episode (team, capabilities, ids, return, steps, env metrics,
  per-step series). Written after the ``/state`` of its batch, into chunks of its own, so a
  reader that asks only for ``/episode`` never decompresses per-step data.
- ``/state``: per episode, one message per step ``t = 0..steps``: the state after ``t`` steps
  and the actions and team reward of step ``t`` (``null`` at ``t = 0``, the reset state).
- ``/scene``: ``foxglove.SceneUpdate`` (protobuf, the official schema) for Foxglove's 3D panel.

log_time is simulated time: episodes are laid end to end (one step of gap between them), so it
increases through the file and each summary carries its episode's ``[log_time_start,
log_time_end]`` range, which is how ``iter_steps`` seeks one episode. A metadata record named
``capcli`` holds the run's config, versions, split, split seed and the sampled teams.

Files are written under a temporary name and renamed when complete; ``repair`` salvages the
complete episodes of a file cut short some other way (a copy interrupted, a full disk).
"""

from capcli.store.episodes.format import EPISODE_TOPIC, SCENE_TOPIC, STATE_TOPIC, EpisodeFileError
from capcli.store.episodes.read import (
    concat_episode_tables,
    count_episodes,
    iter_steps,
    read_episode_table,
    read_episodes,
    read_metadata,
    read_summaries,
)
from capcli.store.episodes.repair import repair
from capcli.store.episodes.write import EpisodeSteps, EpisodeWriter, write_episode_file

__all__ = [
    "EPISODE_TOPIC", "SCENE_TOPIC", "STATE_TOPIC", "EpisodeFileError", "EpisodeSteps", "EpisodeWriter",
    "concat_episode_tables", "count_episodes", "iter_steps", "read_episode_table", "read_episodes", "read_metadata",
    "read_summaries", "repair", "write_episode_file",
]
