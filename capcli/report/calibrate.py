"""What the claims engine's verdicts are worth: simulate seed scores with a known truth, decide
every claim with the same code as the report, and count false and decided verdicts.

``capcli report calibrate`` prints it. Seed scores of each (env, split, team size, metric) are
drawn from a normal distribution whose spread is the one measured across seeds in a real study
(``SPREAD``: the pooled standard deviation over archs of a committed summary, or of the
``summary.csv`` a user passes). The means depend on ``effect``:

- ``null``: every arch from one distribution. A claim with a "beats" check is then false; a
  claim made only of "comparable" and "no more than" checks is true.
- ``margin``: each "comparable" or "no more than" pair differs by exactly its margin (the
  least favourable case for those checks: at the boundary, both verdicts are errors), and a
  claim's "beats" pairs differ by ``LARGE_EFFECT`` standard deviations so that only the
  boundary checks decide. A claim made only of "beats" checks has no boundary: it is simulated
  as under ``null``.
- ``paper``: the paper's statement is true. Each arch sits ``level x delta`` above the worst,
  where ``level`` is its rank in the claim's "beats" order (the longest chain of "beats" below
  it) and ``delta`` is the median standardised effect, |mean(A) - mean(B)| / sd, of the claim's
  "beats" checks in the runs of ``SPREAD`` where they go the paper's way (1 sd where none do).
  Comparable pairs share a level. The share of "holds" is the power.

A verdict is false when it disagrees with the truth: "holds" of a false or boundary claim,
"does not hold" of a true or boundary claim.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from capcli.report import claims as engine
from capcli.report.spec import METRIC_BY_COLUMN

EFFECTS = ("null", "margin", "paper")
LARGE_EFFECT = 6.0
"""Standardised effect of a "beats" pair in ``margin`` mode: large enough that it holds with 3 seeds."""
SIM_SEED = 17
DEFAULT_SUMMARY = Path(__file__).with_name("calibration_spread.csv")
"""Seed spread and arch means per group, from the committed reproduction's summary (see its header)."""


@dataclass
class Calibration:
    claim: str
    seeds: int
    effect: str
    trials: int
    truth: str
    """'true', 'false' or 'boundary' (the claim's statement under this effect)."""
    holds: float
    does_not_hold: float
    inconclusive: float
    false_holds: float
    false_does_not_hold: float
    decided: float
    mc_error: float
    """Monte Carlo standard error of a rate of 0.05 over these trials."""


class Spread:
    """Per (env, split, team size, metric): the pooled seed sd, and each arch's mean."""

    def __init__(self, summary: pd.DataFrame):
        needed = {"env", "split", "team_size", "arch", "metric", "mean", "std"}
        missing = needed - set(summary.columns)
        if missing:
            raise ValueError(f"a summary table needs the columns {sorted(needed)}; missing {sorted(missing)}")
        rows = summary.dropna(subset=["mean"])
        self.sd: dict[tuple, float] = {}
        self.means: dict[tuple, dict[str, float]] = {}
        for key, group in rows.groupby(["env", "split", "team_size", "metric"]):
            std = group["std"].dropna().to_numpy(float)
            pooled = float(np.sqrt(np.mean(std**2))) if len(std) else float("nan")
            scale = max(abs(float(group["mean"].mean())), 1e-6)
            self.sd[key] = pooled if np.isfinite(pooled) and pooled > 0 else 0.05 * scale
            self.means[key] = dict(zip(group["arch"], group["mean"].astype(float)))

    @classmethod
    def read(cls, path: Path | None = None) -> Spread:
        return cls(pd.read_csv(path or DEFAULT_SUMMARY, comment="#"))

    def base(self, key: tuple) -> float:
        return float(np.mean(list(self.means[key].values())))


def _comparable_archs(claim: engine.Claim, metric: str) -> set[str]:
    return {a for c in claim.checks if c.metric == metric and c.kind == "comparable" for a in (c.a, c.b)}


