"""The training log: SB3's logger writing ``progress.csv`` and TensorBoard events, appending on resume.

Column names come from ``capcli.store.runs`` (``STEP_KEY``, ``RETURN_KEY``, ...), which the
report reads too.
"""

from __future__ import annotations

import csv
import io
import sys
from pathlib import Path

from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, Logger, TensorBoardOutputFormat

from capcli.store.runs import PROGRESS_CSV, STEP_KEY, episode_key
from capcli.store.training_log import complete_text


def log(logger: Logger, timing: dict[str, float], episodes: dict[str, float], losses: dict[str, float]) -> None:
    """One row: ``time/*``, ``rollout/ep_return_mean``, ``rollout/ep_len_mean``, ``rollout/<metric>_mean``,
    ``train/*``."""
    for name, value in timing.items():
        logger.record(f"time/{name}", value)
    for name, value in episodes.items():
        logger.record(episode_key(name), value)
    for name, value in losses.items():
        logger.record(f"train/{name}", value)
    logger.dump(step=int(timing["total_timesteps"]))


def _keep_csv_rows(path: Path, max_step: int) -> tuple[list[str], str]:
    """Header and text of ``progress.csv`` rows logged at or before ``max_step``.

    A resumed run redoes the updates after its last checkpoint; dropping their old rows keeps
    one row per update in the log.
    """
    if not path.exists() or path.stat().st_size == 0:
        return [], ""
    text, _ = complete_text(path)  # a line cut by the crash being resumed from is logged again, whole
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, [])
    rows = [row for row in reader if STEP_KEY not in header or _step(row, header) <= max_step]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return header, out.getvalue()


def _step(row: list[str], header: list[str]) -> float:
    try:
        return float(row[header.index(STEP_KEY)])
    except (ValueError, IndexError):
        return float("inf")


def _tensorboard(folder: Path, resume_step: int | None) -> TensorBoardOutputFormat:
    """SB3's TensorBoard writer; on resume its events after ``resume_step`` (logged before a crash and about to
    be logged again) are purged, so TensorBoard holds each step once."""
    from torch.utils.tensorboard import SummaryWriter

    tb = TensorBoardOutputFormat.__new__(TensorBoardOutputFormat)
    tb.writer = SummaryWriter(log_dir=str(folder), purge_step=None if resume_step is None else resume_step + 1)
    tb._is_closed = False
    return tb


def make_logger(folder: Path, stdout: bool, resume_step: int | None) -> Logger:
    """SB3 logger writing ``progress.csv`` and TensorBoard events into ``folder`` (+ stdout).

    SB3's CSV writer truncates its file on open, so on resume the kept rows are written back
    and the writer is told its columns.
    """
    folder.mkdir(parents=True, exist_ok=True)
    csv_path = folder / PROGRESS_CSV
    header, kept = _keep_csv_rows(csv_path, resume_step) if resume_step is not None else ([], "")
    csv_format = CSVOutputFormat(str(csv_path))
    if header:
        csv_format.file.write(kept)
        csv_format.file.flush()
        csv_format.keys = list(header)
    formats = [csv_format, _tensorboard(folder, resume_step)]
    if stdout:
        formats.insert(0, HumanOutputFormat(sys.stdout))
    return Logger(folder=str(folder), output_formats=formats)
