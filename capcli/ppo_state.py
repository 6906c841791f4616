"""Checkpoint plumbing for ``capcli.ppo``: RNG states as plain tensors/lists, the SB3 logger
that appends on resume. Everything here round-trips through ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import csv
import io
import random
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, Logger, TensorBoardOutputFormat

STEP_KEY = "time/total_timesteps"


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    """Every random stream the training loop may touch, in weights_only-loadable form."""
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": {"name": np_name, "keys": torch.from_numpy(np_keys.astype(np.int64)), "pos": int(np_pos),
                  "has_gauss": int(np_has_gauss), "gauss": float(np_gauss)},
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def load_rng_state(state: dict[str, Any], generator: torch.Generator) -> None:
    # RNG states are CPU byte tensors even when the checkpoint was mapped onto a GPU.
    torch.set_rng_state(state["torch"].cpu())
    generator.set_state(state["generator"].cpu())
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].cpu().numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def _keep_csv_rows(path: Path, max_step: int) -> tuple[list[str], str]:
    """Header and text of ``progress.csv`` rows logged at or before ``max_step``.

    A resumed run redoes the updates after its last checkpoint; dropping their old rows keeps
    one row per update in the log.
    """
    if not path.exists() or path.stat().st_size == 0:
        return [], ""
    with path.open(newline="") as f:
        reader = csv.reader(f)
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


def make_logger(folder: Path, stdout: bool, resume_step: int | None) -> Logger:
    """SB3 logger writing ``progress.csv`` and TensorBoard events into ``folder`` (+ stdout).

    SB3's CSV writer truncates its file on open, so on resume the kept rows are written back
    and the writer is told its columns.
    """
    folder.mkdir(parents=True, exist_ok=True)
    csv_path = folder / "progress.csv"
    header, kept = _keep_csv_rows(csv_path, resume_step) if resume_step is not None else ([], "")
    csv_format = CSVOutputFormat(str(csv_path))
    if header:
        csv_format.file.write(kept)
        csv_format.file.flush()
        csv_format.keys = list(header)
    formats = [csv_format, TensorBoardOutputFormat(str(folder))]
    if stdout:
        formats.insert(0, HumanOutputFormat(sys.stdout))
    return Logger(folder=str(folder), output_formats=formats)
