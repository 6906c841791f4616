"""What ``capcli evaluate`` was asked (``EvalOptions``) and what it did to each run (``Outcome``): the types that
the store-level command (``command``) and its worker processes (``parallel``) share."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

SCENES = ("first", "all", "none")


@dataclass
class EvalOptions:
    """What ``capcli evaluate`` was asked (cli.py builds it from the command line)."""

    split: str
    store: Path = Path("runs")
    experiment: str | None = None
    env: str | None = None
    arch: str | None = None
    sizes: list[int] | None = None
    """Team sizes; None = ``teams.DEFAULT_SIZES[split]``."""
    teams: int = 100
    """Teams per size."""
    episodes: int = 10
    """Episodes per team."""
    split_seed: int = 2023
    stochastic: bool = False
    scene: str = "first"
    """Foxglove ``/scene`` for the first episode of each team, all episodes, or none."""
    steps: str = "all"
    """Per-step ``/state`` (and scene) for all episodes, the first of each team, or none. Writing the
    steps is most of an evaluation's time; the summaries, which the report reads, are always complete."""
    force: bool = False
    device: str = "cpu"
    threads: int = 1
    """Torch threads while evaluating: these small batched ops run fastest on one (see the note)."""
    jobs: int = 1
    """Runs evaluated at a time, each in a worker process of its own (``evaluation.parallel``)."""
    comm_radius: str | None = None
    """Evaluate at this communication radius instead of the run's own ("full": all pairs), into
    ``eval/<split>@comm_radius=R.mcap`` beside the split's own file: a policy trained on one graph, tested on
    another. None: the radius each run was trained with."""

    on_env: str | None = None
    """Evaluate on this env instead of each run's own (``evaluation.other_env``: when the layouts are compatible),
    into ``eval/<split>@env=ENV.mcap`` beside the split's own file. None: the env each run was trained on."""

    @property
    def radius(self) -> float | None | str:
        """``comm_radius`` parsed: a float, None (all pairs) or "as-trained"."""
        if self.comm_radius is None:
            return "as-trained"
        return None if self.comm_radius == "full" else float(self.comm_radius)

    @property
    def file_split(self) -> str:
        """The episode file's stem: the split, with the radius when one is asked (``store.runs.eval_name``)."""
        from capcli.store.runs import eval_name

        if self.on_env is not None:  # (evaluation.other_env)
            return f"{self.split}@env={self.on_env}"
        return eval_name(self.split, self.radius)


@dataclass
class Outcome:
    """One row of the closing table."""

    run: str
    status: str  # written, kept, skipped, failed
    episodes: int = 0
    mean_return: float = math.nan
    file: str = ""
    note: str = ""
    seconds: float = 0.0
    sizes: list[int] = field(default_factory=list)


__all__ = ["SCENES", "EvalOptions", "Outcome"]
