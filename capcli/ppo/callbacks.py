"""What a caller of ``ppo.train`` sees of the loop, and how it stops it: callbacks in the manner of SB3's
``BaseCallback`` (``_on_step() -> bool``) and BenchMARL's ``Callback``.

``train(cfg, run, callbacks=[...])`` calls each callback, in the order given:

- ``on_train_start(info)`` once, before the first rollout (``info.steps`` is where a resume starts);
- ``on_rollout_end(info) -> bool`` after each rollout (``info.phase == "rollout"``: episodes and the
  rollout's timing, no update metrics yet);
- ``on_update_end(info) -> bool`` after each update, once the update is checked finite, the target critic
  copied, the log row written and latest.pt saved if due (``info.phase == "update"``);
- ``on_checkpoint(info)`` after each write of ``latest.pt`` (periodic, at a stop, at the end), once it holds
  ``info.steps``;
- ``on_train_end(info, result)`` once, after the last checkpoint (not after an exception).

A ``False`` (only ``False``: a hook that returns nothing goes on) from ``on_rollout_end`` or ``on_update_end``
stops training at the end of that iteration: the update of the rollout just collected still runs, because only
at an update boundary are the weights, the optimiser, the env and the counters one consistent state. latest.pt
is written there, no final.pt, and ``TrainResult.stopped`` is set, exactly as a SIGTERM leaves a run (a resume
continues from it and ends with the weights of an uninterrupted run). A stop asked at the update that reaches
``algo.total_steps`` changes nothing: the run is finished.

For example, stop once the training episodes' mean return passes -100 (the run is then left resumable)::

    class StopAtReturn(Callback):
        def on_update_end(self, info: TrainInfo) -> bool:
            return not info.episodes.get("return", -math.inf) > -100.0

    result = ppo.train(compose(["env=hsn", "arch=ca_mlp"]), RunDir(path), callbacks=[StopAtReturn()])

``info.parts`` and ``info.rollout`` are the trainer's live objects, to read (evaluate the actor, time the
networks on the rollout's shapes), never to change: whatever a callback changes in them changes the run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from capcli.ppo.parts import Parts
from capcli.ppo.rollout import Rollout


@dataclass
class TrainResult:
    """What ``ppo.train`` returns (defined here, beside what its callbacks see: ``on_train_end`` gets it)."""

    steps: int
    updates: int
    ep_return_mean: float
    """Mean team return of the episodes finished in the last rollout that finished any."""
    wall_s: float
    resumed: bool
    stopped: bool = False
    """``should_stop`` or a callback stopped it before ``total_steps``: latest.pt holds ``steps`` (when an update
    ran), and there is no final checkpoint."""


@dataclass(frozen=True)
class TrainInfo:
    """Where training stands at a callback: counts, timings and metrics (a fresh value at every call)."""

    phase: Literal["start", "rollout", "update", "checkpoint"]
    steps: int
    """Env steps trained so far, earlier sessions of a resumed run included (not yet the rollout's at
    ``rollout``: its steps count once it has been updated on)."""
    updates: int
    """PPO updates so far (earlier sessions included)."""
    total_steps: int
    """The budget, ``algo.total_steps``."""
    elapsed_s: float
    """Wall seconds since ``train`` was called (building the parts included)."""
    sps: float
    """Env steps per wall second over this session's updates so far (NaN before the first)."""
    rollout_s: float = float("nan")
    """Wall seconds of the last rollout (``collect``)."""
    rollout_cpu_s: float = float("nan")
    """Process CPU seconds (all threads) of the last rollout."""
    update_s: float = float("nan")
    """Wall seconds of the last update (``update``; NaN at ``rollout``: not run yet)."""
    update_cpu_s: float = float("nan")
    """Process CPU seconds of the last update."""
    episodes: Mapping[str, float] = field(default_factory=dict)
    """Means over the episodes that ended in the last rollout (``return``, ``length``, the env's metrics,
    ``episodes``: how many ended; the previous means where none did), as logged under ``rollout/``."""
    metrics: Mapping[str, float] = field(default_factory=dict)
    """The last update's metrics as logged under ``train/`` (losses, KL, clip fraction, gradient norms,
    explained variance, learning rate); empty before the first update."""
    parts: Parts | None = None
    """The run's env, networks, optimiser and generator (read only)."""
    rollout: Rollout | None = None
    """The last rollout's buffers (read only; refilled in place by the next rollout)."""
    checkpoint: Path | None = None
    """At ``checkpoint``: the file just written (latest.pt)."""


class Callback:
    """Override what you need; every hook defaults to doing nothing and going on."""

    def on_train_start(self, info: TrainInfo) -> None:
        """Before the first rollout."""

    def on_rollout_end(self, info: TrainInfo) -> bool:
        """After each rollout; False stops training after this rollout's update."""
        return True

    def on_update_end(self, info: TrainInfo) -> bool:
        """After each update; False stops training here."""
        return True

    def on_checkpoint(self, info: TrainInfo) -> None:
        """After latest.pt was written at ``info.steps``."""

    def on_train_end(self, info: TrainInfo, result: TrainResult) -> None:
        """After the last checkpoint; ``result.stopped`` says whether a callback or a signal stopped it."""


def call_all(callbacks: Sequence[Callback], hook: str, info: TrainInfo) -> bool:
    """Call ``hook`` of every callback (all of them, even after one says stop); False if any said stop."""
    go = True
    for callback in callbacks:
        go = getattr(callback, hook)(info) is not False and go
    return go