def _levels(claim: engine.Claim, metric: str) -> dict[str, int]:
    """Each arch's rank in the claim's "beats" order on ``metric`` (0 = beats nobody).

    "Beats" pairs inside a comparable group (C5's "marginally better") are left out: those
    archs must stay within the margin of each other, which ``_offsets`` takes care of.
    """
    inside = _comparable_archs(claim, metric)
    edges = [(c.a, c.b) for c in claim.checks if c.kind == "better" and c.metric == metric
             and not (c.a in inside and c.b in inside)]
    archs = {a for c in claim.checks for a in (c.a, c.b)}
    level = dict.fromkeys(archs, 0)
    for _ in archs:  # longest path in a DAG: relax |archs| times
        for a, b in edges:
            level[a] = max(level[a], level[b] + 1)
    return level


def _offsets(claim: engine.Claim, metric: str) -> dict[str, float]:
    """Offsets in margins, in the better direction: +1 puts an arch one margin above its partners.

    "No more than" pairs: A one margin worse than B (-1). "Comparable" pairs: a two-colouring of
    the pairs' graph with colour 1 one margin above colour 0; an arch that "beats" a partner of
    its comparable group gets colour 1 and that partner 0, then the rest is greedy (the colour
    most of its coloured partners lack). Every pair sits on the margin when the graph is
    bipartite, as in C1; in C5's four-way comparison 4 of 6 pairs do, and the two "marginally
    better" archs lead by exactly the margin.
    """
    checks = [c for c in claim.checks if c.metric == metric and c.kind != "better"]
    if any(c.kind == "no_worse" for c in checks):
        offsets: dict[str, float] = {}
        for c in checks:
            offsets[c.a] = -1.0
            offsets.setdefault(c.b, 0.0)
        return offsets
    inside = _comparable_archs(claim, metric)
    colour: dict[str, int] = {}
    for c in claim.checks:
        if c.kind == "better" and c.metric == metric and c.a in inside and c.b in inside:
            colour[c.a], colour[c.b] = 1, 0
    for arch in dict.fromkeys(a for c in checks for a in (c.a, c.b)):
        if arch in colour:
            continue
        partners = [colour[p] for c in checks for p in ((c.b,) if c.a == arch else (c.a,) if c.b == arch else ())
                    if p in colour]
        colour[arch] = int(sum(1 - p for p in partners) > sum(partners))
    return {arch: float(c) for arch, c in colour.items()}


def _delta(claim: engine.Claim, spread: Spread, metric: str) -> float:
    """The claim's median standardised "beats" effect in the spread's runs, where it goes the paper's way."""
    sign = 1.0 if METRIC_BY_COLUMN[metric].higher_is_better else -1.0
    effects = []
    for c in claim.checks:
        if c.kind != "better" or c.metric != metric:
            continue
        for size in claim.sizes:
            key = (claim.env, claim.split, size, metric)
            means = spread.means.get(key, {})
            if c.a in means and c.b in means:
                d = sign * (means[c.a] - means[c.b]) / spread.sd[key]
                if d > 0:
                    effects.append(d)
    return float(np.median(effects)) if effects else 1.0


def _truth(claim: engine.Claim, effect: str) -> str:
    kinds = {c.kind for c in claim.checks}
    if effect == "paper":
        return "true"
    if effect == "margin" and kinds != {"better"}:
        return "boundary"
    return "false" if "better" in kinds else "true"


