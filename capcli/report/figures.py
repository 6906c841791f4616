"""Figures in the paper's layout, one colour per architecture everywhere (matplotlib, Agg).

- training_curves.png: team return (and HMT's quota met, steps to quota) vs env steps, mean and range over seeds.
- train_teams.png: the paper's Fig. 2 (training teams: HMT return, steps; HSN return, overlap).
- <env>_<split>_boxes.png: box plots per arch, rows = metrics, columns = team sizes. Boxes pool
  every episode of every seed (as the paper's; the figure's title says so); whiskers reach the furthest
  episode within 1.5 IQR; the white dot is the mean; no fliers drawn.
- <env>_<split>_seeds.png (figures_seeds.py): the same groups with the seed as the unit, as the claims
  treat it: each run's mean over its episodes, the mean over seeds and its 95% bootstrap CI.
- <env>_<split>_by_step.png: HMT % quota met / % lumber and concrete remaining by step; HSN %
  fully connected by step. Per-seed means first; line = mean over seeds, band = 95% CI. A quota
  remaining is clipped at 0 per episode: over-delivery counts as nothing left, never below zero.

Env-step axes read in thousands or millions ('200k', '2M'). Every figure is saved in the formats of
``figures_base.output`` (``capcli report --format png,pdf,svg --dpi N``); figures_base.py holds the grid,
legend and saving every figure shares.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
from matplotlib.collections import PolyCollection

from capcli.report.figures_base import (
    DPI,
    PANEL,
    Figure,
    Output,
    current_output,
    other_files,
    set_output,
    steps_axis,
)
from capcli.report.figures_base import archs_of as _archs
from capcli.report.figures_base import finish as _finish
from capcli.report.figures_base import grid as _grid
from capcli.report.figures_seeds import seeds_figure
from capcli.report.spec import (
    ENVS,
    arch_colour,
    arch_label,
    box_metrics,
    by_step,
    env_title,
    split_order,
    split_title,
)
from capcli.report.spec import metric as metric_spec
from capcli.report.stats import StepCurve, series_matrix, step_curves

__all__ = ["DPI", "PANEL", "Figure", "box_figure", "box_stats", "by_step_figure", "seeds_figure", "training_figure",
           "train_teams_figure", "write_figures"]

GRID_POINTS = 100
BOX_WIDTH = 0.6  # in units of the gap between boxes, as the paper's
POOLED = "boxes pool every episode of every seed"


class BoxStats(NamedTuple):
    """One box, as matplotlib's ``boxplot`` draws it: quartiles, whiskers at the furthest data
    within 1.5 IQR of the box (never inside it), and the mean."""

    q1: float
    median: float
    q3: float
    whislo: float
    whishi: float
    mean: float


def box_stats(values: np.ndarray) -> BoxStats:
    q1, median, q3 = np.percentile(values, [25, 50, 75])
    iqr = q3 - q1
    low = values[values >= q1 - 1.5 * iqr].min()
    high = values[values <= q3 + 1.5 * iqr].max()
    return BoxStats(q1, median, q3, min(low, q1), max(high, q3), values.mean())


def _segments(*ends: np.ndarray) -> np.ndarray:
    """x (or y) of many segments as one polyline, NaN between them: one artist, not one each."""
    return np.column_stack([*ends, np.full(len(ends[0]), np.nan)]).ravel()


def _box_panel(ax, frame: pd.DataFrame, metric: str, archs: list[str]) -> None:
    """Box plots drawn from their statistics, each kind of part as one artist (boxes, whiskers and
    caps, medians, means): ``Axes.boxplot`` makes six per box, and a sweep's figures have hundreds."""
    spec = metric_spec(metric)
    values = pd.to_numeric(frame[metric], errors="coerce").to_numpy(float) * spec.scale
    arch_of = frame["arch"].to_numpy()
    stats, present = [], []
    for arch in archs:
        v = values[arch_of == arch]
        v = v[~np.isnan(v)]
        if len(v):
            stats.append(box_stats(v))
            present.append(arch)
    if not stats:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks([])
        return
    # one array per statistic over the boxes (BoxStats holds one box's floats)
    q1, median, q3, whislo, whishi, mean = (np.array(column) for column in zip(*stats))
    x = np.arange(1, len(present) + 1, dtype=float)
    half, cap = BOX_WIDTH / 2, BOX_WIDTH / 4
    corners = [[(i - half, lo), (i + half, lo), (i + half, hi), (i - half, hi)] for i, lo, hi in zip(x, q1, q3)]
    ax.add_collection(PolyCollection(corners, facecolors=[arch_colour(a) for a in present], edgecolors="black",
                                     linewidths=1.0, zorder=2), autolim=True)
    ax.plot(_segments(x, x), _segments(q1, whislo), _segments(x, x), _segments(q3, whishi),
            _segments(x - cap, x + cap), _segments(whislo, whislo),
            _segments(x - cap, x + cap), _segments(whishi, whishi), color="black", lw=1.0, zorder=2)
    ax.plot(_segments(x - half, x + half), _segments(median, median), color="black", lw=1.0, zorder=2.1)
    ax.plot(
        x, mean, ls="none", marker="o", markerfacecolor="white", markeredgecolor="black", markersize=4, zorder=2.1
    )
    ax.set_xlim(0.5, len(present) + 0.5)
    ax.set_xticks(x, [arch_label(a) for a in present], rotation=30, ha="right", fontsize=8)
    arrow = "higher is better" if spec.higher_is_better else "lower is better"
    ax.set_ylabel(f"{spec.label}\n({arrow})", fontsize=9)
    ax.grid(axis="y", alpha=0.3)


