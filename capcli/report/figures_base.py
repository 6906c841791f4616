"""What every figure of the report shares: the fixed-margin grid, the legend and title, the files it is saved as
(``capcli report --format png,pdf,svg --dpi N``) and the env-step axis in thousands or millions.

``output(formats, dpi)`` sets the files every figure drawn inside it is written as; ``write_figures`` hands the
setting to its worker processes with each task. PDF and SVG are vector (PDF embeds TrueType fonts, so a
paper's editor can still edit the text); both are written without a creation date, so the same figure gives
the same bytes. REPORT.md shows the PNG when it is written, else the SVG, else the PDF, and links the others.
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pandas as pd
from matplotlib.patches import Patch
from matplotlib.ticker import FuncFormatter, MaxNLocator

from capcli.errors import UserError
from capcli.report.spec import arch_colour, arch_label, arch_sort_key
from capcli.store.atomic import atomic_write_bytes

DPI = 100
PANEL = (3.7, 2.8)  # inches per panel
FORMATS = ("png", "pdf", "svg")
SHOWN_FIRST = ("png", "svg", "pdf")  # what REPORT.md embeds, in order of preference
DPI_RANGE = (50, 1200)
_METADATA: dict[str, dict] = {"png": {}, "pdf": {"CreationDate": None}, "svg": {"Date": None}}


@dataclass(frozen=True)
class Figure:
    path: Path  # the file REPORT.md shows; the figure's other formats sit beside it
    title: str
    caption: str


@dataclass(frozen=True)
class Output:
    """The files each figure is saved as: these formats, PNG at ``dpi``."""

    formats: tuple[str, ...] = ("png",)
    dpi: int = DPI

    @property
    def shown(self) -> str:
        return next(f for f in SHOWN_FIRST if f in self.formats)


_output = Output()


def current_output() -> Output:
    return _output


def set_output(value: Output) -> None:
    global _output
    _output = value


@contextmanager
def output(formats: Sequence[str] = ("png",), dpi: int = DPI) -> Iterator[Output]:
    """Figures drawn inside are written in ``formats`` (PNG at ``dpi``); the setting before is restored after."""
    before = _output
    value = Output(tuple(dict.fromkeys(formats)), int(dpi))
    if not value.formats or set(value.formats) - set(FORMATS):
        raise UserError(f"figure formats are {', '.join(FORMATS)}; got {', '.join(formats) or 'none'}")
    if not DPI_RANGE[0] <= value.dpi <= DPI_RANGE[1]:
        raise UserError(f"--dpi must be between {DPI_RANGE[0]} and {DPI_RANGE[1]}, got {dpi}")
    set_output(value)
    try:
        yield value
    finally:
        set_output(before)


def parse_formats(text: str) -> tuple[str, ...]:
    """``--format png,pdf,svg``: a comma list of figure formats (each once, in the order given)."""
    names = [s.strip().lower().lstrip(".") for s in text.split(",") if s.strip()]
    bad = [n for n in names if n not in FORMATS]
    if bad or not names:
        raise UserError(f"unknown figure format {bad[0] if bad else text!r} in --format; expected a comma list of "
                        f"{', '.join(FORMATS)} (e.g. --format png,pdf)")
    return tuple(dict.fromkeys(names))


def archs_of(values) -> list[str]:
    if isinstance(values, pd.Series):
        values = values.unique()
    return sorted(set(values), key=arch_sort_key)


MARGIN = dict(left=0.95, right=0.2, bottom=0.55, top=0.95)  # inches; top holds title + legend


def grid(rows: int, cols: int, hspace: float = 0.45, legend_rows: int = 1, wspace: float = 0.4,
         left: float | None = None):
    """A fixed-margin grid (tight_layout costs more than drawing the figure, on every figure)."""
    # At least ~7.5 in wide, so that the legend of five archs fits above a single column.
    margin_left = MARGIN["left"] if left is None else left
    width = max(PANEL[0] * cols, 6.3) + margin_left + MARGIN["right"]
    top = MARGIN["top"] + 0.25 * (legend_rows - 1)
    height = PANEL[1] * rows + MARGIN["bottom"] + top
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    fig.subplots_adjust(left=margin_left / width, right=1 - MARGIN["right"] / width,
                        bottom=MARGIN["bottom"] / height, top=1 - top / height,
                        wspace=wspace, hspace=hspace)
    return fig, axes


def save(fig, path: Path) -> Path:
    """``fig`` written in every format of ``current_output()`` beside ``path`` (its suffix replaced); returns the
    file REPORT.md shows. The figure is closed."""
    out = _output
    try:
        # TrueType fonts in a PDF (editable text); SVG ids from a fixed salt (the same bytes each time)
        with plt.rc_context({"pdf.fonttype": 42, "svg.hashsalt": "capcli"}):
            for fmt in out.formats:
                buffer = io.BytesIO()
                fig.savefig(buffer, format=fmt, dpi=out.dpi, metadata=_METADATA[fmt])
                atomic_write_bytes(path.with_suffix(f".{fmt}"), buffer.getvalue())
    finally:
        plt.close(fig)
    return path.with_suffix(f".{out.shown}")


def finish(fig, archs: list[str], path: Path, title: str, ncol: int | None = None) -> Path:
    """Title and legend (one patch per arch) on ``fig``, then ``save``; returns the file REPORT.md shows."""
    handles = [Patch(facecolor=arch_colour(a), edgecolor="black", label=arch_label(a)) for a in archs]
    height = fig.get_figheight()
    fig.suptitle(title, fontsize=12, y=1 - 0.12 / height, va="top")
    fig.legend(handles=handles, loc="upper center", ncol=ncol or len(handles), frameon=False,
               bbox_to_anchor=(0.5, 1 - 0.4 / height), fontsize=9)
    return save(fig, path)


def other_files(shown: Path) -> str:
    """' Also as [PDF](x.pdf), [SVG](x.svg).' for the formats written beside the shown one ('' when none)."""
    others = [f for f in _output.formats if f != shown.suffix.lstrip(".")]
    if not others:
        return ""
    return " Also as " + ", ".join(f"[{f.upper()}]({shown.with_suffix('.' + f).name})" for f in others) + "."


def step_label(x: float, top: float) -> str:
    """An env-step tick: '2M', '0.5M' when the axis reaches a million, '200k' when it reaches ten thousand."""
    if abs(x) < 1e-9 * max(top, 1.0):
        return "0"
    if top >= 1e6:
        return f"{x / 1e6:g}M"
    if top >= 1e4:
        return f"{x / 1e3:g}k"
    return f"{x:g}"


def steps_axis(ax, top: float) -> None:
    """The x axis of env steps in thousands or millions ('2M', '10M'), never matplotlib's '1e7' offset."""
    ax.xaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _pos: step_label(x, top)))
