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
    as_runs,
    holm,
    mean_difference,
    probability_of_improvement,
    run_pvalues,
    shifted_pvalues,
    smallest_pvalue,
)

__all__ = ["ALPHA", "CA_ARCHS", "CLAIMS", "DECISION_RULES", "FAILS", "HOLDS", "ID_ARCHS", "INCONCLUSIVE", "MIN_SEEDS",
           "PAPER_ARCHS", "PAPER_ENVS", "Check", "CheckResult", "Claim", "ClaimResult", "decide", "evaluate_claims",
           "labelled", "render_claims", "run_check", "seed_lookup"]

MIN_SEEDS = 3          # 3 vs 3 runs all ordered one way happens by chance with p = 1/20
ALPHA = 0.05

HOLDS, FAILS, INCONCLUSIVE = "holds", "does not hold", "inconclusive"

TESTS = {
    "better": "P(A > B) with whole runs relabelled, and Welch's t of the runs' means; both must reject",
    "comparable": "two one-sided tests, each of A shifted by the margin: whole-run permutation and Welch's t",
    "no_worse": "one-sided, A shifted by the margin: whole-run permutation and Welch's t",
}
"""The test each kind of check uses (claims.md's table shows it per check)."""

DECISION_RULES = f"""\
- **Unit of replication: the run (one seed of one arch).** A run's score is the mean of the metric over all
  its episodes at one team size. The same trained runs score every team size, so their scores are
  correlated across sizes: tests and bootstrap CIs move *whole runs*, with all the team sizes a check pools.
- **The test of every check** gives the larger of two one-sided p-values, so that it rejects only where both
  do: (1) a permutation test that relabels whole runs between A and B, one relabelling for every team size
  the check pools, with P(A > B) averaged over those sizes as its statistic (exact up to 5,000 relabellings,
  252 at 5 vs 5 runs, else 20,000 sampled ones with p = (b + 1) / (B + 1)); (2) Welch's t on the runs' means
  over those sizes, with Hsu's min(na, nb) - 1 degrees of freedom. The permutation test is exact when the two
  archs' runs are exchangeable, but with 3-5 runs it rejects too often when their spreads differ (the
  converged HMT runs differ up to 36x); Welch's t with Hsu's df keeps its level there (Welch-Satterthwaite's
  df did not: 5.7% at 3 runs), and the permutation test guards it where runs are far from normal. The
  smallest p is 1 / C(na + nb, na): 0.05 at 3 vs 3 runs, 1/252 = 0.004 at 5 vs 5, however many sizes.
  Bootstrap CIs (of whole runs) are shown for reading, not used to decide.
- **"A beats B"**: statistic P(A > B), the probability of improvement (rliable, Agarwal et al. 2021): the
  share of run pairs (one run of A, one of B, ties count one half) in which A's score is better, averaged
  over the check's team sizes ("better" means lower for steps). p(holds) = the test's p of "A beats B";
  p(fails) = that of "B beats A". A check "at size k" tests that size alone.
- **"A is comparable to B"** (equivalence, two one-sided tests): d = the mean over team sizes of mean(A) -
  mean(B); margin m fixed in the claim's spec, per env and metric, in the metric's units (listed under each
  claim with its reason). Each one-sided test shifts A by the boundary it tests (A - m or A + m).
  p(holds) = max(p of "d < +m", p of "d > -m"); p(fails) = 2 x min(p of "d > +m", p of "d < -m"), capped
  at 1: corrected for its two directions.
- **"A needs no more than B"** (non-inferiority): w = how much worse A is than B (mean(A) - mean(B) for
  steps, mean(B) - mean(A) for return), margin m as above. p(holds) = p of "w < m"; p(fails) = p of "w > m".
- **A check** holds if p(holds) <= {ALPHA}; does not hold if its Holm-corrected p(fails) <= {ALPHA} (below);
  otherwise it is inconclusive. It needs at least {MIN_SEEDS} runs of each arch scored at every one of its team
  sizes; with fewer, or runs missing, it is **inconclusive** and says which (its statistic is still shown
  when it can be computed).
- **A claim holds** if every one of its checks holds. That is an intersection-union test (Berger 1982): a
  claim whose statement is false in any one check holds with probability at most {ALPHA:.0%}, with no
  correction for the number of checks.
- **A claim does not hold** if at least one check's p(fails), Holm-corrected (1979) across the claim's tested
  checks, is <= {ALPHA}: sort the k p(fails) ascending, multiply the i-th by (k - i + 1), keep the running
  maximum. A claim whose every check is true then comes out "does not hold" with probability at most
  {ALPHA:.0%}, whatever the number of checks.
- **What a seed count can decide.** With k checks the smallest Holm-corrected p(fails) is k times the
  smallest p: at 3 vs 3 runs (0.05) no claim of two or more checks can be refuted, and at 5 vs 5 (1/252)
  none of more than 12 (6 of "comparable" checks, whose p(fails) is doubled). Such a claim says "cannot be
  refuted at these seed counts" instead of a bare "inconclusive".
- **Otherwise the claim is inconclusive.** claims.md lists, under each claim that is not decided or does
  not hold, the checks that made it so, with their p-values.
- What these rules are worth at 3, 5 and 10 seeds, measured from whole runs of the study: `capcli report
  calibrate` (docs/results/converged/calibration.md).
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
    runs: tuple[int, int] = (0, 0)  # runs of A and of B that the test used

    @property
    def note(self) -> str:
        if self.problems:
            return "; ".join(self.problems)
        return f"margin ±{self.margin:.3g}" if self.margin is not None else ""

    @property
    def smallest_p_fails(self) -> float:
        """The smallest p(fails) this check's test can give at its run counts."""
        return min(1.0, (2.0 if self.check.kind == "comparable" else 1.0) * smallest_pvalue(*self.runs))


