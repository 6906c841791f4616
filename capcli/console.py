"""The small shared formatting of every command: stderr console, NaN-safe numbers, tables, progress bars.

rich draws live bars only on a terminal; elsewhere (CI, pipes, Slurm, CliRunner) callers print
plain lines. Every closing table of ``capcli train``, ``evaluate`` and ``runs`` goes through
``print_table``: rich's box on a terminal, plain columns elsewhere.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table


def stderr_console() -> Console:
    return Console(file=sys.stderr, soft_wrap=True)


def fmt(value: Any, spec: str = ".3f") -> str:
    """``value`` formatted with ``spec``; "-" for None, NaN or anything that is not a number."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return "-"
    return "-" if math.isnan(number) else format(number, spec)


def print_table(title: str, columns: Sequence[str], rows: Sequence[Sequence[str]], min_width: int = 120,
                console: Console | None = None) -> Console:
    """A rich table on a terminal (at least ``min_width`` wide, so paths are not folded early); through a pipe
    or into a file (``capcli train | tee log``, Slurm's output), ``plain_table``'s columns."""
    console = console or Console(width=max(min_width, Console().width))
    if not console.is_terminal:
        console.file.write(plain_table(title, columns, rows) + "\n")
        return console
    table = Table(title=title)
    for column in columns:
        table.add_column(column, overflow="fold")
    for row in rows:
        table.add_row(*row)
    console.print(table)
    return console


def plain_table(title: str, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """The title, then columns padded to their widest cell and two spaces apart: no box characters, nothing
    folded, so ``grep`` and ``awk`` read it."""
    widths = [max([len(c), *(len(row[i]) for row in rows)]) for i, c in enumerate(columns)]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip() for line in [columns, *rows]]
    return "\n".join([title, *lines])


def duration(seconds: float) -> str:
    """``1m05s``, ``2h03m``: how progress lines spell an elapsed time or an ETA."""
    seconds = max(0, int(seconds))
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


def progress_bar(console: Console, label: str, *middle: ProgressColumn | str, bar_width: int | None = None) -> Progress:
    """The bar every command draws: ``label``, bar, done/total, ``middle`` columns, elapsed time."""
    columns = [TextColumn(label), BarColumn(bar_width=bar_width), MofNCompleteColumn(),
               *(TextColumn(c) if isinstance(c, str) else c for c in middle), TimeElapsedColumn()]
    return Progress(*columns, console=console, transient=False)
