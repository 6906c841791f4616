"""The claims engine keeps its error rates: known-answer tests of its parts, and a small
calibration with a fixed seed (``capcli report calibrate``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.report import calibrate as cal
from capcli.report import claims, stats


def test_holm_by_hand():
    # sorted 0.01, 0.02, 0.04 x (3, 2, 1) = 0.03, 0.04, 0.04 (running maximum)
    assert stats.holm([0.04, 0.01, 0.02]) == pytest.approx([0.04, 0.03, 0.04])
    assert stats.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])


def test_shifted_permutation_test_by_hand():
    """3 vs 3 seeds, one size: 20 relabellings. A - 1 lies wholly below B, so "d < 1" has the
    smallest p possible, 1/20, and "d > 1" has p = 1."""
    a, b = [np.array([1.0, 1.1, 1.2])], [np.array([0.5, 0.6, 0.7])]
    above, below = stats.shifted_pvalues(a, b, 1.0)
    assert below == pytest.approx(1 / 20) and above == pytest.approx(1.0)
    # shifted by 0.5 instead, A - 0.5 ties B exactly: the observed split is the median of the null
    above, below = stats.shifted_pvalues(a, b, 0.5)
    assert above > 0.5 and below > 0.5


def test_comparable_check_holds_fails_and_abstains():
    claim = claims.Claim("X", "hsn", "train", (3, 4, 5), "A comparable to B", ())
    check = claims.Check("comparable", "return", "ca_gnn", "id_gnn")
    rng = np.random.default_rng(0)

    def verdict(shift: float) -> str:
        lookup = {}
        for size in claim.sizes:
            lookup[("hsn", "train", size, "id_gnn", "return")] = -10 + rng.normal(0, 0.05, 3)
            lookup[("hsn", "train", size, "ca_gnn", "return")] = -10 + shift + rng.normal(0, 0.05, 3)
        return claims.decide(claim, [claims.run_check(claim, check, lookup)]).verdict

    # the margin is 10% of the pair's mean, |-10 + shift / 2|: 0.95 at shift = 1 / 1.05
    assert verdict(0.0) == claims.HOLDS       # well inside the margin
    assert verdict(3.0) == claims.FAILS       # far outside it
    assert verdict(1 / 1.05) == claims.INCONCLUSIVE  # on the margin: neither is shown


def test_one_failing_check_among_many_needs_holm():
    """14 checks, one of which fails at the smallest p 3 vs 3 seeds at one size allow (1/20):
    without a correction that would be "does not hold"; with Holm it is not decided."""
    claim = [c for c in claims.CLAIMS if c.key == "C5"][0]
    lookup = {}
    rng = np.random.default_rng(1)
    for arch in ("id_mlp", "id_gnn", "ca_mlp", "ca_gnn", "ca_cc_gnn"):
        lookup[("hsn", "train", 4, arch, "return")] = -50 + rng.normal(0, 1.0, 3)
    lookup[("hsn", "train", 4, "ca_mlp", "return")] = np.array([-10.0, -11.0, -12.0])  # CA(MLP) best
    result = claims.decide(claim, [claims.run_check(claim, c, lookup, with_ci=False) for c in claim.checks])
    worst = min(r.p_fails for r in result.checks)
    assert worst == pytest.approx(0.05)
    assert result.verdict == claims.INCONCLUSIVE
    assert all(r.p_fails_holm >= r.p_fails for r in result.checks)


@pytest.fixture(scope="module")
def small_calibration():
    return cal.calibrate([3], 60, ["null", "margin"], seed=5)


def test_null_and_margin_rates_stay_at_alpha(small_calibration):
    """The goal of issue 17 on a small, seeded run: no false verdict rate above 0.05 plus
    twice its Monte Carlo error, for any claim, under no effect or at the margin."""
    assert len(small_calibration) == 14
    for r in small_calibration:
        bound = 0.05 + 2 * r.mc_error
        assert r.false_holds <= bound and r.false_does_not_hold <= bound, r


def test_paper_effects_decide_the_multi_size_claims():
    """Under effects the size of the committed runs', 10 seeds decide C6 and C7 almost always."""
    results = cal.calibrate([10], 20, ["paper"], claim_keys=["C6", "C7"], seed=3)
    assert all(r.truth == "true" and r.holds >= 0.8 and r.false_does_not_hold == 0.0 for r in results)


def test_margin_means_put_each_pair_on_its_margin():
    spread = cal.Spread.read()
    c1 = [c for c in claims.CLAIMS if c.key == "C1"][0]
    means = cal._true_means(c1, spread, "margin")
    base = spread.base(("hmt", "train", 4, "steps"))
    margin = claims.COMPARABLE_MARGIN * abs(base)
    for ca in ("ca_mlp", "ca_gnn", "ca_cc_gnn"):  # "needs no more steps": CA one margin worse
        assert means[(4, ca, "steps")] == pytest.approx(base + margin)
    for ident in ("id_mlp", "id_gnn"):
        assert means[(4, ident, "steps")] == pytest.approx(base)


def test_calibrate_cli_json_and_errors():
    runner = CliRunner()
    res = runner.invoke(app, ["report", "calibrate", "--seeds", "3", "--trials", "4", "--effect", "null",
                              "--claims", "C3,C7", "--json"])
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.output.splitlines()]
    assert [r["claim"] for r in rows] == ["C3", "C7"]
    for r in rows:
        assert {"claim", "seeds", "effect", "false_holds", "false_does_not_hold", "decided"} <= set(r)
        assert r["seeds"] == 3 and r["effect"] == "null"
    bad = runner.invoke(app, ["report", "calibrate", "--effect", "huge"])
    assert bad.exit_code != 0 and "--effect must be one of null, margin, paper" in bad.output
    assert "Traceback" not in bad.output


def test_margin_means_of_c5_keep_its_comparable_group_on_the_margin():
    """C5 says four archs are comparable, two of them marginally better: at the margin those two
    lead the other two by exactly one margin, and CA(MLP) is far below all four."""
    spread = cal.Spread.read()
    c5 = [c for c in claims.CLAIMS if c.key == "C5"][0]
    means = cal._true_means(c5, spread, "margin")
    m = {arch: means[(4, arch, "return")] for arch in ("id_mlp", "id_gnn", "ca_mlp", "ca_gnn", "ca_cc_gnn")}
    assert m["ca_cc_gnn"] == pytest.approx(m["id_gnn"]) and m["id_mlp"] == pytest.approx(m["ca_gnn"])
    # "comparable" takes its margin from the pair's mean
    assert m["ca_cc_gnn"] - m["id_mlp"] == pytest.approx(0.1 * abs(m["ca_cc_gnn"] + m["id_mlp"]) / 2)
    assert min(m["id_mlp"], m["ca_gnn"]) - m["ca_mlp"] > 3 * spread.sd[("hsn", "train", 4, "return")]