def box_figure(episodes: pd.DataFrame, env: str, split: str, path: Path) -> Figure | None:
    frame = episodes[(episodes["env"] == env) & (episodes["split"] == split)]
    metrics = [m for m in box_metrics(env) if m in frame.columns]
    if frame.empty or not metrics:
        return None
    sizes = sorted(frame["team_size"].unique())
    archs = _archs(frame["arch"])
    fig, axes = _grid(len(metrics), len(sizes), hspace=0.4)
    for c, size in enumerate(sizes):
        at_size = frame[frame["team_size"] == size]
        for r, metric in enumerate(metrics):
            ax = axes[r, c]
            _box_panel(ax, at_size, metric, archs)
            if r == 0:
                ax.set_title(f"{size} robots", fontsize=10)
    title = f"{env_title(env)}: {split_title(split)}"
    shown = _finish(fig, archs, path, f"{title} ({POOLED})")
    caption = (f"{title}: " + ", ".join(metric_spec(m).label for m in metrics) +
               " per architecture and team size. The boxes pool every episode of every seed (so a seed with "
               "more episodes weighs more, and the spread is mostly within runs); dot = mean. The seed-level "
               "figure below treats each run as one value, as the claims do." + other_files(shown))
    return Figure(shown, title, caption)


def train_teams_figure(episodes: pd.DataFrame, path: Path) -> Figure | None:
    """The paper's Fig. 2: every architecture on the training teams, one panel per env metric."""
    frame = episodes[episodes["split"] == "train"]
    envs = [e for e in ENVS if (frame["env"] == e).any()] + sorted(set(frame["env"]) - set(ENVS))
    panels = [(env, m) for env in envs for m in box_metrics(env)
              if m in frame.columns and (frame["env"] == env).any()]
    if not panels:
        return None
    archs = _archs(frame["arch"])
    fig, axes = _grid(1, len(panels))
    for ax, (env, metric) in zip(axes[0], panels):
        _box_panel(ax, frame[frame["env"] == env], metric, archs)
        ax.set_title(f"{env_title(env)}: {metric_spec(metric).label}", fontsize=10)
    shown = _finish(fig, archs, path, f"Evaluation on the training teams ({POOLED})")
    return Figure(shown, "Training teams", "Every architecture evaluated on the teams it was trained on (the paper's "
                  "Fig. 2). The boxes pool every episode of every seed; the seed-level view of each env is "
                  "`<env>_train_seeds`." + other_files(shown))


def clipped(column: str) -> bool:
    """A share of a quota still to deliver: clipped at 0 per episode (an over-delivered quota has 0% left)."""
    return column.endswith("_remaining_by_step")


