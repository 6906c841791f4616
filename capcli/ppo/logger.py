"""The training log: SB3's logger writing ``progress.csv`` and TensorBoard events, appending on resume.

Column names come from ``capcli.store.runs`` (``STEP_KEY``, ``RETURN_KEY``, ...), which the
report reads too. The TensorBoard events also hold the run's config in the HParams tab (``hparams``): every
key of the run's ``config.yaml`` flattened (``algo.ent_coef``), with the episode return and length as its
metrics, written into the run's own event file so that TensorBoard's HParams table lists each run of a store
with its settings beside its scalars.
"""

from __future__ import annotations

import csv
import io
import sys
from pathlib import Path
from typing import Any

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


def _tensorboard(folder: Path, resume_step: int | None, current: dict[str, Any] | None) -> TensorBoardOutputFormat:
    """SB3's TensorBoard writer; on resume its events after ``resume_step`` (logged before a crash and about to
    be logged again) are purged, so TensorBoard holds each step once. The HParams tab shows ``current`` (the
    config the run trains with now), else the stored config.yaml, and only for a run whose folder has one."""
    from torch.utils.tensorboard import SummaryWriter

    tb = TensorBoardOutputFormat.__new__(TensorBoardOutputFormat)
    tb.writer = SummaryWriter(log_dir=str(folder), purge_step=None if resume_step is None else resume_step + 1)
    tb._is_closed = False
    config = run_config(folder.parent / "config.yaml")
    if config:  # an extension rewrites config.yaml with its first checkpoint; its budget is already ``current``'s
        write_hparams(tb.writer, current or config)
    return tb


HPARAM_METRICS = (episode_key("return"), episode_key("length"))
"""The scalars the HParams tab shows beside each run's settings (their last logged values)."""


def run_config(path: Path) -> dict[str, Any]:
    """The run's config as the store holds it (orchestration writes it before training); {} when there is none
    (``ppo.train`` called on a bare folder) or it cannot be read: the HParams tab is a view, never a failure."""
    import yaml

    try:
        config = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return {}
    return config if isinstance(config, dict) else {}


def hparam_values(config: dict[str, Any], prefix: str = "") -> dict[str, bool | int | float | str]:
    """``config`` flattened to dotted keys (``algo.ent_coef``) with values TensorBoard takes: numbers, booleans
    and strings as they are, ``None`` as 'null', lists as their YAML-like text (``[a, b]``)."""
    out: dict[str, bool | int | float | str] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(hparam_values(value, f"{name}."))
        elif value is None:
            out[name] = "null"
        elif isinstance(value, (bool, int, float, str)):
            out[name] = value
        elif isinstance(value, (list, tuple)):
            out[name] = "[" + ", ".join(map(str, value)) + "]"
        else:
            out[name] = str(value)
    return out


def write_hparams(writer: Any, config: dict[str, Any]) -> None:
    """The HParams plugin's three summaries (experiment, session start and end), written into ``writer``'s own
    event file. ``SummaryWriter.add_hparams`` would write them into a new sub-run named by the clock, which
    TensorBoard shows as a second run without the training scalars."""
    from torch.utils.tensorboard.summary import hparams

    experiment, start, end = hparams(hparam_values(config), {m: 0.0 for m in HPARAM_METRICS})
    file_writer = writer._get_file_writer()
    for summary in (experiment, start, end):
        file_writer.add_summary(summary)


def make_logger(folder: Path, stdout: bool, resume_step: int | None, config: dict[str, Any] | None = None) -> Logger:
    """SB3 logger writing ``progress.csv`` and TensorBoard events into ``folder`` (+ stdout); ``config``: the
    run's config as it trains now, for TensorBoard's HParams tab.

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
    formats = [csv_format, _tensorboard(folder, resume_step, config)]
    if stdout:
        formats.insert(0, HumanOutputFormat(sys.stdout))
    return Logger(folder=str(folder), output_formats=formats)
