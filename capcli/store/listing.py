"""``capcli runs``: the store as a table (rich on a terminal, plain columns through a pipe), or JSON lines."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rich.console import Console

from capcli.console import fmt, print_table
from capcli.errors import UserError
from capcli.store.checksum import upgrade_hint
from capcli.store.runs import CorruptRunError, find_runs


def print_runs(store: Path, as_json: bool = False) -> None:
    if not store.exists():
        raise UserError(f"no store at {store}; train something first (capcli train) or pass --store PATH")
    if not store.is_dir():
        raise UserError(f"--store {store} is a file, not a store folder")
    runs = find_runs(store)
    if not runs and as_json:
        return  # no lines: a script reads zero runs
    if not runs:
        Console(width=max(120, Console().width)).print(f"no runs in {store}")
        return
    rows: list[tuple[str, ...]] = []
    records: list[dict[str, Any]] = []
    for run in runs:
        status = run.status
        try:
            record = run.read_run_json()
        except CorruptRunError as err:
            record = {"error": str(err)}
        note = record.get("error", "") if status in ("failed", "corrupt") else ""
        if status == "corrupt" and not note:
            note = run.checkpoint_problem()
        if status in ("corrupt", "interrupted", "failed") and (old := run.outdated_checkpoint()):
            status, note = "outdated", upgrade_hint(old)  # written before checksums: upgraded, not retrained
        steps = record.get("steps")
        if not isinstance(steps, int) or isinstance(steps, bool):
            steps = 0
        if status == "interrupted":
            how = "stopped by SIGTERM; " if str(record.get("error", "")).startswith("stopped by SIGTERM") else ""
            # (a Ctrl-C or a kill says nothing more: the steps column and the note say where it resumes)
            if run.latest_checkpoint.is_file():
                note = f"{how}resumes from its checkpoint (step {steps:,}) on the next capcli train"
            else:
                note = f"{how}no checkpoint yet: the next capcli train starts it from scratch"
                steps = 0
        records.append({"experiment": run.experiment, "env": run.env, "arch": run.arch, "setting": run.setting or None,
                        "seed": run.seed, "status": status, "steps": steps, "return": _number(record.get("return")),
                        "updated": record.get("updated"), "note": str(note) or None, "path": str(run.path),
                        "plugins": record.get("plugins") or None})  # a plugin run's module, version, source digest
        rows.append((run.experiment, run.env, run.arch, run.setting or "-", str(run.seed), status, f"{steps:,}",
                     fmt(record.get("return")), str(record.get("updated", "-")), str(note)[:200]))
    columns: tuple[str, ...] = ("experiment", "env", "arch", "setting", "seed", "status", "steps", "last return",
                                "updated", "note")
    if not any(run.setting for run in runs):  # a store without sweeps over other keys keeps its old table
        columns, rows = columns[:3] + columns[4:], [row[:3] + row[4:] for row in rows]
    if as_json:
        print("\n".join(json.dumps(r) for r in records))
    else:  # through a pipe, columns a script can split on whitespace
        print_table(f"runs in {store}", columns, rows)


def _number(value: Any) -> float | None:
    """A run.json return as a JSON number (NaN and infinities are not JSON: null)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if abs(float(value)) != float("inf") and value == value else None
