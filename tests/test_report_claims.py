"""Each claim's verdict follows the data: holds on paper-like data, flips when the data flips."""

from __future__ import annotations

import numpy as np
import pytest

from capcli.report import claims, stats
from capcli.report._synth import paper_like, synth_frame

FAST = dict(teams=5, episodes=4, episode_sd=0.05, seed_sd=0.01)


def _verdicts(means=None, seeds=5, **kwargs) -> dict[str, claims.ClaimResult]:
    frame = synth_frame(seeds=seeds, means=means, **{**FAST, **kwargs})
    return {r.claim.key: r for r in claims.evaluate_claims(stats.seed_scores(frame))}


@pytest.fixture(scope="module")
def paper_results():
    return _verdicts()


def test_every_claim_holds_on_paper_like_data(paper_results):
    assert [r.claim.key for r in paper_results.values()] == [f"C{i}" for i in range(1, 8)]
    for key, r in paper_results.items():
        assert r.verdict == claims.HOLDS, (key, [(c.check.describe(), c.value, c.verdict) for c in r.checks])


def _set(means, env, split, arch, **values):
    means[env][split][arch].update(values)
    return means


FLIPS = {
    # C1: CA(MLP) needs far more steps than the ID archs on the training teams.
    "C1": lambda m: _set(m, "hmt", "train", "ca_mlp", steps=60.0),
    # C2: an ID arch earns the best return on new teams.
    "C2": lambda m: _set(m, "hmt", "new-teams", "id_mlp", **{"return": 4.0}),
    # C3: CA+CC(GNN) becomes the fastest on new robots.
    "C3": lambda m: _set(m, "hmt", "new-robots", "ca_cc_gnn", steps=30.0),
    # C4: ID(MLP) becomes the fastest on large teams, and meets the quota every time.
    "C4": lambda m: _set(m, "hmt", "large-teams", "id_mlp", steps=20.0, quota_met=1.0),
    # C5: CA(MLP) becomes the best on the training teams.
    "C5": lambda m: _set(m, "hsn", "train", "ca_mlp", **{"return": -3.0}),
    # C6: ID(GNN) beats every CA arch on new teams.
    "C6": lambda m: _set(m, "hsn", "new-teams", "id_gnn", **{"return": -3.0}),
    # C7: CA(MLP) beats the GNNs on new robots.
    "C7": lambda m: _set(m, "hsn", "new-robots", "ca_mlp", **{"return": -4.0}),
}


@pytest.mark.parametrize("key", sorted(FLIPS))
def test_verdict_flips_when_the_data_flips(key, paper_results):
    # 6 seeds: at one team size (C1, C5) the smallest p of 5 vs 5 seeds, 1/252, cannot survive
    # Holm's correction over C5's 14 checks (14/252 > 0.05); 1/924 can.
    flipped = _verdicts(FLIPS[key](paper_like()), seeds=6)
    assert paper_results[key].verdict == claims.HOLDS
    assert flipped[key].verdict == claims.FAILS, [(c.check.describe(), c.value, c.verdict) for c in flipped[key].checks]
    failing = [c for c in flipped[key].checks if c.verdict == claims.FAILS]
    assert failing and all(c.value is not None for c in failing)


def test_comparable_fails_when_returns_differ_by_far_more_than_the_margin():
    # 6 seeds: a "comparable" p(fails) is doubled for its two directions, and 12 x 2/252 (5 seeds) > 0.05
    means = _set(paper_like(), "hmt", "train", "ca_gnn", **{"return": 1.0})  # ID archs at 3.0
    r = _verdicts(means, seeds=6)["C1"]
    bad = [c for c in r.checks if c.verdict == claims.FAILS]
    assert r.verdict == claims.FAILS
    assert {c.check.kind for c in bad} == {"comparable"} and {c.check.a for c in bad} == {"ca_gnn"}


def test_too_few_seeds_is_inconclusive_and_says_so():
    results = _verdicts(seeds=2)
    for r in results.values():
        assert r.verdict == claims.INCONCLUSIVE
        assert any("too few seeds" in reason and "(need 3)" in reason for reason in r.reasons)


def test_missing_runs_are_inconclusive_and_named():
    results = _verdicts(archs=("id_mlp", "ca_mlp", "ca_gnn", "ca_cc_gnn"))  # no ID(GNN) runs
    for key in ("C1", "C2", "C4", "C5", "C6"):
        assert results[key].verdict == claims.INCONCLUSIVE
        assert any("runs missing" in reason and "ID(GNN)" in reason for reason in results[key].reasons)
    assert results["C3"].verdict == results["C7"].verdict == claims.HOLDS  # CA archs only


def test_no_effect_is_inconclusive():
    means = paper_like()
    means["hsn"]["new-robots"]["ca_gnn"]["return"] = means["hsn"]["new-robots"]["ca_cc_gnn"]["return"]
    r = _verdicts(means, seeds=5, **{**FAST, "seed_sd": 0.1}, envs=("hsn",))["C7"]
    first = r.checks[0]  # CA+CC(GNN) beats CA(GNN): the same distribution
    assert first.verdict == claims.INCONCLUSIVE and first.p_holds > 0.05 and first.p_fails_holm > 0.05
    assert r.verdict == claims.INCONCLUSIVE and any(reason.startswith("not decided at 0.05: CA+CC(GNN) beats CA(GNN)")
                                                    for reason in r.reasons)


def test_false_verdicts_under_no_effect_are_rare():
    """3 vs 3 seeds of one distribution: the percentile CI alone would decide ~19% of the time; the
    permutation test decides at most 5% per direction (10% both ways)."""
    rng = np.random.default_rng(1)
    lookup, reps = {}, 150
    claim = claims.Claim("X", "hsn", "train", (4,), "A beats B", ())
    check = claims.Check("better", "return", "ca_gnn", "ca_mlp")
    decided = 0
    for _ in range(reps):
        lookup[("hsn", "train", 4, "ca_gnn", "return")] = rng.normal(size=3)
        lookup[("hsn", "train", 4, "ca_mlp", "return")] = rng.normal(size=3)
        decided += claims.decide(claim, [claims.run_check(claim, check, lookup)]).verdict != claims.INCONCLUSIVE
    assert 0 < decided / reps <= 0.12  # 1/20 per direction: chance decides now and then, never often


def test_claims_markdown_lists_rules_statistics_and_verdicts(paper_results):
    text = claims.render_claims(list(paper_results.values()))
    assert "## Decision rules" in text and "P(A > B)" in text and "mean(A) - mean(B)" in text
    assert "Holm" in text and "intersection-union" in text
    for i in range(1, 8):
        assert f"## C{i}: holds" in text
    assert "95% CI" in text and "margin ±" in text
