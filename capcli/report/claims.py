"""The paper's claims C1..C7, each checked on the runs that exist, with a verdict.

A claim is a set of pairwise checks between architectures. Each check has a statistic with a
95% bootstrap CI over seeds and its own verdict; the claim holds when every check holds, does
not hold when any check does not hold, and is inconclusive otherwise. The rules are written
out in ``DECISION_RULES`` (copied into claims.md) so a reader can redo them by hand.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pandas as pd

from capcli.report.spec import CA_ARCHS, ENV_TITLE, ID_ARCHS, METRIC_BY_COLUMN, SPLIT_TITLE, arch_label
from capcli.report.stats import Comparison, iqm, iqm_difference, permutation_pvalue, probability_of_improvement

MIN_SEEDS = 3          # 3 vs 3 seeds all ordered one way happens by chance with p = 1/20
ALPHA = 0.05
COMPARABLE_MARGIN = 0.10  # "comparable" / "no more than": within 10% of the reference's |IQM|

HOLDS, FAILS, INCONCLUSIVE = "holds", "does not hold", "inconclusive"

DECISION_RULES = f"""\
- **Unit of replication: the seed.** A seed's score is the mean of the metric over all its
  episodes at one team size; every statistic below is computed from seed scores.
- **"A beats B"**: probability of improvement P(A > B) (rliable, Agarwal et al. 2021): the
  share of seed pairs (one seed of A, one of B, ties count one half) in which A's score is
  better, averaged over the claim's team sizes. For "lower is better" metrics (steps) better
  means lower. 95% CI: percentile bootstrap (2000 resamples, fixed seed) resampling the seeds
  of each arch and team size independently. p: one-sided permutation test of the same
  statistic, seeds relabelled within each team size (exact while cheap). **holds** if the CI
  lies above 0.5 and p(A beats B) <= {ALPHA}; **does not hold** if the CI lies below 0.5 and
  p(B beats A) <= {ALPHA}; **inconclusive** otherwise. (The test is there because with 3
  seeds a percentile CI alone excludes 0.5 about twice as often as it should when there is no
  difference; with the test a verdict under no difference has at most a {ALPHA:.0%} chance per
  direction. 3 vs 3 seeds all in one order gives the smallest p possible, 1/20.)
- **"A is comparable to B"**: difference of IQMs, IQM(A) - IQM(B), of the seed scores pooled
  over the claim's team sizes, with the same bootstrap CI. Margin m = {COMPARABLE_MARGIN:.0%}
  of |IQM(B)|. **holds** if the CI lies inside [-m, +m], **does not hold** if it lies wholly
  outside, **inconclusive** otherwise.
- **"A needs no more than B"** (non-inferiority): the same difference, signed so that positive
  means A is worse. **holds** if the CI's upper end is <= m, **does not hold** if its lower end
  is > m, **inconclusive** otherwise.
- **Data**: a check needs at least {MIN_SEEDS} seeds of each arch at each of its team sizes;
  with fewer, or runs missing, it is **inconclusive** and says which (its statistic is still
  shown when it can be computed).
- **A claim** holds if all its checks hold, does not hold if any check does not hold, and is
  inconclusive otherwise. (Requiring every check to hold keeps "holds" conservative without a
  multiple-comparison correction; "does not hold" is less conservative for claims of many checks.)
