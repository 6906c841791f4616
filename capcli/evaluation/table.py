"""What ``capcli evaluate`` shows while it runs and when it ends: the progress over runs x sizes and the closing table
of each run's outcome."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from rich.progress import TimeRemainingColumn

from capcli.console import duration, fmt, print_table, progress_bar
from capcli.evaluation.options import Outcome


class Bar:
    """rich progress over runs x sizes on a terminal; one plain line per step elsewhere. Both say an ETA: the
    mean time of the steps done so far times the steps left."""

    def __init__(self, console: Any, total: int) -> None:
        self.console, self.total, self.done = console, total, 0
        self.progress: Any = None
        self.start = time.perf_counter()

    def __enter__(self) -> Bar:
        if self.console.is_terminal and self.total:
            self.progress = progress_bar(self.console, "[bold]evaluate", "{task.description}", "ETA",
                                         TimeRemainingColumn())
            self.progress.start()
            self.task = self.progress.add_task("", total=self.total)
        return self

    def advance(self, text: str) -> None:
        self.done += 1
        if self.progress is not None:
            self.progress.update(self.task, advance=1, description=text)
        else:
            left = (time.perf_counter() - self.start) / self.done * (self.total - self.done)
            eta = f", ETA {duration(left)}" if self.done < self.total else ""
            self.console.print(f"[evaluate] {self.done}/{self.total} {text}{eta}", highlight=False, markup=False)

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.stop()


def print_outcomes(split: str, outcomes: list[Outcome], store: Path) -> None:
    """The closing table; the files' common path is said once in the title, so no cell holds a long path
    that rich would have to break in the middle of a name."""
    rows = [
        (
            o.run,
            split,
            o.status if not o.note else f"{o.status}: {o.note}",
            str(o.episodes or "-"),
            fmt(o.mean_return),
        )
        for o in sorted(outcomes, key=lambda o: o.run)
    ]
    print_table(f"capcli evaluate --split {split}: {len(outcomes)} run(s), episode files in "
                f"{Path(store) / '<run>' / 'eval' / f'{split}.mcap'}",
                ("run", "split", "status", "episodes", "mean return"), rows)