@dataclass
class ClaimResult:
    claim: Claim
    verdict: str
    reasons: list[str] = field(default_factory=list)
    checks: list[CheckResult] = field(default_factory=list)
    limit: str = ""
    """What the seed counts cannot decide ("cannot be refuted at 3 vs 3 runs ..."); empty when nothing."""


SeedLookup = dict[tuple[str, str, int, str, str], "np.ndarray | pd.Series"]
"""(env, split, team_size, arch, metric) -> that group's run scores: a Series indexed by seed (``seed_lookup``),
or an array whose positions are the same runs at every size (simulations)."""


def seed_lookup(scores: pd.DataFrame) -> SeedLookup:
    """(env, split, team_size, arch, metric) -> that group's run scores, indexed by seed."""
    keys = ["env", "split", "team_size", "arch", "metric"]
    return {tuple(k): pd.Series(g["value"].to_numpy(float), index=g["seed"].to_numpy())
            for k, g in scores.groupby(keys, observed=True)}


def run_matrix(per_size: list) -> np.ndarray:
    """(runs, sizes): the runs scored at every size, rows aligned by seed (``SeedLookup``'s values)."""
    if all(isinstance(v, pd.Series) for v in per_size):
        common = per_size[0].index
        for v in per_size[1:]:
            common = common.intersection(v.index)
        common = common.sort_values()
        return np.column_stack([v.loc[common].to_numpy(float) for v in per_size]) if len(common) else \
            np.zeros((0, len(per_size)))
    return as_runs([np.asarray(v, float) for v in per_size])


def _data_problems(claim: Claim, check: Check, arch: str, lookup: SeedLookup, runs: int) -> list[str]:
    sizes = claim.sizes_of(check)
    counts = {size: len(lookup.get((claim.env, claim.split, size, arch, check.metric), ())) for size in sizes}
    absent = [str(size) for size, n in counts.items() if n == 0]
    problems = []
    if absent:
        problems.append(f"runs missing: no {claim.env} {claim.split} episodes of {arch_label(arch)} "
                        f"at team size {', '.join(absent)}")
    elif runs < MIN_SEEDS:
        listed = ", ".join(map(str, sizes))
        where = f"at size {listed}" if len(sizes) == 1 else f"scored at every one of sizes {listed}"
        problems.append(f"too few seeds: {arch_label(arch)} has {runs} {where} (need {MIN_SEEDS})")
    return problems


def _tests(check: Check, x: np.ndarray, y: np.ndarray, margin: float) -> tuple[float, float]:
    """(p_holds, p_fails) of one check on run matrices; see DECISION_RULES."""
    higher = METRIC_BY_COLUMN[check.metric].higher_is_better
    if check.kind == "better":
        sign = 1.0 if higher else -1.0
        return run_pvalues(sign * x, sign * y)
    if check.kind == "comparable":
        above_low, below_low = shifted_pvalues(x, y, -margin)
        above_high, below_high = shifted_pvalues(x, y, margin)
        return max(above_low, below_high), min(1.0, 2 * min(above_high, below_low))
    worse, better = (x, y) if not higher else (y, x)  # w = mean(worse) - mean(better) > 0: A worse
    above, below = shifted_pvalues(worse, better, margin)
    return below, above


def run_check(claim: Claim, check: Check, lookup: SeedLookup, with_ci: bool = True) -> CheckResult:
    """One check's statistic (and its bootstrap CI, unless ``with_ci`` is off) and raw p-values.

    The verdict set here is final for a check that cannot be tested (inconclusive); otherwise
    ``decide`` sets it once the claim's p-values are corrected together.
    """
    sizes = claim.sizes_of(check)
    found_x = [lookup.get((claim.env, claim.split, s, check.a, check.metric)) for s in sizes]
    found_y = [lookup.get((claim.env, claim.split, s, check.b, check.metric)) for s in sizes]
    present = all(v is not None for v in found_x + found_y)
    x = run_matrix(found_x) if present else np.zeros((0, len(sizes)))
    y = run_matrix(found_y) if present else np.zeros((0, len(sizes)))
    problems = (_data_problems(claim, check, check.a, lookup, len(x))
                + _data_problems(claim, check, check.b, lookup, len(y)))
    higher = METRIC_BY_COLUMN[check.metric].higher_is_better
    if check.kind == "better":
        statistic = "P(A > B)"
    else:
        statistic = "mean(B) - mean(A)" if check.kind == "no_worse" and higher else "mean(A) - mean(B)"
    runs = (len(x), len(y))
    if not present or min(runs) == 0:  # a size without scores: nothing to test
        return CheckResult(check, statistic, None, INCONCLUSIVE, problems, runs=runs)
    margin = None
    if check.kind != "better":
        fixed = claim.margin(check.metric)
        if fixed is None:
            problems.append(f"no margin is fixed for {claim.env} {check.metric} (report.paper_claims.MARGINS)")
        else:
            margin = fixed.value
    value = None
    if with_ci:
        if check.kind == "better":
            sign = 1.0 if higher else -1.0
            value = probability_of_improvement(sign * x, sign * y)
        elif statistic == "mean(B) - mean(A)":
            value = mean_difference(y, x)
        else:
            value = mean_difference(x, y)
    if problems:
        return CheckResult(check, statistic, value, INCONCLUSIVE, problems, margin, runs=runs)
    p_holds, p_fails = _tests(check, x, y, margin or 0.0)
    return CheckResult(check, statistic, value, INCONCLUSIVE, problems, margin, p_holds, p_fails, runs=runs)


