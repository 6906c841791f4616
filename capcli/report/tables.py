"""Tables: episodes.parquet, summary.{csv,parquet,md}, in the study's order (not alphabetical)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from capcli.report.spec import ARCH_ORDER, arch_label, env_title, metrics, split_order, split_title, table_columns
from capcli.store.atomic import atomic_write_bytes, atomic_write_text


def _ordered(values: Sequence[str], order: Sequence[str]) -> list[str]:
    known = [v for v in order if v in set(values)]
    return known + sorted(set(values) - set(known))


def study_order(frame: pd.DataFrame) -> pd.DataFrame:
    """Sort by env, split (train first), team size, arch (the fixed order), metric (spec order)."""
    splits = split_order(frame["split"].unique()) if "split" in frame.columns else []
    keys = {"env": None, "split": splits, "team_size": None, "arch": ARCH_ORDER,
            "metric": [m.column for m in metrics()]}
    cols, ranks = [], {}
    for col, order in keys.items():
        if col not in frame.columns:
            continue
        cols.append(col)
        if order is not None:
            levels = _ordered(frame[col].dropna().unique().tolist(), order)
            ranks[col] = frame[col].map({v: i for i, v in enumerate(levels)})
    if not cols:
        return frame
    ranked = frame.assign(**{f"_rank_{c}": ranks.get(c, frame[c]) for c in cols})
    return (
        ranked.sort_values([f"_rank_{c}" for c in cols], kind="stable")
        .drop(columns=[f"_rank_{c}" for c in cols])
        .reset_index(drop=True)
    )


def write_parquet(frame: pd.DataFrame, path: Path) -> None:
    """Plain Arrow schema, no pandas metadata: pandas cannot read back its own ``list<...>[pyarrow]``
    dtype names, and other readers (polars, DuckDB) do not need them."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(frame, preserve_index=False).replace_schema_metadata(None)
    buffer = io.BytesIO()
    pq.write_table(table, buffer, compression="zstd")
    atomic_write_bytes(path, buffer.getvalue())


def write_tables(episodes: pd.DataFrame, summary: pd.DataFrame, out: Path, setups: dict | None = None) -> list[Path]:
    """Episodes keep file order (run by run, splits in study order): sorting 360k rows with
    per-step lists costs more than writing them. ``setups`` (env -> ``report.setup.EnvSetup``)
    adds each env's budget, its share of the paper's, variant and revision to every row, and
    the setup table to summary.md, so the tables never travel without what produced them."""
    from capcli.report.setup import render_setups

    summary = study_order(summary)
    setups = setups or {}
    if not summary.empty and setups:
        def per_env(fn):
            return summary["env"].map(lambda e: fn(setups[e]) if e in setups else None)

        summary = summary.assign(
            budget_steps=per_env(lambda s: s.budget), budget_share_of_paper=per_env(lambda s: s.budget_share),
            preliminary=per_env(lambda s: s.preliminary is not None),
            variant=per_env(lambda s: s.setup.get("env.variant")),
            advantage=per_env(lambda s: s.setup.get("algo.advantage")),
            git_rev=per_env(lambda s: ";".join(s.revisions)))
    paths = [out / "episodes.parquet", out / "summary.csv", out / "summary.parquet", out / "summary.md"]
    write_parquet(episodes, paths[0])
    atomic_write_text(paths[1], summary.to_csv(index=False))
    write_parquet(summary, paths[2])
    setup_md = f"## What produced these numbers\n\n{render_setups(setups)}\n\n" if setups else ""
    atomic_write_text(paths[3], setup_md + summary_markdown(summary))
    return paths


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _num(x: float) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}"


def cell(mean: float, low: float, high: float) -> str:
    """``mean [low, high]``; the CI is left out when it cannot be computed (one seed)."""
    if np.isnan(low) or np.isnan(high):
        return _num(mean)
    return f"{_num(mean)} [{_num(low)}, {_num(high)}]"


def summary_markdown(summary: pd.DataFrame, heading_level: int = 2) -> str:
    """One table per env x split: rows team size x arch, columns the main metrics."""
    h = "#" * heading_level
    parts = []
    if heading_level == 2:
        parts += ["# Summary", "",
                  "Mean over seeds of each seed's mean over its episodes, with a 95% percentile bootstrap "
                  "CI over seeds in brackets (none with one seed). Full statistics (std, IQM, episode "
                  "std) are in summary.csv.", ""]
    if summary.empty:
        return "\n".join(parts + ["No evaluation episodes in this store yet.", ""])
    for (env, split), block in summary.groupby(["env", "split"], sort=False, observed=True):
        known = {m.column: m for m in metrics()}
        columns = [m for m in table_columns(env) if m in set(block["metric"])] or \
            _ordered(block["metric"].unique().tolist(), list(known))
        headers = ["team size", "arch", "seeds", "episodes"] + [
            known[m].label if m in known else m for m in columns
        ]
        rows = []
        for (size, arch), g in block.groupby(["team_size", "arch"], sort=False, observed=True):
            by_metric = g.set_index("metric")
            first = by_metric.loc[columns[0]] if columns[0] in by_metric.index else by_metric.iloc[0]
            row = [str(size), arch_label(arch), str(int(first["n_seeds"])), str(int(first["n_episodes"]))]
            for m in columns:
                row.append(cell(*by_metric.loc[m, ["mean", "ci_low", "ci_high"]]) if m in by_metric.index else "-")
            rows.append(row)
        parts += [f"{h} {env_title(env)}: {split_title(split)} (`{split}`)", "",
                  markdown_table(headers, rows), ""]
    return "\n".join(parts)