def env_step_curves(episodes: pd.DataFrame, env: str) -> dict[str, dict[tuple, StepCurve]]:
    """series column -> (split, team size, arch) -> curve, converting each series column once."""
    is_env = (episodes["env"] == env).to_numpy()
    keys = episodes[["split", "team_size", "arch", "seed"]]
    out = {}
    for s in by_step():
        if s.env != env or s.column not in episodes.columns:
            continue
        matrix, rows = series_matrix(episodes[s.column])  # the other env's rows are null
        if clipped(s.column):  # over-delivery is nothing left, not a negative amount left
            matrix = np.where(np.isnan(matrix), matrix, np.maximum(matrix, 0.0))
        keep = is_env[rows] & ~np.isnan(matrix).all(axis=1)
        if keep.any():
            out[s.column] = step_curves(matrix[keep], keys.iloc[rows[keep]], s.scale)
    return out


def by_step_figure(curves: dict[str, dict[tuple, StepCurve]], env: str, split: str, path: Path) -> Figure | None:
    series = [s for s in by_step() if s.env == env and any(k[0] == split for k in curves.get(s.column, ()))]
    if not series:
        return None
    groups = {k for s in series for k in curves[s.column] if k[0] == split}
    sizes = sorted({k[1] for k in groups})
    archs = _archs(k[2] for k in groups)
    one_size = len(sizes) == 1  # then the series sit side by side, not in a tall column
    fig, axes = _grid(1, len(series)) if one_size else _grid(len(series), len(sizes), hspace=0.35)
    for r, s in enumerate(series):
        for c, size in enumerate(sizes):
            ax = axes[0, r] if one_size else axes[r, c]
            for arch in archs:
                curve = curves[s.column].get((split, size, arch))
                if curve is None:
                    continue
                t = np.arange(1, len(curve.mean) + 1)
                ax.plot(t, curve.mean, color=arch_colour(arch), lw=1.6)
                if curve.n_seeds > 1:
                    ax.fill_between(t, curve.low, curve.high, color=arch_colour(arch), alpha=0.2, lw=0)
            ax.set_xlabel("episode step", fontsize=9)
            ax.set_ylabel(f"{s.label}\n(over-delivered = 0)" if clipped(s.column) else s.label, fontsize=9)
            if s.percent_of_episodes:
                ax.set_ylim(-3, 103)
            elif clipped(s.column):
                ax.set_ylim(bottom=0)
            ax.grid(alpha=0.3)
            if r == 0 or one_size:
                ax.set_title(f"{size} robots", fontsize=10)
    title = f"{env_title(env)}: {split_title(split)}, by step"
    shown = _finish(fig, archs, path, title)
    caption = (f"{title}: " + ", ".join(s.label for s in series) +
               " (line: mean over seeds of the per-seed mean over episodes; band: 95% bootstrap CI over seeds)." +
               (" A quota remaining is clipped at 0 in each episode: a team that delivered more than the quota "
                "has 0% left." if any(clipped(s.column) for s in series) else "") + other_files(shown))
    return Figure(shown, title, caption)


CURVE_PANELS = (("return", "team return (rollout mean)", 1.0), ("quota_met", "% episodes meeting the quota", 100.0),
                ("steps_to_quota", "steps to quota (100 = not met)", 1.0))
"""Training-curve panels: the return for every env, plus the per-episode quota statistics where logged."""


def _curve_panels(curves: pd.DataFrame) -> tuple[list[tuple[str, str, str, float]], list[str]]:
    """The panels to draw, and a note for each panel left out because it holds no information: a quota
    statistic with one value in every update of every run (HMT under the paper's rules at a small budget:
    no episode meets the quota, so 0% and 100 steps throughout). The return is always drawn."""
    envs = [e for e in ENVS if (curves["env"] == e).any()] + sorted(set(curves["env"]) - set(ENVS))
    panels, left_out = [], []
    for env in envs:
        rows = curves[curves["env"] == env]
        for column, label, scale in CURVE_PANELS:
            if column not in rows.columns or not rows[column].notna().any():
                continue
            values = pd.to_numeric(rows[column], errors="coerce").dropna() * scale
            if column != "return" and values.min() == values.max():
                left_out.append(f"{env_title(env)}'s {label.split(' (')[0]} ({values.iloc[0]:g} in every update of "
                                f"every run)")
                continue
            panels.append((env, column, label, scale))
    return panels, left_out


