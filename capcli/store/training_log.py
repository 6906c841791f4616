"""Reading a run's training log, ``train/progress.csv``, as far as its last complete line.

The writer appends whole lines, so a file that does not end in a newline was cut while a line was
being written (a killed trainer, a full disk, a copy in progress). The cut line would parse: a
return of -311.74 cut to -31.0 still reads as a number, and a curve showed it. Every reader drops
that line and says so (``note``); the trainer's resume does too, so it never carries the cut line on.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd


def complete_text(path: str | Path) -> tuple[str, str]:
    """The text of the log up to its last complete line, and '' or a note saying which cut line was dropped.
    Raises ``OSError`` and ``UnicodeDecodeError`` as ``open`` does."""
    path = Path(path)
    data = path.read_bytes()
    note = ""
    if data and not data.endswith(b"\n"):
        keep = data.rfind(b"\n") + 1
        cut = data[keep:].decode("utf-8", "replace")
        what = "its header" if keep == 0 else "its last line"
        note = (f"{path}: dropped {what}, cut off mid-line ({cut[:60]!r}{'...' if len(cut) > 60 else ''}), as a "
                "trainer killed while writing it leaves it")
        data = data[:keep]
    return data.decode("utf-8"), note


def read_training_log(path: str | Path, usecols: Callable[[str], bool] | list[str] | None = None,
                      **options: Any) -> tuple[pd.DataFrame, str]:
    """``pandas.read_csv`` of the complete lines (``complete_text``; ``options`` go to it), and the note.
    Raises what ``read_csv`` raises (``EmptyDataError`` when not even a header is complete, ``ParserError``)
    and ``OSError``."""
    import io

    import pandas as pd

    text, note = complete_text(path)
    return pd.read_csv(io.StringIO(text), usecols=usecols, **options), note
