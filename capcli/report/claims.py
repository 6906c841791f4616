"""The paper's claims C1..C7, each checked on the runs that exist, with a verdict.

A claim is a set of pairwise checks between architectures. Every check is a hypothesis test
with a p-value, whatever its kind, and a claim's verdict keeps its error rate over its checks:
"holds" needs every check to hold at alpha (an intersection-union test, valid with no
correction), "does not hold" needs a check that fails after Holm's correction across the
claim's checks. The rules are written out in ``DECISION_RULES`` (copied into claims.md) so a
reader can redo them by hand; ``capcli report calibrate`` (``report.calibrate``) measures what
they are worth by simulation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

# The claims themselves are data (report.paper_claims); this module tests and decides them.
from capcli.report.paper_claims import CA_ARCHS, CLAIMS, ID_ARCHS, PAPER_ARCHS, PAPER_ENVS, Check, Claim
from capcli.report.spec import ENV_TITLE, METRIC_BY_COLUMN, SPLIT_TITLE, arch_label
from capcli.report.stats import (
    Comparison,
    holm,
    mean_difference,
    permutation_pvalues,
    probability_of_improvement,
    shifted_pvalues,
)

__all__ = ["ALPHA", "CA_ARCHS", "CLAIMS", "DECISION_RULES", "FAILS", "HOLDS", "ID_ARCHS", "INCONCLUSIVE", "MIN_SEEDS",
           "PAPER_ARCHS", "PAPER_ENVS", "Check", "CheckResult", "Claim", "ClaimResult", "decide", "evaluate_claims",
           "labelled", "render_claims", "run_check", "seed_lookup"]

MIN_SEEDS = 3          # 3 vs 3 seeds all ordered one way happens by chance with p = 1/20
ALPHA = 0.05
COMPARABLE_MARGIN = 0.10  # "comparable" / "no more than": within 10% of the reference's |mean|

HOLDS, FAILS, INCONCLUSIVE = "holds", "does not hold", "inconclusive"

DECISION_RULES = f"""\
- **Unit of replication: the seed.** A seed's score is the mean of the metric over all its
  episodes at one team size; every statistic below is computed from seed scores. Every test
  is a permutation test that relabels seeds between A and B *within* each team size
  (stratified), exactly while there are at most 200,000 relabellings, else by 20,000 random ones.
- **"A beats B"**: statistic P(A > B), the probability of improvement (rliable, Agarwal et al.
  2021): the share of seed pairs (one seed of A, one of B, ties count one half) in which A's
  score is better, averaged over the claim's team sizes ("better" means lower for steps). Its
  95% CI is a percentile bootstrap over seeds, shown for reading, not used to decide.
  p(holds) = the one-sided permutation p of "A beats B"; p(fails) = that of "B beats A".
- **"A is comparable to B"** (equivalence, two one-sided tests): statistic d = the mean over
  team sizes of mean(A) - mean(B). Margin m = {COMPARABLE_MARGIN:.0%} of |the pair's mean| (A's and
  B's seed scores together, averaged over the sizes; "comparable" is symmetric), fixed by the
  claim's wording before the data are seen. Each one-sided
  test shifts A by the boundary it tests (A - m or A + m) and permutes: under a location shift the
  two are then exchangeable. p(holds) = max(p of "d < +m", p of "d > -m"); p(fails) =
  min(p of "d > +m", p of "d < -m"). (The two failing directions exclude each other: at the
  boundary d = +m, the test of "d < -m" rejects far less often than alpha unless m is small
  against the seed spread; `capcli report calibrate --effect margin` measures the total.)
- **"A needs no more than B"** (non-inferiority): w = how much worse A is than B (mean(A) -
  mean(B) for steps, mean(B) - mean(A) for return); margin {COMPARABLE_MARGIN:.0%} of |mean(B)|, B being the
  reference. p(holds) = p of "w < m";
  p(fails) = p of "w > m", both by the shifted permutation test.