"""


class Check(NamedTuple):
    kind: str          # "better" | "comparable" | "no_worse"
    metric: str
    a: str
    b: str

    def describe(self) -> str:
        m = METRIC_BY_COLUMN[self.metric].label
        a, b = arch_label(self.a), arch_label(self.b)
        if self.kind == "better":
            word = "higher" if METRIC_BY_COLUMN[self.metric].higher_is_better else "lower"
            return f"{a} beats {b} on {m} ({word} is better)"
        if self.kind == "comparable":
            return f"{a} comparable to {b} on {m}"
        more = "less" if METRIC_BY_COLUMN[self.metric].higher_is_better else "more"
        return f"{a} needs no {more} {m} than {b}"


@dataclass(frozen=True)
class Claim:
    key: str
    env: str
    split: str
    sizes: tuple[int, ...]
    text: str
    checks: tuple[Check, ...]


def _pairs(kind: str, metric: str, winners, losers) -> list[Check]:
    return [Check(kind, metric, a, b) for a in winners for b in losers if a != b]


def _unique(checks: list[Check]) -> tuple[Check, ...]:
    return tuple(dict.fromkeys(checks))


GOOD_HSN = ("id_mlp", "id_gnn", "ca_gnn", "ca_cc_gnn")

CLAIMS: tuple[Claim, ...] = (
    Claim(
        "C1",
        "hmt",
        "train",
        (4,),
        "HMT, training teams: capability-aware archs need no more steps than ID archs, with comparable return.",
        _unique(_pairs("no_worse", "steps", CA_ARCHS, ID_ARCHS) + _pairs("comparable", "return", CA_ARCHS, ID_ARCHS)),
    ),
    Claim(
        "C2",
        "hmt",
        "new-teams",
        (3, 4, 5),
        "HMT, new teams (3, 4, 5): CA archs beat ID archs on return and steps; CA(MLP) takes the fewest steps.",
        _unique(
            _pairs("better", "return", CA_ARCHS, ID_ARCHS)
            + _pairs("better", "steps", CA_ARCHS, ID_ARCHS)
            + _pairs("better", "steps", ("ca_mlp",), ID_ARCHS + CA_ARCHS)
        ),
    ),
    Claim(
        "C3",
        "hmt",
        "new-robots",
        (3, 4, 5),
        "HMT, new robots: CA(MLP) and CA(GNN) need fewer steps than CA+CC(GNN).",
        _unique(_pairs("better", "steps", ("ca_mlp", "ca_gnn"), ("ca_cc_gnn",))),
    ),
    Claim(
        "C4",
        "hmt",
        "large-teams",
        (8, 10, 15),
        "HMT, large teams (8, 10, 15): CA archs beat ID archs on steps.",
        _unique(_pairs("better", "steps", CA_ARCHS, ID_ARCHS)),
    ),
    Claim(
        "C5",
        "hsn",
        "train",
        (4,),
        "HSN, training teams: every arch but CA(MLP) reaches comparable return; CA(MLP) is worse.",
        _unique(
            [Check("comparable", "return", a, b) for i, a in enumerate(GOOD_HSN) for b in GOOD_HSN[i + 1 :]]
            + _pairs("better", "return", GOOD_HSN, ("ca_mlp",))
        ),
    ),
    Claim(
        "C6",
        "hsn",
        "new-teams",
        (3, 4, 5),
        "HSN, new teams: CA+CC(GNN) has the best return; both ID archs are below all CA archs.",
        _unique(
            _pairs("better", "return", ("ca_cc_gnn",), ID_ARCHS + CA_ARCHS)
            + _pairs("better", "return", CA_ARCHS, ID_ARCHS)
        ),
    ),
    Claim(
        "C7",
        "hsn",
        "new-robots",
        (3, 4, 5),
        "HSN, new robots: CA+CC(GNN) > CA(GNN) > CA(MLP) in return.",
        (Check("better", "return", "ca_cc_gnn", "ca_gnn"), Check("better", "return", "ca_gnn", "ca_mlp")),
    ),
)


@dataclass
class CheckResult:
    check: Check
    statistic: str
    value: Comparison | None
    verdict: str
    problems: list[str] = field(default_factory=list)  # missing runs / too few seeds
    margin: float | None = None
    p_better: float | None = None  # one-sided permutation p of "A beats B" (and of "B beats A")
    p_worse: float | None = None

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


def _verdict(check: Check, c: Comparison, margin: float, p_better: float | None, p_worse: float | None) -> str:
    if np.isnan(c.low) or np.isnan(c.high):
        return INCONCLUSIVE
    if check.kind == "better":
        if c.low > 0.5 and p_better is not None and p_better <= ALPHA:
            return HOLDS
        if c.high < 0.5 and p_worse is not None and p_worse <= ALPHA:
            return FAILS
        return INCONCLUSIVE
    if check.kind == "comparable":
        if -margin <= c.low and c.high <= margin:
            return HOLDS
        return FAILS if (c.low > margin or c.high < -margin) else INCONCLUSIVE
    return HOLDS if c.high <= margin else FAILS if c.low > margin else INCONCLUSIVE  # no_worse


def run_check(claim: Claim, check: Check, lookup: SeedLookup) -> CheckResult:
    problems = _data_problems(claim, check.a, check.metric, lookup) + _data_problems(
        claim, check.b, check.metric, lookup
    )
    xs = [lookup.get((claim.env, claim.split, s, check.a, check.metric)) for s in claim.sizes]
    ys = [lookup.get((claim.env, claim.split, s, check.b, check.metric)) for s in claim.sizes]
    higher = METRIC_BY_COLUMN[check.metric].higher_is_better
    statistic = "P(A > B)" if check.kind == "better" else "IQM(A) - IQM(B)"
    if any(v is None for v in xs + ys):
        return CheckResult(check, statistic, None, INCONCLUSIVE, problems)
    p_better = p_worse = None
    if check.kind == "better":
        sign = 1.0 if higher else -1.0
        xs, ys = [sign * x for x in xs], [sign * y for y in ys]
        value = probability_of_improvement(xs, ys)
        if not problems:
            p_better, p_worse = permutation_pvalue(xs, ys), permutation_pvalue(ys, xs)
        margin = 0.0
    else:
        value = iqm_difference(xs, ys)
        margin = COMPARABLE_MARGIN * abs(float(iqm(np.concatenate(ys))))
        if check.kind == "no_worse" and higher:  # positive difference = A worse
            value = Comparison(-value.estimate, -value.high, -value.low)
            statistic = "IQM(B) - IQM(A)"
    verdict = INCONCLUSIVE if problems else _verdict(check, value, margin, p_better, p_worse)
    return CheckResult(check, statistic, value, verdict, problems, None if check.kind == "better" else margin,
                       p_better, p_worse)


def evaluate_claims(scores: pd.DataFrame, claims: tuple[Claim, ...] = CLAIMS) -> list[ClaimResult]:
    lookup = seed_lookup(scores)
    results = []
    for claim in claims:
        checks = [run_check(claim, c, lookup) for c in claim.checks]
        verdicts = {r.verdict for r in checks}
        verdict = HOLDS if verdicts == {HOLDS} else FAILS if FAILS in verdicts else INCONCLUSIVE
        reasons = []
        for r in checks:
            if r.verdict == INCONCLUSIVE:
                reasons += r.problems or [f"CI too wide to decide: {r.check.describe()}"]
        results.append(ClaimResult(claim, verdict, list(dict.fromkeys(reasons)), checks))
    return results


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
        lines += [f"## {c.key}: {labelled(r, preliminary)}", "", f"> {c.text}", "",
                  f"{ENV_TITLE.get(c.env, c.env)}, split `{c.split}` ({SPLIT_TITLE.get(c.split, c.split)}), "
                  f"team sizes {sizes}.", ""]
        if r.reasons:
            lines += ["Why inconclusive:", ""] + [f"- {reason}" for reason in r.reasons] + [""]
        lines += ["| check | statistic | estimate | 95% CI | p (A beats B / B beats A) | verdict | note |",
                  "|---|---|---|---|---|---|---|"]
        for cr in r.checks:
            v = cr.value
            est = _fmt(v.estimate) if v else "n/a"
            ci = f"[{_fmt(v.low)}, {_fmt(v.high)}]" if v else "n/a"
            p = f"{_fmt(cr.p_better)} / {_fmt(cr.p_worse)}" if cr.p_better is not None else "-"
            lines.append(f"| {cr.check.describe()} | {cr.statistic} | {est} | {ci} | {p} | {cr.verdict} | {cr.note} |")
        lines.append("")
    return "\n".join(lines)