def training_figure(curves: pd.DataFrame, path: Path) -> Figure | None:
    if curves.empty:
        return None
    archs = _archs(curves["arch"])
    panels, left_out = _curve_panels(curves)
    fig, axes = _grid(1, len(panels))
    top = float(curves["step"].max())
    for ax, (env, column, label, scale) in zip(axes[0], panels):
        for arch in archs:
            runs = curves[(curves["env"] == env) & (curves["arch"] == arch)].dropna(subset=[column])
            if runs.empty:
                continue
            per_seed = [g.sort_values("step") for _, g in runs.groupby("seed")]
            lo = max(g["step"].iloc[0] for g in per_seed)
            hi = min(g["step"].iloc[-1] for g in per_seed)  # the range every seed has reached
            if hi <= lo:
                lo, hi = per_seed[0]["step"].iloc[0], per_seed[0]["step"].iloc[-1]
                per_seed = per_seed[:1]
            x = np.linspace(lo, hi, GRID_POINTS)
            y = scale * np.stack([np.interp(x, g["step"], g[column]) for g in per_seed])
            ax.plot(x, y.mean(axis=0), color=arch_colour(arch), lw=1.6)
            if len(per_seed) > 1:
                ax.fill_between(x, y.min(axis=0), y.max(axis=0), color=arch_colour(arch), alpha=0.2, lw=0)
        ax.set_title(env_title(env), fontsize=10)
        ax.set_xlabel("env steps", fontsize=9)
        steps_axis(ax, top)
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3)
    shown = _finish(fig, archs, path, "Training curves")
    return Figure(shown, "Training curves",
                  "During training (stochastic actions, training teams), against env steps: team return and, for "
                  "HMT, the share of episodes that met the quota and the steps to quota (an episode that misses "
                  "the quota counts its full length), each a mean over the episodes finished in an update. Line: "
                  "mean over seeds; band: the range over seeds; drawn over the steps every seed has reached." +
                  (" Left out, as flat lines that hold no information: " + "; ".join(left_out) + "." if left_out
                   else "") +
                  (" No HMT run met the quota in training: under the paper's rules (`env.variant=paper`) a team is "
                   "paid not to finish, and at a small budget none does (docs/hmt_reward.md); `env.variant=per_unit` "
                   "with `algo.ent_coef=0.03` learns it." if any(n.startswith(env_title("hmt")) for n in left_out)
                   else "") +
                  other_files(shown))


def _render(task: tuple) -> Figure | None:
    """One figure, in the formats the caller asked for (a worker process does not share its module state)."""
    fn, args, output = task
    before = current_output()
    set_output(output)
    try:
        return fn(*args)
    finally:
        set_output(before)


def write_figures(episodes: pd.DataFrame, curves: pd.DataFrame, out: Path, workers: int | None = None) -> list[Figure]:
    """Every figure the store allows. Drawing is most of the cost, so each figure becomes a task
    with only the data it needs (small to pickle), drawn in ``workers`` processes (default: 2
    for a large store when the machine has 2 cores, else 1)."""
    out.mkdir(parents=True, exist_ok=True)
    tasks: list[tuple] = [(training_figure, (curves, out / "training_curves.png"))]
    if not episodes.empty:
        # Box plots need only scalar columns: filtering them is cheap, the per-step lists are not.
        slim = episodes[[c for c in ("env", "split", "team_size", "arch", "seed", "return", "steps", "overlap")
                         if c in episodes.columns]]
        tasks.append((train_teams_figure, (slim[slim["split"] == "train"], out / "train_teams.png")))
        splits = set(slim["split"].unique())
        for env in sorted(slim["env"].unique()):
            step = env_step_curves(episodes, env)
            for split in split_order(splits):
                if split != "train":  # the training teams' boxes are train_teams.png
                    part = slim[(slim["env"] == env) & (slim["split"] == split)]
                    tasks.append((box_figure, (part, env, split, out / f"{env}_{split}_boxes.png")))
                if "seed" in slim.columns:
                    part = slim[(slim["env"] == env) & (slim["split"] == split)]
                    tasks.append((seeds_figure, (part, env, split, out / f"{env}_{split}_seeds.png")))
                step_split = {col: {k: v for k, v in c.items() if k[0] == split} for col, c in step.items()}
                tasks.append((by_step_figure, (step_split, env, split, out / f"{env}_{split}_by_step.png")))
    output: Output = current_output()
    tasks = [(fn, args, output) for fn, args in tasks]
    if workers is None:
        workers = min(2, os.cpu_count() or 1) if len(episodes) > 50_000 else 1
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers) as pool:
            figures = list(pool.map(_render, tasks))
    else:
        figures = [_render(t) for t in tasks]
    return [f for f in figures if f is not None]