- **A check** holds if p(holds) <= {ALPHA}; does not hold if its Holm-corrected p(fails) <= {ALPHA}
  (below); otherwise it is inconclusive. It needs at least {MIN_SEEDS} seeds of each arch at each of its team
  sizes; with fewer, or runs missing, it is **inconclusive** and says which (its statistic is
  still shown when it can be computed).
- **A claim holds** if every one of its checks holds. That is an intersection-union test
  (Berger 1982): a claim whose statement is false in any one check holds with probability at
  most {ALPHA:.0%}, with no correction for the number of checks.
- **A claim does not hold** if at least one check's p(fails), Holm-corrected (1979) across the
  claim's tested checks, is <= {ALPHA}: sort the k p(fails) ascending, multiply the i-th by
  (k - i + 1), keep the running maximum. A claim whose every check is true then comes out
  "does not hold" with probability at most {ALPHA:.0%}, whatever the number of checks.
- **Otherwise the claim is inconclusive.** claims.md lists, under each claim that is not
  decided or does not hold, the checks that made it so, with their p-values.
- What these rules are worth at 3, 5 and 10 seeds, measured: `capcli report calibrate`
  (docs/results/converged/calibration.md).
"""



@dataclass
class CheckResult:
    check: Check
    statistic: str
    value: Comparison | None
    verdict: str
    problems: list[str] = field(default_factory=list)  # missing runs / too few seeds
    margin: float | None = None
    p_holds: float | None = None   # p of the test whose rejection makes the check hold
    p_fails: float | None = None   # p of the test whose rejection makes it fail, before correction
    p_fails_holm: float | None = None  # p_fails, Holm-corrected across the claim's tested checks

    @property
    def note(self) -> str:
        if self.problems:
            return "; ".join(self.problems)
        return f"margin ±{self.margin:.3g}" if self.margin is not None else ""


@dataclass
class ClaimResult:
    claim: Claim
    verdict: str
    reasons: list[str] = field(default_factory=list)
    checks: list[CheckResult] = field(default_factory=list)


SeedLookup = dict[tuple[str, str, int, str, str], np.ndarray]


def seed_lookup(scores: pd.DataFrame) -> SeedLookup:
    """(env, split, team_size, arch, metric) -> that group's seed scores."""
    keys = ["env", "split", "team_size", "arch", "metric"]
    return {tuple(k): g["value"].to_numpy(float) for k, g in scores.groupby(keys, observed=True)}


def _data_problems(claim: Claim, arch: str, metric: str, lookup: SeedLookup) -> list[str]:
    counts = {size: len(lookup.get((claim.env, claim.split, size, arch, metric), ())) for size in claim.sizes}
    absent = [str(size) for size, n in counts.items() if n == 0]
    few = [f"{n} at size {size}" for size, n in counts.items() if 0 < n < MIN_SEEDS]
    problems = []
    if absent:
        problems.append(f"runs missing: no {claim.env} {claim.split} episodes of {arch_label(arch)} "
                        f"at team size {', '.join(absent)}")
    if few:
        problems.append(f"too few seeds: {arch_label(arch)} has {', '.join(few)} (need {MIN_SEEDS})")
    return problems


def _tests(check: Check, xs: list[np.ndarray], ys: list[np.ndarray], margin: float) -> tuple[float, float]:
    """(p_holds, p_fails) of one check; see DECISION_RULES."""
    higher = METRIC_BY_COLUMN[check.metric].higher_is_better
    if check.kind == "better":
        sign = 1.0 if higher else -1.0
        return permutation_pvalues([sign * x for x in xs], [sign * y for y in ys])
    if check.kind == "comparable":
        above_low, below_low = shifted_pvalues(xs, ys, -margin)
        above_high, below_high = shifted_pvalues(xs, ys, margin)
        return max(above_low, below_high), min(above_high, below_low)
    worse, better = (xs, ys) if not higher else (ys, xs)  # w = mean(worse) - mean(better) > 0: A worse
    above, below = shifted_pvalues(worse, better, margin)
    return below, above


