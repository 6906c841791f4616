"""``capcli runs``: the store as a table."""

from __future__ import annotations

import math
from pathlib import Path

from rich.console import Console
from rich.table import Table

from capcli.errors import UserError
from capcli.store.runs import CorruptRunError, find_runs


def print_runs(store: Path) -> None:
    if not store.exists():
        raise UserError(f"no store at {store}; train something first (capcli train) or pass --store PATH")
    if not store.is_dir():
        raise UserError(f"--store {store} is a file, not a store folder")
    table = Table(title=f"runs in {store}")
    for column in ("experiment", "env", "arch", "seed", "status", "steps", "last return", "updated", "note"):
        table.add_column(column, overflow="fold")
    runs = find_runs(store)
    for run in runs:
        status = run.status
        try:
            record = run.read_run_json()
        except CorruptRunError as err:
            record = {"error": str(err)}
        ret = record.get("return")
        ret_text = "-" if ret is None or (isinstance(ret, float) and math.isnan(ret)) else f"{ret:.3f}"
        note = record.get("error", "") if status in ("failed", "corrupt") else ""
        if status == "interrupted":
            note = "resumes on the next capcli train"
        table.add_row(run.experiment, run.env, run.arch, str(run.seed), status, f"{int(record.get('steps') or 0):,}",
                      ret_text, str(record.get("updated", "-")), str(note)[:200])
    console = Console(width=max(120, Console().width))
    if not runs:
        console.print(f"no runs in {store}")
        return
    console.print(table)
