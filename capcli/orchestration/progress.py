"""Progress for people: a live bar on a terminal, plain periodic lines elsewhere (CI, pipes, Slurm)."""

from __future__ import annotations

import time
from typing import Any

from rich.progress import Progress, TimeRemainingColumn

from capcli.console import duration, fmt, print_table, progress_bar, stderr_console

LINE_EVERY_S = 10.0
"""Seconds between plain progress lines when not on a terminal."""

_FINISHED_WALLS: list[float] = []
"""Wall seconds of the runs this process has trained in this sweep: the in-process launcher trains a sweep's runs
one after another, so the runs still to come take about as long each."""


class TrainProgress:
    """Shows one run's training progress; ``rich`` only applies when stderr is a terminal."""

    def __init__(self, name: str, rich: bool = True, index: int = 0, total: int = 1) -> None:
        """``index`` (0-based) of ``total`` runs this sweep trains; ``rich``: the runs go one after another in this
        process (the sweep's ETA is theirs)."""
        self.name = name if total <= 1 else f"run {index + 1} of {total}: {name}"
        self.remaining_runs = max(0, total - index - 1) if rich else 0
        if index == 0:
            _FINISHED_WALLS.clear()
        self._started = time.monotonic()
        self.console = stderr_console()
        self.live = rich and self.console.is_terminal
        self._progress: Progress | None = None
        self._task: Any = None
        self._last_line = 0.0

    def __enter__(self) -> TrainProgress:
        return self

    def _start_bar(self) -> None:
        self._progress = progress_bar(self.console, "[bold]{task.description}",
                                      "{task.fields[sps]:>8} steps/s  return {task.fields[ret]}", "ETA",
                                      TimeRemainingColumn(), "{task.fields[sweep]}", bar_width=20)
        self._progress.start()
        self._task = self._progress.add_task(self.name, total=None, sps="-", ret="-", sweep="")

    def sweep_eta(self, stats: dict[str, Any]) -> str:
        """What the sweep has left: this run's rest at its speed, then the runs to come (as long as those before)."""
        sps, left = float(stats.get("sps") or 0), stats["total_steps"] - stats["steps"]
        if not self.remaining_runs or sps <= 0:
            return ""
        this_total = time.monotonic() - self._started + left / sps
        each = sum(_FINISHED_WALLS) / len(_FINISHED_WALLS) if _FINISHED_WALLS else this_total
        return f"sweep ETA {duration(left / sps + self.remaining_runs * each)}"

    def update(self, stats: dict[str, Any]) -> None:
        ret_text = fmt(stats.get("ep_return_mean"))
        if self.live and self._progress is None:
            self._start_bar()
        if self._progress is not None:
            self._progress.update(self._task, completed=stats["steps"], total=stats["total_steps"],
                                  sps=f"{stats.get('sps', 0):,.0f}", ret=ret_text, sweep=self.sweep_eta(stats))
            return
        now = time.monotonic()
        if now - self._last_line >= LINE_EVERY_S or stats["steps"] >= stats["total_steps"]:
            self._last_line = now
            sps, left = float(stats.get("sps") or 0), stats["total_steps"] - stats["steps"]
            eta = f", ETA {duration(left / sps)}" if sps > 0 and left > 0 else ""
            sweep = f", {text}" if left > 0 and (text := self.sweep_eta(stats)) else ""
            self.console.print(
                f"[train] {self.name}: {stats['steps']:,}/{stats['total_steps']:,} steps, "
                f"{stats.get('sps', 0):,.0f} steps/s, return {ret_text}{eta}{sweep}", highlight=False, markup=False)

    def finish(self, outcome: dict[str, Any]) -> dict[str, Any]:
        if outcome.get("status") == "done":
            _FINISHED_WALLS.append(time.monotonic() - self._started)
        if outcome.get("status") in ("interrupted", "not started"):
            return outcome  # stopped by SIGTERM: capcli train's closing line says where each run was left
        if self._progress is None or outcome.get("status") != "done":
            detail = f" ({outcome['error']})" if outcome.get("error") else ""
            self.console.print(f"[train] {self.name}: {outcome.get('status')}{detail}", highlight=False, markup=False)
        return outcome

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()


def print_sweep_table(outcomes: list[dict[str, Any]], missing: int = 0) -> None:
    """The closing table of a sweep on stdout: one row per run."""
    rows = [(str(o.get("run", "?")), str(o.get("status", "?")), f"{int(o.get('steps') or 0):,}", fmt(o.get("return")),
             f"{float(o.get('wall_s') or 0):.1f}", str(o.get("error", ""))[:300])
            for o in sorted(outcomes, key=lambda o: o.get("run", ""))]
    console = print_table(
        f"capcli train: {len(outcomes)} run(s)",
        ("run", "status", "steps", "return", "wall s", "error"),
        rows,
        min_width=100,
    )
    if missing:
        console.print(
            f"{missing} job(s) reported no result (crashed or killed before finishing); "
            "re-run the same command to resume them"
        )