def run_check(claim: Claim, check: Check, lookup: SeedLookup, with_ci: bool = True) -> CheckResult:
    """One check's statistic (and its bootstrap CI, unless ``with_ci`` is off) and raw p-values.

    The verdict set here is final for a check that cannot be tested (inconclusive); otherwise
    ``decide`` sets it once the claim's p-values are corrected together.
    """
    problems = _data_problems(claim, check.a, check.metric, lookup) + _data_problems(
        claim, check.b, check.metric, lookup
    )
    found_x = [lookup.get((claim.env, claim.split, s, check.a, check.metric)) for s in claim.sizes]
    found_y = [lookup.get((claim.env, claim.split, s, check.b, check.metric)) for s in claim.sizes]
    higher = METRIC_BY_COLUMN[check.metric].higher_is_better
    if check.kind == "better":
        statistic = "P(A > B)"
    else:
        statistic = "mean(B) - mean(A)" if check.kind == "no_worse" and higher else "mean(A) - mean(B)"
    xs = [x for x in found_x if x is not None]
    ys = [y for y in found_y if y is not None]
    if len(xs) < len(found_x) or len(ys) < len(found_y):  # a size without scores: nothing to test
        return CheckResult(check, statistic, None, INCONCLUSIVE, problems)
    margin = None
    if check.kind == "no_worse":  # B is the reference
        margin = COMPARABLE_MARGIN * abs(float(np.mean([np.mean(y) for y in ys])))
    elif check.kind == "comparable":  # a symmetric relation: the pair's mean is the reference
        margin = COMPARABLE_MARGIN * abs(float(np.mean([np.mean(np.concatenate([x, y])) for x, y in zip(xs, ys)])))
    value = None
    if with_ci:
        if check.kind == "better":
            sign = 1.0 if higher else -1.0
            value = probability_of_improvement([sign * x for x in xs], [sign * y for y in ys])
        elif statistic == "mean(B) - mean(A)":
            value = mean_difference(ys, xs)
        else:
            value = mean_difference(xs, ys)
    if problems:
        return CheckResult(check, statistic, value, INCONCLUSIVE, problems, margin)
    p_holds, p_fails = _tests(check, xs, ys, margin or 0.0)
    return CheckResult(check, statistic, value, INCONCLUSIVE, problems, margin, p_holds, p_fails)


