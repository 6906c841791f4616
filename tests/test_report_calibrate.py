"""The claims engine keeps its error rates: known-answer tests of its parts, and calibrations with a fixed
seed on run tables whose dependence is known (``capcli report calibrate``)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.report import _synth, claims, stats
from capcli.report import calibrate as cal


def _claim(key: str) -> claims.Claim:
    return next(c for c in claims.CLAIMS if c.key == key)


def test_holm_by_hand():
    # sorted 0.01, 0.02, 0.04 x (3, 2, 1) = 0.03, 0.04, 0.04 (running maximum)
    assert stats.holm([0.04, 0.01, 0.02]) == pytest.approx([0.04, 0.03, 0.04])
    assert stats.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])


def test_whole_runs_are_relabelled_across_sizes():
    """3 vs 3 runs that are ordered one way at each of 3 sizes: relabelling whole runs gives 1/C(6, 3) = 1/20,
    where relabelling each size on its own would give 1/20^3 = 1/8000."""
    a = np.array([[1.0, 2.0, 3.0], [1.1, 2.1, 3.1], [1.2, 2.2, 3.2]])  # runs x sizes
    b = a - 0.5
    assert stats.permutation_pvalues(a, b) == pytest.approx((1 / 20, 1.0))
    assert stats.permutation_pvalues(a, b, "mean") == pytest.approx((1 / 20, 1.0))
    assert stats.smallest_pvalue(3, 3) == pytest.approx(0.05) and stats.smallest_pvalue(5, 5) == pytest.approx(1 / 252)


def test_sampled_permutations_are_never_zero():
    """10 vs 10 runs: C(20, 10) = 184,756 relabellings, sampled 20,000 times; p = (b + 1) / (B + 1)."""
    a, b = np.arange(10.0) + 100, np.arange(10.0)
    p_above, p_below = stats.permutation_pvalues(a, b)
    assert p_above == pytest.approx(1 / 20_001) and p_below == pytest.approx(1.0)


def test_shifted_test_by_hand():
    """3 vs 3 runs, one size: 20 relabellings. A - 1 lies wholly below B, so the permutation test of "d < 1"
    has the smallest p possible, 1/20; Welch's t (t = -6.1 on Hsu's 2 df, p = 0.013) does not raise it, and
    "d > 1" has p = 1."""
    a, b = [np.array([1.0, 1.1, 1.2])], [np.array([0.5, 0.6, 0.7])]
    above, below = stats.shifted_pvalues(a, b, 1.0)
    assert below == pytest.approx(1 / 20) and above == pytest.approx(1.0)
    assert stats.welch_pvalues(np.array([0.0, 0.1, 0.2]), b[0])[1] == pytest.approx(0.0128, abs=2e-4)
    # shifted by 0.5 instead, A - 0.5 ties B exactly: the observed split is the median of the null
    above, below = stats.shifted_pvalues(a, b, 0.5)
    assert above >= 0.5 and below >= 0.5


def test_welch_guards_the_permutation_test_when_spreads_differ():
    """3 vs 3 runs all ordered one way: the permutation p is 1/20, but A's runs spread 100x wider than B's and
    barely clear them, which Welch's t does not call evidence (p = 0.11): the claims' test takes the larger."""
    a, b = np.array([0.011, 0.5, 1.0]), np.array([0.0, 0.005, 0.01])
    assert stats.permutation_pvalues(a, b)[0] == pytest.approx(0.05)
    p_welch = stats.welch_pvalues(a, b)[0]
    assert 0.1 < p_welch < 0.3
    assert stats.run_pvalues(a, b)[0] == pytest.approx(p_welch)


def test_runs_are_aligned_by_seed_across_sizes():
    """A run missing at one size drops out of a check that pools sizes; the others stay paired by seed."""
    import pandas as pd

    size3 = pd.Series([1.0, 2.0, 3.0, 4.0], index=[0, 1, 2, 3])
    size4 = pd.Series([30.0, 10.0, 20.0], index=[2, 0, 1])  # another order, seed 3 missing
    assert claims.run_matrix([size3, size4]).tolist() == [[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]]


def test_comparable_check_holds_fails_and_abstains():
    """The margin is fixed in the claim's spec (HSN return: 10 points), not a share of the data."""
    claim = claims.Claim("X", "hsn", "train", (3, 4, 5), "A comparable to B", ())
    check = claims.Check("comparable", "return", "ca_gnn", "id_gnn")
    assert claim.margin("return").value == 10.0
    rng = np.random.default_rng(0)

    def verdict(shift: float, seeds: int) -> str:
        lookup = {}
        for size in claim.sizes:
            lookup[("hsn", "train", size, "id_gnn", "return")] = -60 + rng.normal(0, 0.5, seeds)
            lookup[("hsn", "train", size, "ca_gnn", "return")] = -60 + shift + rng.normal(0, 0.5, seeds)
        return claims.decide(claim, [claims.run_check(claim, check, lookup)]).verdict

    assert verdict(0.0, 3) == claims.HOLDS          # well inside the margin: 1/20 on both sides
    # far outside it: p(fails) is doubled for its two directions, 2/20 > 0.05 at 3 seeds, 2/70 at 4
    assert verdict(30.0, 3) == claims.INCONCLUSIVE
    assert verdict(30.0, 4) == claims.FAILS
    assert verdict(10.0, 4) == claims.INCONCLUSIVE  # on the margin: neither is shown