def _true_means(claim: engine.Claim, spread: Spread, effect: str) -> dict[tuple, float]:
    """(size, arch, metric) -> the mean that seed scores are drawn around."""
    kinds = {c.kind for c in claim.checks}
    out: dict[tuple, float] = {}
    metrics = dict.fromkeys(c.metric for c in claim.checks)
    archs = dict.fromkeys(a for c in claim.checks for a in (c.a, c.b))
    for metric in metrics:
        sign = 1.0 if METRIC_BY_COLUMN[metric].higher_is_better else -1.0
        levels = _levels(claim, metric)
        # margin: boundary pairs on their margin; paper: "marginally better" archs half a margin ahead
        share = {"margin": 1.0, "paper": 0.5}.get(effect, 0.0) if kinds != {"better"} else 0.0
        offsets = _offsets(claim, metric) if share else {}
        if effect == "paper":  # the statement is true: comparable pairs equal but for "marginally better" leads
            leaders = {c.a for c in claim.checks if c.kind == "better" and c.metric == metric
                       and c.a in _comparable_archs(claim, metric) and c.b in _comparable_archs(claim, metric)}
            offsets = {a: float(a in leaders) for a in offsets}
        beats = {"paper": _delta(claim, spread, metric), "margin": LARGE_EFFECT if offsets else 0.0}.get(effect, 0.0)
        level_mean = {(size, arch): spread.base(key) + sign * levels[arch] * beats * spread.sd[key]
                      for size in claim.sizes for key in [(claim.env, claim.split, size, metric)] for arch in archs}

        # One absolute margin per metric, as the engine computes it from the true means: of the
        # reference B ("no more than"), or of the pair's mean ("comparable": the fixed point of
        # margin = COMPARABLE_MARGIN x |reference + sign x share x margin / 2|).
        margin = 0.0
        if offsets:
            refs = [a for a, o in offsets.items() if o == 0.0]
            reference = float(np.mean([level_mean[(s, a)] for s in claim.sizes for a in refs]))
            margin = engine.COMPARABLE_MARGIN * abs(reference)
            if not any(c.kind == "no_worse" and c.metric == metric for c in claim.checks):
                for _ in range(30):
                    margin = engine.COMPARABLE_MARGIN * abs(reference + sign * share * margin / 2)
        for size in claim.sizes:
            for arch in archs:
                out[(size, arch, metric)] = level_mean[(size, arch)] + sign * share * offsets.get(arch, 0.0) * margin
    return out


def calibrate_claim(claim: engine.Claim, spread: Spread, seeds: int, effect: str, trials: int,
                    rng: np.random.Generator) -> Calibration:
    means = _true_means(claim, spread, effect)
    verdicts = []
    for _ in range(trials):
        lookup = {(claim.env, claim.split, size, arch, metric):
                  rng.normal(mu, spread.sd[(claim.env, claim.split, size, metric)], seeds)
                  for (size, arch, metric), mu in means.items()}
        verdicts.append(engine.decide(claim, [engine.run_check(claim, c, lookup, with_ci=False)
                                              for c in claim.checks]).verdict)
    rate = {v: sum(x == v for x in verdicts) / trials for v in (engine.HOLDS, engine.FAILS, engine.INCONCLUSIVE)}
    truth = _truth(claim, effect)
    return Calibration(
        claim=claim.key, seeds=seeds, effect=effect, trials=trials, truth=truth,
        holds=rate[engine.HOLDS], does_not_hold=rate[engine.FAILS], inconclusive=rate[engine.INCONCLUSIVE],
        false_holds=rate[engine.HOLDS] if truth in ("false", "boundary") else 0.0,
        false_does_not_hold=rate[engine.FAILS] if truth in ("true", "boundary") else 0.0,
        decided=1.0 - rate[engine.INCONCLUSIVE],
        mc_error=float(np.sqrt(0.05 * 0.95 / trials)),
    )


def calibrate(seeds: list[int], trials: int, effects: list[str], spread: Spread | None = None,
              claim_keys: list[str] | None = None, seed: int = SIM_SEED) -> list[Calibration]:
    """One ``Calibration`` per claim x seed count x effect, reproducible for a given ``seed``."""
    spread = spread or Spread.read()
    chosen = [c for c in engine.CLAIMS if not claim_keys or c.key in claim_keys]
    out = []
    for effect in effects:
        for n in seeds:
            for i, claim in enumerate(chosen):
                rng = np.random.default_rng([seed, n, EFFECTS.index(effect), i])
                out.append(calibrate_claim(claim, spread, n, effect, trials, rng))
    return out


def as_records(results: list[Calibration]) -> list[dict]:
    return [asdict(r) for r in results]


def render(results: list[Calibration]) -> str:
    """A markdown table: one row per claim x seeds x effect."""
    lines = ["| claim | seeds | effect | truth | holds | does not hold | inconclusive | false holds "
             "| false does not hold | decided |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r.claim} | {r.seeds} | {r.effect} | {r.truth} | {r.holds:.3f} | {r.does_not_hold:.3f} "
                     f"| {r.inconclusive:.3f} | {r.false_holds:.3f} | {r.false_does_not_hold:.3f} | {r.decided:.3f} |")
    trials = {r.trials for r in results}
    if trials:
        t = max(trials)
        lines += ["", f"{t} trials per row; Monte Carlo standard error of a rate near 0.05: "
                  f"{np.sqrt(0.05 * 0.95 / t):.3f}."]
    return "\n".join(lines)
