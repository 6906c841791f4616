"""Statistics over seeds: seeds are the unit of replication, episodes within a seed are not.

Every statistic starts from *seed scores*: the mean of a metric over one seed's episodes in a
group (env x split x team size x arch). Across seeds: mean, std, IQM and a 95% percentile
bootstrap CI (``scipy.stats.bootstrap``, fixed seed). The comparisons used by the claims follow
rliable (Agarwal et al., 2021): probability of improvement and difference of IQMs. Their tests and
bootstraps move whole runs: a run scores every team size, so its sizes are not independent draws.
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
#
# The run is the unit of replication: every team size, split and metric of a check is scored by the same
# trained runs, so their scores are correlated across sizes. Each comparison below takes one matrix per arch,
# (runs x tasks), rows aligned by seed, and every resampling moves whole rows: a permutation relabels whole
# runs and applies the same relabelling to every task; a bootstrap draws whole runs.

Runs = np.ndarray
"""(runs, tasks): one row per run (seed), one column per team size (or other task) that a check pools."""


def as_runs(scores) -> Runs:
    """A run matrix from a matrix, one run's 1-D vector of seeds (one task), or a list of per-task seed arrays
    whose positions are the same runs (``claims.run_matrix`` aligns them by seed)."""
    if isinstance(scores, np.ndarray):
        return scores.astype(float)[:, None] if scores.ndim == 1 else scores.astype(float)
    columns = [np.asarray(x, float) for x in scores]
    if len({len(c) for c in columns}) > 1:
        raise ValueError("per-task seed arrays of different lengths: align them by seed first")
    return np.column_stack(columns)


class Comparison(NamedTuple):
    estimate: float
    low: float
    high: float


def _run_bootstrap(x: Runs, y: Runs, statistic) -> tuple[float, float]:
    """Percentile CI of ``statistic(xb, yb)`` over resamples of whole runs, each arch on its own.

    ``statistic`` takes (resamples, runs, tasks) arrays and returns (resamples,). NaN with under 2 runs a side.
    """
    if len(x) < 2 or len(y) < 2:
        return float("nan"), float("nan")
    rng = _rng()
    xb = x[rng.integers(0, len(x), (N_RESAMPLES, len(x)))]
    yb = y[rng.integers(0, len(y), (N_RESAMPLES, len(y)))]
    values = statistic(xb, yb)
    tail = 100 * (1 - CONFIDENCE) / 2
    return float(np.percentile(values, tail)), float(np.percentile(values, 100 - tail))


def _prob_runs(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """rliable's P(X > Y) per task, averaged over tasks; x (..., na, T), y (..., nb, T)."""
    gt = (x[..., :, None, :] > y[..., None, :, :]).mean(axis=(-3, -2))
    eq = (x[..., :, None, :] == y[..., None, :, :]).mean(axis=(-3, -2))
    return (gt + 0.5 * eq).mean(axis=-1)