def test_a_claim_of_many_checks_cannot_be_refuted_at_3_seeds_and_says_so():
    """C5 (14 checks), one of which fails at the smallest p 3 vs 3 runs allow (1/20): Holm's smallest possible
    p is 14 x 0.05, so the claim is inconclusive and claims.md says it cannot be refuted at these seeds."""
    claim = _claim("C5")
    lookup = {}
    rng = np.random.default_rng(1)
    for arch in ("id_mlp", "id_gnn", "ca_mlp", "ca_gnn", "ca_cc_gnn"):
        lookup[("hsn", "train", 4, arch, "return")] = -50 + rng.normal(0, 1.0, 3)
    lookup[("hsn", "train", 4, "ca_mlp", "return")] = np.array([-10.0, -11.0, -12.0])  # CA(MLP) best
    result = claims.decide(claim, [claims.run_check(claim, c, lookup, with_ci=False) for c in claim.checks])
    assert min(r.p_fails for r in result.checks) == pytest.approx(0.05)
    assert result.verdict == claims.INCONCLUSIVE
    assert result.limit.startswith("cannot be refuted at 3 vs 3 runs: with 14 checks")
    text = claims.render_claims([result])
    assert "inconclusive** (cannot be refuted at these seed counts)" in text
    assert "Margin on team return: ±10" in text and "Welch's t" in text


def _stratified_p(x: np.ndarray, y: np.ndarray) -> float:
    """The old test: seeds relabelled independently at each size (the mean over sizes of P(A > B)), exact."""
    n = x.shape[0]
    pooled = np.vstack([x, y])
    picks = list(itertools.combinations(range(2 * n), n))
    per_size = []
    for t in range(x.shape[1]):
        ranks = np.argsort(np.argsort(pooled[:, t])) + 1.0
        per_size.append(np.array([(ranks[list(p)].sum() - n * (n + 1) / 2) / n**2 for p in picks]))
    null = sum(np.meshgrid(*per_size, indexing="ij")).ravel() / x.shape[1]
    observed = np.mean([(x[:, t][:, None] > y[:, t][None, :]).mean() for t in range(x.shape[1])])
    return float(np.mean(null >= observed - 1e-9))


def test_whole_run_test_keeps_its_level_where_the_stratified_one_does_not():
    """Known answer: two equal archs, 3 runs each, 3 sizes correlated 0.9 within a run. At nominal 0.05 the
    whole-run test rejects at most 0.05 (its smallest p is exactly 0.05); the stratified one far more often."""
    rng = np.random.default_rng(3)
    trials, whole, stratified = 300, 0, 0
    cov = np.full((3, 3), 0.9) + 0.1 * np.eye(3)
    for _ in range(trials):
        x, y = rng.multivariate_normal(np.zeros(3), cov, 3), rng.multivariate_normal(np.zeros(3), cov, 3)
        whole += stats.permutation_pvalues(x, y)[0] <= 0.05
        stratified += _stratified_p(x, y) <= 0.05
    bound = 0.05 + 2 * np.sqrt(0.05 * 0.95 / trials)
    assert whole / trials <= bound
    assert stratified / trials > 0.09, stratified / trials


@pytest.fixture(scope="module")
def correlated_table() -> cal.RunTable:
    """The known-answer store of issue 22: equal archs, run scores correlated 0.9 across sizes."""
    return cal.RunTable(_synth.run_scores(5, 0.9))


