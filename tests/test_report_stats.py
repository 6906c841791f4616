"""Statistics of the report: seed scores, summary values by hand, CI coverage, comparisons."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from capcli.report import stats
from capcli.report._synth import synth_frame
from capcli.report.spec import env_metrics


def _episodes(seed_returns: dict[int, list[float]], arch: str = "ca_mlp", env: str = "hmt") -> pd.DataFrame:
    rows = []
    for seed, returns in seed_returns.items():
        for i, r in enumerate(returns):
            rows.append({"env": env, "split": "new-teams", "team_size": 3, "arch": arch, "seed": seed,
                         "return": r, "steps": 10 * (i + 1), "quota_met": i % 2 == 0})
    return pd.DataFrame(rows)


def test_summary_values_by_hand():
    # Seed means 1, 2, 3, 10 (each seed: two episodes around its mean).
    ep = _episodes({0: [0.0, 2.0], 1: [2.0, 2.0], 2: [1.0, 5.0], 3: [9.0, 11.0]})
    summary = stats.summarise(stats.seed_scores(ep), stats.episode_spread(ep)).set_index("metric")
    r = summary.loc["return"]
    assert r["n_seeds"] == 4 and r["n_episodes"] == 8
    assert r["mean"] == pytest.approx(4.0)
    assert r["std"] == pytest.approx(np.std([1, 2, 3, 10], ddof=1))
    assert r["iqm"] == pytest.approx(2.5)  # middle two of 1, 2, 3, 10
    assert r["episode_std"] == pytest.approx(np.std([0, 2, 2, 2, 1, 5, 9, 11], ddof=1))
    assert r["ci_low"] <= 4.0 <= r["ci_high"]
    assert 1.0 <= r["ci_low"] and r["ci_high"] <= 10.0  # a bootstrap mean cannot leave the seeds' range
    # Bools become a percentage; every seed met the quota in 1 of its 2 episodes.
    q = summary.loc["quota_met"]
    assert q["mean"] == pytest.approx(50.0) and q["std"] == pytest.approx(0.0)
    assert summary.loc["steps", "mean"] == pytest.approx(15.0)
    assert "overlap" not in summary.index  # an HSN metric has no row for HMT


def test_one_seed_gives_nan_ci_not_an_error():
    ep = _episodes({0: [1.0, 3.0]})
    r = stats.summarise(stats.seed_scores(ep)).set_index("metric").loc["return"]
    assert r["mean"] == pytest.approx(2.0) and r["n_seeds"] == 1
    assert np.isnan(r["ci_low"]) and np.isnan(r["ci_high"]) and np.isnan(r["std"])


def test_ci_covers_the_true_mean_at_about_the_nominal_rate():
    rng = np.random.default_rng(0)
    reps, true_mean = 400, 3.0
    for n, lo, hi in ((10, 0.85, 0.99), (3, 0.55, 0.90)):
        samples = rng.normal(true_mean, 1.0, (reps, n))
        low, high = stats.mean_ci_rows(samples)
        coverage = np.mean((low <= true_mean) & (true_mean <= high))
        # Percentile bootstrap: close to 95% with 10 seeds, well under it with 3 (as REPORT.md says).
        assert lo <= coverage <= hi, (n, coverage)


def test_iqm_matches_rliable_definition():
    x = np.array([5.0, 1.0, 2.0, 3.0, 4.0, 100.0, 6.0, 7.0])
    assert stats.iqm(x) == pytest.approx(sps.trim_mean(x, 0.25)) == pytest.approx(np.mean([3, 4, 5, 6]))
    assert stats.iqm(np.array([1.0, 2.0, 9.0])) == pytest.approx(4.0)  # < 4 values: the mean


def test_probability_of_improvement_by_hand():
    x, y = np.array([1.0, 2.0, 3.0]), np.array([0.0, 2.0, 5.0])
    # Pairs with x > y: (1,0) (2,0) (3,0) (3,2) = 4, one tie (2,2) = 0.5 -> 4.5 / 9
    c = stats.probability_of_improvement([x], [y])
    assert c.estimate == pytest.approx(0.5)
    assert 0.0 <= c.low <= c.estimate <= c.high <= 1.0
    # Two tasks average; complete dominance gives a CI of exactly [1, 1].
    c2 = stats.probability_of_improvement([x + 10, x], [y, y])
    assert c2.estimate == pytest.approx((1.0 + 0.5) / 2)
    dom = stats.probability_of_improvement([x + 10], [y])
    assert (dom.estimate, dom.low, dom.high) == (1.0, 1.0, 1.0)


def test_iqm_difference_by_hand():
    c = stats.iqm_difference([np.array([1.0, 2.0]), np.array([3.0, 4.0])], [np.array([0.0, 0.0, 1.0, 1.0])])
    assert c.estimate == pytest.approx(2.5 - 0.5)
    assert c.low <= c.estimate <= c.high


def test_step_curves_per_seed_first():
    # Seed 0 has 3 episodes, seed 1 has 1: per-seed means first, so each seed weighs the same.
    matrix = np.array([[0, 0], [0, 0], [0, 0], [1, 1]], dtype=np.float32)
    keys = pd.DataFrame({"split": ["s"] * 4, "team_size": [3] * 4, "arch": ["a"] * 4, "seed": [0, 0, 0, 1]})
    curve = stats.step_curves(matrix, keys, scale=100.0)[("s", 3, "a")]
    assert curve.n_seeds == 2
    np.testing.assert_allclose(curve.mean, [50.0, 50.0])
    assert np.all(curve.low <= curve.mean) and np.all(curve.mean <= curve.high)


def test_series_matrix_reads_arrow_lists_and_skips_nulls():
    import pyarrow as pa

    col = pd.Series(pd.arrays.ArrowExtensionArray(pa.array([[1, 0], None, [0, 1]], pa.list_(pa.int64()))))
    matrix, rows = stats.series_matrix(col)
    np.testing.assert_array_equal(rows, [0, 2])
    np.testing.assert_array_equal(matrix, [[1, 0], [0, 1]])
    ragged, _ = stats.series_matrix(pd.Series([[1.0, 2.0, 3.0], [4.0]], dtype=object))
    np.testing.assert_array_equal(ragged, [[1, 2, 3], [4, 4, 4]])  # padded with the last value


def test_summary_of_a_synthetic_sweep_is_complete():
    ep = synth_frame(seeds=3, teams=2, episodes=2, envs=("hsn",), archs=("id_mlp", "ca_mlp"))
    summary = stats.summarise(stats.seed_scores(ep))
    # ID archs skip new-robots; every other env x split x size x arch has every HSN metric.
    groups = summary.groupby(["split", "team_size", "arch"]).size()
    assert ("new-robots", 3, "id_mlp") not in groups.index
    assert set(groups) == {len(env_metrics("hsn"))}
    assert (summary["n_seeds"] == 3).all()