def _p(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def _limit(checks: list[CheckResult]) -> str:
    """What the run counts cannot decide: refuting (Holm's smallest p over k checks) or showing (a check whose
    smallest p(holds) is above alpha)."""
    tested = [r for r in checks if r.p_holds is not None]
    if not tested:
        return ""
    runs = sorted({r.runs for r in tested})
    counts = " and ".join(f"{a} vs {b} runs" for a, b in runs)
    notes = []
    smallest = len(tested) * min(r.smallest_p_fails for r in tested)
    if smallest > ALPHA:
        notes.append(f"cannot be refuted at {counts}: with {len(tested)} checks the smallest Holm-corrected "
                     f"p(fails) possible is {smallest:.3g} > {ALPHA}")
    if max(smallest_pvalue(*r.runs) for r in tested) > ALPHA:
        notes.append(f"cannot be shown to hold at {counts}: the smallest p is above {ALPHA}")
    return "; ".join(notes)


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
    limit = _limit(checks) if verdict == INCONCLUSIVE else ""
    return ClaimResult(claim, verdict, list(dict.fromkeys(reasons)), checks, limit)


def evaluate_claims(scores: pd.DataFrame | SeedLookup, claims: tuple[Claim, ...] = CLAIMS,
                    with_ci: bool = True) -> list[ClaimResult]:
    """Every claim's verdict from seed scores (a ``seed_scores`` table, or its ``seed_lookup``)."""
    lookup = scores if isinstance(scores, dict) else seed_lookup(scores)
    return [decide(claim, [run_check(claim, c, lookup, with_ci) for c in claim.checks]) for claim in claims]


# --- claims.md ------------------------------------------------------------------------------


def _qualifier(result: ClaimResult, preliminary: dict[str, str | None] | None) -> str:
    label = (preliminary or {}).get(result.claim.env)
    refute = " (cannot be refuted at these seed counts)" if result.limit.startswith("cannot be refuted") else ""
    return refute + (f", {label}" if label else "")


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
        if c.reading:
            lines += [f"capcli's reading: {c.reading}", ""]
        for metric in dict.fromkeys(ch.metric for ch in c.checks if ch.kind != "better"):
            fixed = c.margin(metric)
            if fixed is not None:
                lines += [f"Margin on {METRIC_BY_COLUMN[metric].label}: ±{fixed.value:g} ({fixed.reason}).", ""]
        kinds = dict.fromkeys(ch.kind for ch in c.checks)
        lines += ["Tests: " + "; ".join(f"{k.replace('_', ' ')}: {TESTS[k]}" for k in kinds) + ".", ""]
        if r.limit:
            lines += [f"**What these seeds can decide:** {r.limit}.", ""]
        lines += [f"{ENV_TITLE.get(c.env, c.env)}, split `{c.split}` ({SPLIT_TITLE.get(c.split, c.split)}), "
                  f"team sizes {sizes}.", ""]
        if r.reasons:
            title = "Why it does not hold:" if r.verdict == FAILS else "Why inconclusive:"
            lines += [title, ""] + [f"- {reason}" for reason in r.reasons] + [""]
        lines += ["| check | runs | statistic | estimate | 95% CI | p(holds) | p(fails) | p(fails), Holm | verdict "
                  "| note |", "|---|---|---|---|---|---|---|---|---|---|"]
        for cr in r.checks:
            v = cr.value
            est = _fmt(v.estimate) if v else "n/a"
            ci = f"[{_fmt(v.low)}, {_fmt(v.high)}]" if v else "n/a"
            ps = " | ".join(_fmt(x) if x is not None else "-" for x in (cr.p_holds, cr.p_fails, cr.p_fails_holm))
            runs = f"{cr.runs[0]} vs {cr.runs[1]}"
            lines.append(f"| {cr.check.describe()} | {runs} | {cr.statistic} | {est} | {ci} | {ps} | {cr.verdict} "
                         f"| {cr.note} |")
        lines.append("")
    return "\n".join(lines)
