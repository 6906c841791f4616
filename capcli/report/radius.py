"""The figure of a comparison whose episodes were also evaluated at other communication radii
(``capcli evaluate --comm-radius R``): each group's score against the radius it was evaluated at.

A run's own split (``new-teams``) sits at the radius it was trained with; ``new-teams@comm_radius=R`` at R.
Each point is the mean over seeds of the seed scores (averaged over team sizes), the band the seeds' range.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from capcli.report.figures import Figure, _finish, _grid
from capcli.report.spec import arch_colour, box_metrics, env_title, metric, split_title
from capcli.store.runs import parse_eval_name


def own_radius(setups: pd.DataFrame, of_run: dict[str, str]) -> dict[str, float | None]:
    """Each group's training radius (None: all pairs), from its runs' configs."""
    out: dict[str, float | None] = {}
    for _, row in setups.iterrows():
        value = row.get("env.comm_radius")
        out[of_run[row["run"]]] = None if value is None or (isinstance(value, float) and math.isnan(value)) \
            else float(value)
    return out


def radius_points(scores: pd.DataFrame, own: dict[str, float | None]) -> pd.DataFrame:
    """One row per env, base split, group, metric, evaluation radius (NaN: all pairs): mean and range over
    seeds. Empty when no episode file was evaluated at another radius."""
    parsed = {name: parse_eval_name(name) or (name, {}) for name in scores["split"].unique()}
    if not any(overrides for _, overrides in parsed.values()):
        return pd.DataFrame()
    frame = scores.assign(
        base=scores["split"].map(lambda n: parsed[n][0]),
        radius=[(parsed[n][1]["env.comm_radius"] if parsed[n][1] else own.get(a))
                for n, a in zip(scores["split"], scores["arch"])])
    frame["radius"] = pd.to_numeric(frame["radius"], errors="coerce")  # None (all pairs) -> NaN
    per_seed = (frame.groupby(["env", "base", "arch", "metric", "radius", "seed"], dropna=False, observed=True)
                ["value"].mean().reset_index())
    return (per_seed.groupby(["env", "base", "arch", "metric", "radius"], dropna=False, observed=True)["value"]
            .agg(mean="mean", low="min", high="max", seeds="count").reset_index())


def radius_figures(points: pd.DataFrame, order: tuple[str, ...], out: Path) -> list[Figure]:
    """``<env>_comm_radius.png`` per env: rows = the env's box metrics, columns = the splits evaluated at
    other radii; 'full' (all pairs) is drawn to the right of the largest radius."""
    figs = []
    for env, part in points.groupby("env", sort=True):
        splits = [s for s in dict.fromkeys(part["base"])]
        rows = [m for m in box_metrics(env) if m in set(part["metric"])]
        finite = part["radius"].dropna()
        full_at = (finite.max() if len(finite) else 1.0) * 1.4
        groups = [g for g in order if g in set(part["arch"])]
        fig, axes = _grid(len(rows), len(splits), legend_rows=(len(groups) + 1) // 2)
        for i, column in enumerate(rows):
            for j, split in enumerate(splits):
                ax = axes[i][j]
                for group in groups:
                    line = part[(part["base"] == split) & (part["metric"] == column) & (part["arch"] == group)]
                    line = line.assign(x=line["radius"].fillna(full_at)).sort_values("x")
                    ax.plot(line["x"], line["mean"], marker="o", color=arch_colour(group), lw=1.5)
                    ax.fill_between(line["x"], line["low"], line["high"], color=arch_colour(group), alpha=0.15)
                ticks = sorted(set(finite)) + [full_at]
                ax.set_xticks(ticks, [f"{t:g}" for t in ticks[:-1]] + ["full"])
                ax.set_xlabel("comm radius at evaluation (m)")
                ax.set_ylabel(metric(column).label, fontsize=9)
                if i == 0:
                    ax.set_title(split_title(split), fontsize=10)
                ax.grid(alpha=0.3)
        path = out / f"{env}_comm_radius.png"
        title = f"{env_title(env)}: score against the communication radius"
        path = _finish(fig, groups, path, title, ncol=2)  # the file --format shows first (a .pdf for pdf alone)
        figs.append(Figure(path, title, "Mean over seeds (each seed averaged over team sizes), band: the seeds' "
                           "range. Each group's own split sits at its training radius; `full` is all pairs."))
    return figs
