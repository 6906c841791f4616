"""``<env>_<split>_seeds.png``: the seed-level view beside the box plots, in rliable's style.

A run (one seed) is one value: its mean of the metric over its episodes, the seed score the tables and the
claims use (``stats.seed_scores``). Per architecture the bar is the 95% percentile bootstrap CI of the mean
over seeds and the black tick the mean (summary.csv's ``mean``, ``ci_low``, ``ci_high``); the dots are the
seeds. The box plots pool every episode of every seed; this figure treats the seed as the unit, as the
verdicts do, so a wide box with a narrow bar says the spread is within runs, not between them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from capcli.report.figures_base import Figure, archs_of, finish, grid, other_files
from capcli.report.spec import arch_colour, arch_label, box_metrics, env_title, split_title
from capcli.report.spec import metric as metric_spec
from capcli.report.stats import seed_scores, summarise

BAR_HEIGHT = 0.55


def seed_summary(frame: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(seed scores, their summary per group): one row per team size x arch x seed x metric, and per team size
    x arch x metric the mean over seeds with its CI, as summary.csv has them."""
    scores = seed_scores(frame)
    return scores, summarise(scores)


def _interval_panel(ax, scores: pd.DataFrame, summary: pd.DataFrame, archs: list[str]) -> None:
    y_of = {a: i for i, a in enumerate(archs)}
    for _, row in summary.iterrows():
        y, colour = y_of[row["arch"]], arch_colour(row["arch"])
        low, high = row["ci_low"], row["ci_high"]
        if np.isfinite(low) and np.isfinite(high):
            width = max(high - low, 0.0)
            ax.barh(y, width, left=low, height=BAR_HEIGHT, color=colour, alpha=0.75, edgecolor=colour, zorder=2)
        ax.plot([row["mean"]] * 2, [y - BAR_HEIGHT / 2, y + BAR_HEIGHT / 2], color="black", lw=1.8, zorder=3)
    seeds = scores[scores["arch"].isin(y_of)]
    ax.plot(seeds["value"], seeds["arch"].map(y_of), ls="none", marker="o", markersize=3.5,
            markerfacecolor="white", markeredgecolor="black", alpha=0.8, zorder=4)
    ax.set_yticks(range(len(archs)), [arch_label(a) for a in archs], fontsize=8)
    ax.set_ylim(len(archs) - 0.5, -0.5)  # the first arch on top
    ax.grid(axis="x", alpha=0.3)


def seeds_figure(frame: pd.DataFrame, env: str, split: str, path: Path) -> Figure | None:
    """Rows = the env's box metrics, columns = team sizes; ``frame`` holds the episodes of ``env`` on ``split``
    (scalar columns and ``seed``)."""
    if frame.empty:
        return None
    scores, summary = seed_summary(frame)
    metrics = [m for m in box_metrics(env) if (scores["metric"] == m).any()]
    if not metrics:
        return None
    sizes = sorted(summary["team_size"].unique())
    archs = archs_of(frame["arch"])
    fig, axes = grid(len(metrics), len(sizes), hspace=0.5, wspace=0.12 if len(sizes) > 1 else 0.4, left=1.25)
    for r, metric in enumerate(metrics):
        spec = metric_spec(metric)
        values = scores[scores["metric"] == metric]
        row = summary[summary["metric"] == metric]
        ends = np.concatenate([values["value"], row["ci_low"].dropna(), row["ci_high"].dropna()])
        pad = 0.06 * (np.ptp(ends) or max(abs(ends.mean()), 1.0))
        for c, size in enumerate(sizes):
            ax = axes[r, c]
            _interval_panel(ax, values[values["team_size"] == size], row[row["team_size"] == size], archs)
            ax.set_xlim(ends.min() - pad, ends.max() + pad)  # one scale along a row: sizes compare by eye
            if c:
                ax.tick_params(labelleft=False)
            arrow = "higher is better" if spec.higher_is_better else "lower is better"
            ax.set_xlabel(f"{spec.label} ({arrow})", fontsize=9)
            if r == 0:
                ax.set_title(f"{size} robots", fontsize=10)
    n_seeds = scores.groupby("arch", observed=True)["seed"].nunique()
    seeds_text = f"{n_seeds.min()}" if n_seeds.min() == n_seeds.max() else f"{n_seeds.min()}-{n_seeds.max()}"
    title = f"{env_title(env)}: {split_title(split)}, seed level ({seeds_text} seeds: one value per run)"
    shown = finish(fig, archs, path, title)
    caption = (f"{env_title(env)}: {split_title(split)}, the seed as the unit (as the claims treat it): each dot is "
               "one run's mean over its episodes; bar: 95% percentile bootstrap CI of the mean over seeds; black "
               "tick: that mean (summary.csv's mean, ci_low, ci_high). With one seed there is no bar. Set beside "
               "the box plots, which pool every episode of every seed." + other_files(shown))
    return Figure(shown, f"{env_title(env)}: {split_title(split)}, seed level", caption)
