"""Statistics over seeds: seeds are the unit of replication, episodes within a seed are not.

Every statistic starts from *seed scores*: the mean of a metric over one seed's episodes in a
group (env x split x team size x arch). Across seeds: mean, std, IQM and a 95% percentile
bootstrap CI (``scipy.stats.bootstrap``, fixed seed). The comparisons used by the claims follow
rliable (Agarwal et al., 2021): probability of improvement and difference of IQMs, with a
bootstrap over seeds that resamples each arch and team size independently (stratified).
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pandas as pd
from scipy import stats

from capcli.report.spec import env_metrics, metrics

CONFIDENCE = 0.95
N_RESAMPLES = 2000
BOOTSTRAP_SEED = 2023
BAND_RESAMPLES = 1000  # CI bands of by-step curves and training curves: one per step, drawn only
METHOD = "percentile"  # BCa's jackknife is undefined or unstable with 2-5 seeds
GROUP = ["env", "split", "team_size", "arch"]


def _rng() -> np.random.Generator:
    return np.random.default_rng(BOOTSTRAP_SEED)


def iqm(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean (rliable's IQM): the mean of the middle 50%; the mean below 4 values."""
    return stats.trim_mean(values, 0.25, axis=axis)


def bootstrap_ci(samples: Sequence[np.ndarray], statistic, n_resamples: int = N_RESAMPLES) -> tuple[float, float]:
    """Percentile CI of ``statistic(*samples, axis=-1)``, each sample resampled independently.

    NaN when a sample has fewer than 2 values (a bootstrap of one seed says nothing).
    """
    if any(np.shape(s)[-1] < 2 for s in samples):
        return float("nan"), float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # degenerate resamples (all seeds equal) are fine here
        res = stats.bootstrap(
            tuple(samples), statistic, n_resamples=n_resamples, vectorized=True, axis=-1,
            confidence_level=CONFIDENCE, method=METHOD, rng=_rng(),
        )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def _mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def mean_ci_rows(values: np.ndarray, n_resamples: int = N_RESAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """CI of the mean for each row of ``values`` (groups x seeds), all rows in one bootstrap call."""
    low = np.full(values.shape[0], np.nan)
    high = np.full(values.shape[0], np.nan)
    if values.shape[0] == 0 or values.shape[1] < 2:
        return low, high
    # Rows whose seeds agree exactly (0% or 100% by step) have the CI [v, v]: no resampling.
    flat = values.min(axis=1) == values.max(axis=1)
    low[flat] = high[flat] = values[flat, 0]
    if flat.all():
        return low, high
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = stats.bootstrap(
            (values[~flat],), _mean, n_resamples=n_resamples, vectorized=True, axis=-1,
            confidence_level=CONFIDENCE, method=METHOD, rng=_rng(),
        )
    low[~flat] = res.confidence_interval.low
    high[~flat] = res.confidence_interval.high
    return low, high


# --- tables --------------------------------------------------------------------------------


def metric_columns(episodes: pd.DataFrame) -> list[str]:
    return [m.column for m in metrics() if m.column in episodes.columns]


def seed_scores(episodes: pd.DataFrame) -> pd.DataFrame:
    """Long table: one row per group x seed x metric with the seed's mean and its episode count."""
    cols = metric_columns(episodes)
    frame = episodes[GROUP + ["seed"] + cols].copy()
    for col in cols:  # bools (quota met, connected) become 0/1 so their mean is a rate
        frame[col] = pd.to_numeric(frame[col], errors="coerce").astype(float)
    grouped = frame.groupby(GROUP + ["seed"], observed=True, sort=True)
    means = grouped[cols].mean()
    counts = grouped[cols].count()
    long = means.stack(future_stack=True).rename("value").to_frame()
    long["n_episodes"] = counts.stack(future_stack=True)
    long = long.reset_index().rename(columns={f"level_{len(GROUP) + 1}": "metric"})
    # A metric that belongs to the other env is all-NaN there: drop it, not a zero-count row.
    applicable = {(env, m.column) for env in long["env"].unique() for m in env_metrics(env)}
    keep = [(e, m) in applicable for e, m in zip(long["env"], long["metric"])]
    long = long[np.asarray(keep, bool) & (long["n_episodes"] > 0)]
    scale = long["metric"].map({m.column: m.scale for m in metrics()}).astype(float)
    long["value"] = long["value"] * scale
    return long.reset_index(drop=True)


def episode_spread(episodes: pd.DataFrame) -> pd.DataFrame:
    """Std of each metric over all episodes of a group (the spread the box plots show)."""
    cols = metric_columns(episodes)
    frame = episodes[GROUP + cols].copy()
    for col in cols:
        frame[col] = pd.to_numeric(frame[col], errors="coerce").astype(float)
    spread = frame.groupby(GROUP, observed=True)[cols].std().stack(future_stack=True).rename("episode_std")
    spread = spread.reset_index().rename(columns={f"level_{len(GROUP)}": "metric"})
    scale = spread["metric"].map({m.column: m.scale for m in metrics()}).astype(float)
    spread["episode_std"] = spread["episode_std"] * scale
    return spread


def summarise(scores: pd.DataFrame, spread: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per group x metric: n_seeds, n_episodes, mean, std, IQM, CI of the mean over seeds."""
    keys = GROUP + ["metric"]
    grouped = scores.groupby(keys, observed=True, sort=True)["value"]
    table = pd.DataFrame({
        "n_seeds": grouped.count(),
        "n_episodes": scores.groupby(keys, observed=True, sort=True)["n_episodes"].sum(),
        "mean": grouped.mean(),
        "std": grouped.std(ddof=1),
        "iqm": grouped.agg(lambda v: float(iqm(v.to_numpy()))),
    })
    table["ci_low"] = np.nan
    table["ci_high"] = np.nan
    # Groups with the same number of seeds share one vectorised bootstrap call.
    values = grouped.agg(lambda v: tuple(v.to_numpy()))
    for n, idx in table.groupby("n_seeds").groups.items():
        if n < 2:
            continue
        matrix = np.array([values[i] for i in idx], dtype=float)
        low, high = mean_ci_rows(matrix)
        table.loc[idx, "ci_low"] = low
        table.loc[idx, "ci_high"] = high
    table = table.reset_index()
    if spread is not None:
        table = table.merge(spread, on=keys, how="left")
    return table


# --- per-step series --------------------------------------------------------------------------


def series_matrix(column: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """A column of equal-length lists as (float32 matrix of the non-null rows, their positions).

    Reads Arrow buffers chunk by chunk (no per-row Python, no copy of the other rows); a ragged
    column (lists of different lengths) is padded with each row's last value, row by row.
    """
    import pyarrow as pa

    arr = pa.array(column.to_numpy(object), from_pandas=True) if column.dtype == object else pa.array(column)
    chunks = arr.chunks if isinstance(arr, pa.ChunkedArray) else [arr]
    valid = np.concatenate([np.asarray(c.is_valid()) for c in chunks]) if chunks else np.zeros(0, bool)
    rows = np.flatnonzero(valid)
    if len(rows) == 0:
        return np.zeros((0, 0), np.float32), rows
    lengths = np.concatenate([np.asarray(c.value_lengths().drop_null()) for c in chunks])
    width = int(lengths.max())
    if (lengths == width).all():
        flat = np.concatenate([c.flatten().cast(pa.float32()).to_numpy(zero_copy_only=False) for c in chunks])
        return flat.reshape(len(rows), width), rows
    out = np.full((len(rows), width), np.nan, np.float32)
    for i, row in enumerate(r for c in chunks for r in c.to_pylist() if r is not None):
        if row:
            out[i, : len(row)] = row
            out[i, len(row):] = row[-1]
    return out, rows


class StepCurve(NamedTuple):
    mean: np.ndarray   # (steps,) mean over seeds of the per-seed mean over episodes
    low: np.ndarray    # 95% CI over seeds (NaN with one seed)
    high: np.ndarray
    n_seeds: int


def step_curves(matrix: np.ndarray, keys: pd.DataFrame, scale: float = 1.0) -> dict[tuple, StepCurve]:
    """Per-step curves of every group in ``keys`` (its columns but the last, ``seed``).

    ``matrix``: (episodes x steps), rows aligned with ``keys``. Per seed first (mean over its
    episodes), then mean and CI across seeds; curves with equal seed counts share one bootstrap.
    """
    keys = keys.reset_index(drop=True)
    per_seed: dict[tuple, list[np.ndarray]] = {}
    for key, idx in keys.groupby(list(keys.columns), observed=True, sort=True).indices.items():
        per_seed.setdefault(tuple(key[:-1]), []).append(scale * matrix[idx].mean(axis=0, dtype=np.float64))
    curves: dict[tuple, StepCurve] = {}
    by_count: dict[int, list[tuple]] = {}
    for group, rows in per_seed.items():
        by_count.setdefault(len(rows), []).append(group)
    for n, groups in by_count.items():
        stacked = np.stack([np.stack(per_seed[g]) for g in groups])       # (groups, seeds, steps)
        flat = stacked.transpose(0, 2, 1).reshape(-1, n)                   # (groups * steps, seeds)
        low, high = mean_ci_rows(flat, BAND_RESAMPLES)
        steps = stacked.shape[2]
        for i, g in enumerate(groups):
            sl = slice(i * steps, (i + 1) * steps)
            curves[g] = StepCurve(stacked[i].mean(axis=0), low[sl], high[sl], n)
    return curves


# --- comparisons (claims) ---------------------------------------------------------------------


def _prob_greater(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + 0.5 P(X = Y) over all pairs of the last axes (Mann-Whitney U / (n m))."""
    gt = (x[..., :, None] > y[..., None, :]).mean(axis=(-2, -1))
    eq = (x[..., :, None] == y[..., None, :]).mean(axis=(-2, -1))
    return gt + 0.5 * eq


class Comparison(NamedTuple):
    estimate: float
    low: float
    high: float


def probability_of_improvement(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]) -> Comparison:
    """rliable's P(X > Y): mean over tasks (team sizes) of P(seed score of X > that of Y).

    ``xs[t]``, ``ys[t]``: seed scores of task t, oriented so that larger is better.
    """
    tasks = len(xs)

    def statistic(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        total = np.zeros(())  # an array from the start (sum()'s 0 + x is the same number, but an int to a checker)
        for t in range(tasks):
            total = total + _prob_greater(samples[t], samples[tasks + t])
        return total / tasks

    estimate = float(statistic(*xs, *ys))
    low, high = bootstrap_ci([*xs, *ys], statistic)
    return Comparison(estimate, low, high)


def iqm_difference(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]) -> Comparison:
    """IQM(X) - IQM(Y) of the seed scores pooled over tasks, with a stratified bootstrap CI."""
    tasks = len(xs)

    def statistic(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        x = np.concatenate(samples[:tasks], axis=-1)
        y = np.concatenate(samples[tasks:], axis=-1)
        return iqm(x) - iqm(y)

    estimate = float(statistic(*xs, *ys))
    low, high = bootstrap_ci([*xs, *ys], statistic)
    return Comparison(estimate, low, high)


def mean_difference(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]) -> Comparison:
    """Mean over tasks of mean(X) - mean(Y) of the seed scores, with a stratified bootstrap CI.

    The statistic of the "comparable" and "no more than" checks: its permutation test by shift
    (``shifted_pvalues``) tests the same quantity that the CI shows.
    """
    tasks = len(xs)

    def statistic(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.asarray(sum(np.mean(samples[t], axis=-1) - np.mean(samples[tasks + t], axis=-1)
                              for t in range(tasks)) / tasks)

    estimate = float(statistic(*xs, *ys))
    low, high = bootstrap_ci([*xs, *ys], statistic)
    return Comparison(estimate, low, high)


EXACT_LIMIT = 200_000  # labelings enumerated exactly up to this many; sampled beyond
N_PERMUTATIONS = 20_000
_TIE = 1e-9  # relative tolerance for "at least as extreme": float noise in a sum is not evidence


@functools.lru_cache(maxsize=64)
def _relabellings(total: int, n: int) -> np.ndarray:
    """Every labelling of ``n`` of ``total`` seeds as A, or a fixed random sample of them, as
    0/1 masks (labellings x total).

    A fixed sample (seeded) is as valid as a fresh one for every test, and cached it makes a
    calibration of thousands of tests cheap.
    """
    from itertools import combinations
    from math import comb

    if comb(total, n) <= 5_000:
        picks = np.array(list(combinations(range(total), n)))
        mask = np.zeros((len(picks), total), bool)
        np.put_along_axis(mask, picks, True, axis=1)
    else:
        mask = _rng().permuted(np.tile(np.arange(total) < n, (N_PERMUTATIONS, 1)), axis=1)
    mask = mask.astype(float)
    mask.setflags(write=False)
    return mask


def _task_null(x: np.ndarray, y: np.ndarray, statistic: str) -> np.ndarray:
    """The statistic of every relabelling of one task's pooled seed scores (or a random sample)."""
    pooled, n = np.concatenate([x, y]), len(x)
    m = len(pooled) - n
    mask = _relabellings(len(pooled), n)
    if statistic == "mean":
        a_sum = mask @ pooled
        return a_sum / n - (pooled.sum() - a_sum) / m
    # P(A > B) + 0.5 P(A = B) is Mann-Whitney's U / (n m), and U is A's rank sum (midranks for
    # ties) less n (n + 1) / 2: one product per relabelling instead of n x m comparisons.
    ranks = stats.rankdata(pooled)
    return (mask @ ranks - n * (n + 1) / 2) / (n * m)


def _combined_null(nulls: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """The mean over tasks of independent relabellings per task: exact while cheap, else sampled."""
    if np.prod([float(len(n)) for n in nulls]) <= EXACT_LIMIT:
        total = np.zeros(1)
        for n in nulls:  # every combination of the tasks' relabellings
            total = (total[:, None] + n[None, :]).ravel()
    else:
        total = np.zeros(N_PERMUTATIONS)
        for n in nulls:  # in this order: the same draws as ever
            total = total + rng.choice(n, N_PERMUTATIONS)
    return total / len(nulls)


def permutation_pvalues(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray],
                        statistic: str = "prob") -> tuple[float, float]:
    """One-sided p-values (A above B, A below B) of a stratified permutation test.

    Seeds are relabelled within each task (team size). ``statistic``: ``"prob"``, P(A > B)
    averaged over tasks (as in ``probability_of_improvement``), or ``"mean"``, the mean over
    tasks of mean(A) - mean(B). Exact (every relabelling) while that is cheap, Monte Carlo
    otherwise. 3 vs 3 seeds all in one order is the smallest p possible at one task, 1/20.
    """
    rng = _rng()
    xs = [np.asarray(x, float) for x in xs]
    ys = [np.asarray(y, float) for y in ys]
    per_task = _prob_greater if statistic == "prob" else (lambda x, y: np.mean(x) - np.mean(y))
    observed = float(np.mean([per_task(x, y) for x, y in zip(xs, ys)]))
    null = _combined_null([_task_null(x, y, statistic) for x, y in zip(xs, ys)], rng)
    tol = _TIE * max(1.0, abs(observed))
    return float(np.mean(null >= observed - tol)), float(np.mean(null <= observed + tol))


def permutation_pvalue(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]) -> float:
    """One-sided p-value of "A beats B" (P(A > B), stratified permutation test)."""
    return permutation_pvalues(xs, ys)[0]


def shifted_pvalues(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], shift: float) -> tuple[float, float]:
    """p-values of "mean(A) - mean(B) > shift" and of "< shift": a permutation test of A - shift
    against B (under a location shift, A - shift and B are exchangeable when the difference is
    exactly ``shift``, the boundary of both one-sided nulls)."""
    return permutation_pvalues([np.asarray(x, float) - shift for x in xs], ys, statistic="mean")


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (1979): family-wise error <= alpha under any dependence."""
    p = np.asarray(pvalues, float)
    order = np.argsort(p, kind="stable")
    adjusted = np.empty_like(p)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        adjusted[i] = running
    return adjusted.tolist()