def _mean_runs(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return x.mean(axis=(-2, -1)) - y.mean(axis=(-2, -1))


def probability_of_improvement(xs, ys) -> Comparison:
    """rliable's P(X > Y): mean over tasks (team sizes) of P(run score of X > that of Y), larger is better,
    with a bootstrap CI over whole runs."""
    x, y = as_runs(xs), as_runs(ys)
    return Comparison(float(_prob_runs(x, y)), *_run_bootstrap(x, y, _prob_runs))


def iqm_difference(xs, ys) -> Comparison:
    """IQM(X) - IQM(Y) of the run scores pooled over tasks, with a bootstrap CI over whole runs."""
    x, y = as_runs(xs), as_runs(ys)

    def statistic(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return iqm(a.reshape(*a.shape[:-2], -1)) - iqm(b.reshape(*b.shape[:-2], -1))

    return Comparison(float(statistic(x, y)), *_run_bootstrap(x, y, statistic))


def mean_difference(xs, ys) -> Comparison:
    """Mean over tasks of mean(X) - mean(Y), with a bootstrap CI over whole runs: the quantity that the
    "comparable" and "no more than" checks test."""
    x, y = as_runs(xs), as_runs(ys)
    return Comparison(float(_mean_runs(x, y)), *_run_bootstrap(x, y, _mean_runs))


EXACT_LIMIT = 5_000  # relabellings of whole runs enumerated exactly up to this many (252 at 5 vs 5); sampled beyond
N_PERMUTATIONS = 20_000
_TIE = 1e-9  # relative tolerance for "at least as extreme": float noise in a sum is not evidence
STATISTICS = ("prob", "mean", "welch")


@functools.lru_cache(maxsize=64)
def _relabellings(total: int, n: int) -> tuple[np.ndarray, bool]:
    """Every labelling of ``n`` of ``total`` runs as A, or a fixed random sample of them, as 0/1 masks
    (labellings x total), and whether the set is exact (it then holds the observed labelling).

    A fixed sample (seeded) is as valid as a fresh one for every test, and cached it makes a calibration of
    thousands of tests cheap.
    """
    from itertools import combinations
    from math import comb

    exact = comb(total, n) <= EXACT_LIMIT
    if exact:
        picks = np.array(list(combinations(range(total), n)))
        mask = np.zeros((len(picks), total), bool)
        np.put_along_axis(mask, picks, True, axis=1)
    else:
        mask = _rng().permuted(np.tile(np.arange(total) < n, (N_PERMUTATIONS, 1)), axis=1)
    mask = mask.astype(float)
    mask.setflags(write=False)
    return mask, exact


@functools.lru_cache(maxsize=256)
def smallest_pvalue(na: int, nb: int) -> float:
    """The smallest one-sided p-value that a permutation test of whole runs can give at ``na`` vs ``nb`` runs:
    1 / C(na + nb, na) (exact), or 1 / (B + 1) when the relabellings are sampled."""
    from math import comb

    total = comb(na + nb, na)
    return 1.0 / total if total <= EXACT_LIMIT else 1.0 / (N_PERMUTATIONS + 1)


def _null_statistics(pooled: np.ndarray, na: int, statistic: str) -> np.ndarray:
    """The statistic under every relabelling (row of the mask) of the pooled runs (N, T)."""
    mask, _ = _relabellings(len(pooled), na)
    nb = len(pooled) - na
    if statistic == "prob":
        # P(A > B) + 0.5 P(A = B) is Mann-Whitney's U / (na nb), and U is A's rank sum (midranks for ties) less
        # na (na + 1) / 2: one product per relabelling and task instead of na x nb comparisons.
        # midranks per column by counting (N is a few dozen runs at most): rank = #below + (#equal + 1) / 2
        below = (pooled[None, :, :] < pooled[:, None, :]).sum(axis=1)
        equal = (pooled[None, :, :] == pooled[:, None, :]).sum(axis=1)
        ranks = below + (equal + 1) / 2
        return ((mask @ ranks - na * (na + 1) / 2) / (na * nb)).mean(axis=1)
    if statistic == "mean":
        a_sum = mask @ pooled
        return (a_sum / na - (pooled.sum(axis=0) - a_sum) / nb).mean(axis=1)
    # Welch's t of the runs' means over tasks: studentised, so its permutation test keeps its level when the
    # two archs' spreads differ (Janssen 1997; Chung and Romano 2013), where the plain difference does not.
    run = pooled.mean(axis=1)
    a_sum, a_sq = mask @ run, mask @ run**2
    b_sum, b_sq = run.sum() - a_sum, (run**2).sum() - a_sq
    var_a = np.maximum(a_sq - a_sum**2 / na, 0.0) / max(na - 1, 1)
    var_b = np.maximum(b_sq - b_sum**2 / nb, 0.0) / max(nb - 1, 1)
    diff = a_sum / na - b_sum / nb
    floor = 1e-12 * max(1.0, float(np.abs(run).max()))  # all runs equal: a zero difference is t = 0, not NaN
    return diff / np.sqrt(var_a / na + var_b / nb + floor**2)


def _observed(x: Runs, y: Runs, statistic: str) -> float:
    if statistic == "prob":
        return float(_prob_runs(x, y))
    if statistic == "mean":
        return float(_mean_runs(x, y))
    run_x, run_y = x.mean(axis=1), y.mean(axis=1)
    var = run_x.var(ddof=1) / len(run_x) + run_y.var(ddof=1) / len(run_y)
    floor = 1e-12 * max(1.0, float(np.abs(np.concatenate([run_x, run_y])).max()))
    return float((run_x.mean() - run_y.mean()) / np.sqrt(var + floor**2))


def permutation_pvalues(xs, ys, statistic: str = "prob") -> tuple[float, float]:
    """One-sided p-values (A above B, A below B) of a permutation test that relabels whole runs.

    ``xs``, ``ys``: run matrices (runs x tasks) or per-task seed arrays aligned by run (``as_runs``). One
    relabelling moves a run with all its tasks. ``statistic``: ``"prob"``, P(A > B) averaged over tasks;
    ``"mean"``, the mean over tasks of mean(A) - mean(B); ``"welch"``, Welch's t of the runs' means over tasks.
    Exact (every relabelling) up to ``EXACT_LIMIT`` of them, else ``N_PERMUTATIONS`` sampled ones with
    p = (b + 1) / (B + 1), never 0. At n vs n runs the smallest p is 1 / C(2n, n): 0.05 at 3, 1/252 at 5.
    """
    if statistic not in STATISTICS:
        raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")
    x, y = as_runs(xs), as_runs(ys)
    observed = _observed(x, y, statistic)
    null = _null_statistics(np.vstack([x, y]), len(x), statistic)
    tol = _TIE * max(1.0, abs(observed))
    above, below = np.sum(null >= observed - tol), np.sum(null <= observed + tol)
    if _relabellings(len(x) + len(y), len(x))[1]:  # exact: the observed labelling is one of them
        return float(above / len(null)), float(below / len(null))
    return float((above + 1) / (len(null) + 1)), float((below + 1) / (len(null) + 1))


def permutation_pvalue(xs, ys) -> float:
    """One-sided p-value of "A beats B" (P(A > B), whole runs relabelled)."""
    return permutation_pvalues(xs, ys)[0]


def welch_pvalues(xs, ys) -> tuple[float, float]:
    """One-sided p-values (A above B, A below B) of Welch's t on the runs' means over tasks, with Hsu's
    min(na, nb) - 1 degrees of freedom. NaN where both archs' runs are all equal (no spread to test against)."""
    from scipy.special import stdtr  # the t distribution's CDF as a ufunc: calibrations run it millions of times

    x, y = as_runs(xs).mean(axis=1), as_runs(ys).mean(axis=1)
    if len(x) < 2 or len(y) < 2 or (np.ptp(x) == 0 and np.ptp(y) == 0):
        return float("nan"), float("nan")
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    t = (x.mean() - y.mean()) / np.sqrt(vx + vy)
    # Hsu's degrees of freedom, min(na, nb) - 1, not Welch-Satterthwaite's: with 3-5 runs and spreads up to 36x
    # apart, Welch-Satterthwaite's df rejects 5.7% at nominal 5% (C2's most unequal pair, 3 runs); Hsu's keeps the
    # level for any ratio of the spreads (Scheffe 1970), at some power
    df = min(len(x), len(y)) - 1.0
    below = float(stdtr(df, t))
    return 1.0 - below, below


def run_pvalues(xs, ys, shift: float = 0.0) -> tuple[float, float]:
    """The claims' test: one-sided p-values of "A - shift above B" and "below B", each the larger of the
    whole-run permutation test of P(A > B) (``permutation_pvalues``) and Welch's t-test on the runs' means.

    Rejecting only where both reject keeps the level of each: the permutation test is exact for
    exchangeable runs, but with 3-5 runs it rejects too often when two archs' spreads differ (0.087 at a 36x
    ratio and 3 runs); Welch's t with Hsu's degrees of freedom keeps its level for any ratio of the spreads,
    and the permutation test guards it against the runs' departures from normality. Measured: ``capcli report
    calibrate``; docs/results/converged/calibration.md. Its p is never below the permutation test's
    1 / C(na + nb, na).
    """
    x, y = as_runs(xs) - shift, as_runs(ys)
    perm = permutation_pvalues(x, y, "prob")
    welch = welch_pvalues(x, y)
    return tuple(max(p, w) if np.isfinite(w) else p for p, w in zip(perm, welch))  # type: ignore[return-value]


def shifted_pvalues(xs, ys, shift: float) -> tuple[float, float]:
    """p-values of "mean(A) - mean(B) > shift" and of "< shift" (``run_pvalues`` of A - shift against B: at
    the boundary the two are alike)."""
    return run_pvalues(xs, ys, shift)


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