def _p(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def decide(claim: Claim, checks: list[CheckResult]) -> ClaimResult:
    """The claim's verdict from its checks' p-values: IUT for "holds", Holm for "does not hold"."""
    # _tests sets both p-values or neither
    tested = [(r, r.p_holds, r.p_fails) for r in checks if r.p_holds is not None and r.p_fails is not None]
    for (r, p_holds, _), adjusted in zip(tested, holm([p_fails for _, _, p_fails in tested])):
        r.p_fails_holm = adjusted
        r.verdict = HOLDS if p_holds <= ALPHA else FAILS if adjusted <= ALPHA else INCONCLUSIVE
    verdicts = {r.verdict for r in checks}
    verdict = HOLDS if verdicts == {HOLDS} else FAILS if FAILS in verdicts else INCONCLUSIVE
    reasons = []
    for r in checks:
        if r.verdict == FAILS:
            reasons.append(f"fails: {r.check.describe()} (p(fails) = {_p(r.p_fails)}, Holm-corrected "
                           f"over {len(tested)} checks: {_p(r.p_fails_holm)})")
        elif r.verdict == INCONCLUSIVE and verdict != FAILS:
            reasons += r.problems or [f"not decided at {ALPHA}: {r.check.describe()} (p(holds) = "
                                      f"{_p(r.p_holds)}, corrected p(fails) = {_p(r.p_fails_holm)})"]
    return ClaimResult(claim, verdict, list(dict.fromkeys(reasons)), checks)


def evaluate_claims(scores: pd.DataFrame | SeedLookup, claims: tuple[Claim, ...] = CLAIMS,
                    with_ci: bool = True) -> list[ClaimResult]:
    """Every claim's verdict from seed scores (a ``seed_scores`` table, or its ``seed_lookup``)."""
    lookup = scores if isinstance(scores, dict) else seed_lookup(scores)
    return [decide(claim, [run_check(claim, c, lookup, with_ci) for c in claim.checks]) for claim in claims]


# --- claims.md ------------------------------------------------------------------------------


def _qualifier(result: ClaimResult, preliminary: dict[str, str | None] | None) -> str:
    label = (preliminary or {}).get(result.claim.env)
    return f", {label}" if label else ""


def _fmt(x: float) -> str:
    return "n/a" if x is None or np.isnan(x) else f"{x:.3g}"


def labelled(result: ClaimResult, preliminary: dict[str, str | None] | None = None) -> str:
    """The verdict with its qualifier: 'holds, preliminary (5% of the paper's budget)'."""
    label = (preliminary or {}).get(result.claim.env)
    return f"{result.verdict}, {label}" if label else result.verdict


def render_claims(results: list[ClaimResult], preliminary: dict[str, str | None] | None = None,
                  setup_md: str | None = None) -> str:
    """claims.md. ``preliminary``: env -> the label of verdicts from runs below the paper's
    budget; ``setup_md``: the table of what produced the numbers (``report.setup.render_setups``)."""
    lines = ["# Claims of the paper, checked on this store", ""]
    tally = {v: sum(r.verdict == v for r in results) for v in (HOLDS, FAILS, INCONCLUSIVE)}
    lines += [f"**{tally[HOLDS]} hold, {tally[FAILS]} do not hold, {tally[INCONCLUSIVE]} inconclusive.**", ""]
    labels = {env: label for env, label in (preliminary or {}).items() if label}
    if labels:
        lines += ["Verdicts from runs trained below the paper's budget are **preliminary**: "
                  + "; ".join(f"{ENV_TITLE.get(env, env)}: {label}" for env, label in sorted(labels.items()))
                  + ". A longer run may change them.", ""]
    lines += ["| claim | verdict | statement |", "|---|---|---|"]
    lines += [f"| {r.claim.key} | **{r.verdict}**{_qualifier(r, preliminary)} | {r.claim.text} |" for r in results]
    if setup_md:
        lines += ["", "## What produced these numbers", "", setup_md]
    lines += ["", "## Decision rules", "", DECISION_RULES]
    for r in results:
        c = r.claim
        sizes = ", ".join(map(str, c.sizes))
        lines += [f"## {c.key}: {labelled(r, preliminary)}", "", f"> {c.text}", ""]
        if c.source:
            lines += [f"The paper: {c.source}", ""]
        lines += [f"{ENV_TITLE.get(c.env, c.env)}, split `{c.split}` ({SPLIT_TITLE.get(c.split, c.split)}), "
                  f"team sizes {sizes}.", ""]
        if r.reasons:
            title = "Why it does not hold:" if r.verdict == FAILS else "Why inconclusive:"
            lines += [title, ""] + [f"- {reason}" for reason in r.reasons] + [""]
        lines += ["| check | statistic | estimate | 95% CI | p(holds) | p(fails) | p(fails), Holm | verdict | note |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for cr in r.checks:
            v = cr.value
            est = _fmt(v.estimate) if v else "n/a"
            ci = f"[{_fmt(v.low)}, {_fmt(v.high)}]" if v else "n/a"
            ps = " | ".join(_fmt(x) if x is not None else "-" for x in (cr.p_holds, cr.p_fails, cr.p_fails_holm))
            lines.append(f"| {cr.check.describe()} | {cr.statistic} | {est} | {ci} | {ps} | {cr.verdict} | {cr.note} |")
        lines.append("")
    return "\n".join(lines)