@pytest.mark.parametrize("seeds", [3, 5])
def test_null_rates_stay_at_alpha_on_correlated_runs(correlated_table, seeds):
    """No claim's false-verdict rate under no effect is above 0.05 plus its Monte Carlo error (Wilson)."""
    results = cal.calibrate([seeds], 150, ["null"], correlated_table, seed=5)
    assert [r.claim for r in results] == [f"C{i}" for i in range(1, 8)]
    for r in results:
        assert r.within_level, r


def test_boundary_rates_stay_at_alpha_on_correlated_runs(correlated_table):
    """One check on its boundary, the others clearly true: the least favourable case of an IUT."""
    results = cal.calibrate([3, 5], 120, ["boundary"], correlated_table, claim_keys=["C1", "C3", "C7"], seed=6)
    for r in results:
        assert r.truth == "boundary" and r.boundary_check and r.within_level, r


def test_boundary_means_put_one_check_on_its_boundary(correlated_table):
    c1 = _claim("C1")
    check = claims.Check("no_worse", "steps", "ca_mlp", "id_mlp")
    means = cal.true_means(c1, correlated_table, "boundary", check)
    steps = {arch: means[(4, arch, "steps")] for arch in ("id_mlp", "id_gnn", "ca_mlp", "ca_gnn", "ca_cc_gnn")}
    assert steps["ca_mlp"] - steps["id_mlp"] == pytest.approx(5.0)  # exactly the margin worse
    spread = max(correlated_table.sd("hmt", a, ("train", 4, "steps")) for a in steps)
    for ca, ident in [("ca_mlp", "id_gnn"), ("ca_gnn", "id_mlp"), ("ca_cc_gnn", "id_gnn")]:
        assert steps[ident] - steps[ca] >= cal.LARGE_EFFECT * spread - 1e-9  # clearly fewer steps


def test_a_chain_check_goes_on_its_boundary_with_the_chain():
    """C2's "CA(MLP) beats ID(MLP) on steps" is implied by CA(MLP) > CA(GNN) > ID(MLP): it can only be on its
    boundary together with them, so the three are equal at that size."""
    table = cal.RunTable(_synth.run_scores(3, 0.9))
    c2 = _claim("C2")
    check = claims.Check("better", "steps", "ca_mlp", "id_mlp", (4,))
    means = cal.true_means(c2, table, "boundary", check)
    assert means is not None
    assert means[(4, "ca_mlp", "steps")] == pytest.approx(means[(4, "id_mlp", "steps")])


def test_paper_effects_decide_the_multi_size_claims():
    """Under effects the size of the converged runs', 10 seeds decide C6 and C7 almost always."""
    results = cal.calibrate([10], 20, ["paper"], claim_keys=["C6", "C7"], seed=3)
    assert all(r.truth == "true" and r.holds >= 0.8 and r.false_does_not_hold == 0.0 for r in results)


def test_wilson_interval_by_hand():
    low, high = cal.wilson(0.05, 500)  # centre (0.05 + 1.96^2 / 1000) / (1 + 1.96^2 / 500) = 0.0534, half-width 0.0193
    assert low == pytest.approx(0.0341, abs=2e-4) and high == pytest.approx(0.0728, abs=2e-4)


def test_calibrate_cli_json_and_errors(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["report", "calibrate", "--seeds", "3", "--trials", "4", "--effect", "null",
                              "--claims", "C3,C7", "--json"])
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.output.splitlines()]
    assert [r["claim"] for r in rows] == ["C3", "C7"]
    for r in rows:
        assert {"claim", "seeds", "effect", "false_holds", "false_holds_ci", "within_level", "decided"} <= set(r)
        assert r["seeds"] == 3 and r["effect"] == "null"
    bad = runner.invoke(app, ["report", "calibrate", "--effect", "margin"])
    assert bad.exit_code == 2 and "--effect must be one of null, boundary, paper" in bad.output
    assert "'margin' is now 'boundary'" in bad.output and "Traceback" not in bad.output
    summary = tmp_path / "summary.csv"  # a summary has no runs: the message names what it needs
    summary.write_text("env,split,team_size,arch,metric,mean,std\nhmt,train,4,ca_mlp,return,1,0.1\n")
    res = runner.invoke(app, ["report", "calibrate", "--summary", str(summary)])
    assert res.exit_code == 2 and "run_scores.csv has them" in res.output
    _synth.run_scores(3, 0.5).to_csv(tmp_path / "run_scores.csv", index=False)  # a report folder's own runs
    res = runner.invoke(app, ["report", "calibrate", "--summary", str(tmp_path), "--trials", "3", "--claims", "C7"])
    assert res.exit_code == 0 and "| C7 | 3 | null |" in res.output, res.output
