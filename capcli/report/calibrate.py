"""What the claims engine's verdicts are worth: simulate whole runs with a known truth, decide every claim
with the same code as the report, and count false and decided verdicts.

``capcli report calibrate`` prints it. A simulated run is one *whole-run residual vector* (every split, team
size and metric of one run together) added to the true means of its arch. The residuals come from a study's
own runs (``RunTable``: a report's ``run_scores.csv``; by default the converged reproduction's, shipped as
``calibration_runs.csv``), per arch, so the correlation across sizes and the unequal spreads of the archs come
with them. ``draw``:

- ``gaussian`` (default): a normal vector with each arch's sample covariance of its residuals (a random
  combination of its centred residual vectors), continuous even from 3 runs;
- ``resample``: one of the arch's residual vectors, drawn with replacement and scaled by sqrt(n / (n - 1)).

The true means depend on ``effect``, per claim, team size and metric, in "better" units (``_solve``):

- ``null``: every arch at the mean of all archs. A claim with a "beats" check is then false; a claim made
  only of "comparable" and "no more than" checks is true.
- ``boundary``: one check exactly on its boundary (equal for "beats", a margin apart for the others), every
  other check clearly true (``LARGE_EFFECT`` spreads apart where it can be, half a margin inside where a
  "comparable" partner binds it). That is the least favourable case for an intersection-union test; each
  check of a claim takes its turn on the boundary and the claim's row is its worst check.
- ``paper``: the paper's orderings at the effect sizes of the runs (the median standardised effect of a
  claim's "beats" checks where they go the paper's way, 1 sd where none do); comparable pairs equal but for
  "marginally better" leads of half a margin. The share of "holds" is the power.

A verdict is false when it disagrees with the truth: "holds" of a false or boundary claim, "does not hold"
of a true or boundary claim. Each rate has its own Wilson interval.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from capcli.report import claims as engine
from capcli.report.spec import METRIC_BY_COLUMN

EFFECTS = ("null", "boundary", "paper")
DRAWS = ("gaussian", "resample")
LARGE_EFFECT = 6.0
"""Standardised effect of a "clearly true" pair in ``boundary`` mode: it holds with 3 seeds."""
SIM_SEED = 17
DEFAULT_RUNS = Path(__file__).with_name("calibration_runs.csv")
"""Run scores of the converged reproduction (docs/results/converged/run_scores.csv, copied at its report)."""
WILSON_Z = 1.96


def wilson(rate: float, trials: int, z: float = WILSON_Z) -> tuple[float, float]:
    """Wilson's interval of a rate observed over ``trials`` trials (95% at the default ``z``)."""
    if trials == 0:
        return 0.0, 1.0
    z2 = z**2
    centre = (rate + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * np.sqrt(rate * (1 - rate) / trials + z2 / (4 * trials**2)) / (1 + z2 / trials)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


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
    false_holds_ci: tuple[float, float]
    false_does_not_hold_ci: tuple[float, float]
    within_level: bool
    """Both false rates are consistent with at most 0.05: each Wilson interval reaches down to 0.05 or below."""
    boundary_check: str = ""
    """boundary: the check on its boundary in the row's worst case."""
    boundary_checks: int = 0
    """boundary: how many checks took their turn; the worst's intervals are simultaneous over them (Bonferroni),
    since the largest of k estimates is biased upwards by the selection."""


class RunTable:
    """Per (env, arch): each run's scores at every (split, team size, metric) of that env, and their mean."""

    def __init__(self, scores: pd.DataFrame):
        needed = {"env", "split", "team_size", "arch", "seed", "metric", "value"}
        missing = needed - set(scores.columns)
        if missing:
            raise ValueError(f"a run-scores table needs the columns {sorted(needed)}; missing {sorted(missing)}"
                             " (a report's run_scores.csv has them)")
        self.coords: dict[tuple[str, str], list[tuple]] = {}
        self.mean: dict[tuple[str, str], np.ndarray] = {}
        self.residuals: dict[tuple[str, str], np.ndarray] = {}
        frame = scores.dropna(subset=["value"])
        for (env, arch), part in frame.groupby(["env", "arch"], sort=True):
            wide = part.pivot_table(index="seed", columns=["split", "team_size", "metric"], values="value")
            wide = wide.dropna(axis=0, how="any")  # a run is a whole vector: one missing score drops the run
            if len(wide) < 2:
                continue
            values = wide.to_numpy(float)
            self.coords[(env, arch)] = [tuple(c) for c in wide.columns]
            self.mean[(env, arch)] = values.mean(axis=0)
            self.residuals[(env, arch)] = values - values.mean(axis=0)

    @classmethod
    def read(cls, path: Path | None = None) -> RunTable:
        return cls(pd.read_csv(path or DEFAULT_RUNS, comment="#"))

    def index(self, env: str, arch: str) -> dict[tuple, int]:
        return {c: i for i, c in enumerate(self.coords.get((env, arch), []))}

    def runs(self, env: str, arch: str) -> int:
        return len(self.residuals.get((env, arch), ()))

    def sd(self, env: str, arch: str, coord: tuple) -> float:
        i = self.index(env, arch).get(coord)
        return float(self.residuals[(env, arch)][:, i].std(ddof=1)) if i is not None else float("nan")

    def arch_mean(self, env: str, arch: str, coord: tuple) -> float:
        i = self.index(env, arch).get(coord)
        return float(self.mean[(env, arch)][i]) if i is not None else float("nan")

    def draw(self, env: str, arch: str, n: int, rng: np.random.Generator, how: str = "gaussian") -> np.ndarray:
        """(n, coords): n whole-run residual vectors of ``arch``."""
        r = self.residuals[(env, arch)]
        if how == "resample":
            return r[rng.integers(0, len(r), n)] * np.sqrt(len(r) / (len(r) - 1))
        return rng.standard_normal((n, len(r))) @ r / np.sqrt(len(r) - 1)


# --- true means -------------------------------------------------------------------------------------------


def _solve(constraints: list[tuple[str, str, float]], archs: list[str]) -> dict[str, float] | None:
    """The smallest values with v[a] - v[b] >= c for every (a, b, c) (longest paths, Bellman-Ford), centred;
    None when they contradict each other (a positive cycle)."""
    v = dict.fromkeys(archs, 0.0)
    for _ in range(len(archs) + 1):
        changed = False
        for a, b, c in constraints:
            if v[b] + c > v[a] + 1e-12:
                v[a], changed = v[b] + c, True
        if not changed:
            centre = float(np.mean(list(v.values())))
            return {a: x - centre for a, x in v.items()}
    return None


def _in_group(claim: engine.Claim, metric: str) -> set[str]:
    return {a for c in claim.checks if c.metric == metric and c.kind == "comparable" for a in (c.a, c.b)}


def _constraints(claim: engine.Claim, size: int, metric: str, effect: str, boundary: engine.Check | None,
                 side: float, large: float, delta: float, margin: float,
                 comparable_slack: float) -> list[tuple[str, str, float]]:
    """Difference constraints in "better" units at one team size and metric, for ``effect``; ``side`` (+1 or
    -1) is the edge of a "comparable" boundary check's margin that it sits on."""
    out: list[tuple[str, str, float]] = []
    group = _in_group(claim, metric)
    for c in claim.checks:
        if c.metric != metric or size not in claim.sizes_of(c):
            continue
        inside = c.a in group and c.b in group  # C5's "marginally better" inside a comparable group
        if c == boundary:
            offset = {"better": 0.0, "no_worse": -margin, "comparable": side * margin}[c.kind]
            out += [(c.a, c.b, offset), (c.b, c.a, -offset)]
        elif c.kind == "comparable":
            out += [(c.a, c.b, -comparable_slack), (c.b, c.a, -comparable_slack)]
        elif c.kind == "better":
            gap = min(margin / 2, large) if inside else large if effect == "boundary" else delta
            out.append((c.a, c.b, gap))
        elif effect == "boundary":  # no_worse, clearly true
            out.append((c.a, c.b, large))
        else:  # no_worse under the paper's statement: equal is true
            out.append((c.a, c.b, 0.0))
    return out


def _delta(claim: engine.Claim, table: RunTable, metric: str, size: int) -> float:
    """The claim's median standardised "beats" effect in the table's runs, where it goes the paper's way."""
    sign = 1.0 if METRIC_BY_COLUMN[metric].higher_is_better else -1.0
    coord = (claim.split, size, metric)
    effects = []
    for c in claim.checks:
        if c.kind == "better" and c.metric == metric:
            sd = np.sqrt((table.sd(claim.env, c.a, coord) ** 2 + table.sd(claim.env, c.b, coord) ** 2) / 2)
            d = sign * (table.arch_mean(claim.env, c.a, coord) - table.arch_mean(claim.env, c.b, coord)) / sd
            if np.isfinite(d) and d > 0:
                effects.append(d)
    return float(np.median(effects)) if effects else 1.0


RELAXATIONS = ((0.0, 1.0), (0.5, 1.0), (1.0, 1.0), (0.5, 0.0), (1.0, 0.0))
"""(comparable slack in margins, "clearly true" gap in LARGE_EFFECT spreads), tried in turn: comparable pairs
equal, else half a margin apart, else anywhere within it; other checks clearly true, else (a check that a chain
of others implies, C2's "CA(MLP) beats ID(MLP)" through CA(GNN)) the whole chain on its boundary with it."""


def true_means(claim: engine.Claim, table: RunTable, effect: str,
               boundary: engine.Check | None = None) -> dict[tuple[int, str, str], float] | None:
    """(size, arch, metric) -> the true mean of simulated run scores; None when ``boundary`` cannot be put on
    its boundary with the claim's other checks true."""
    archs = list(dict.fromkeys(a for c in claim.checks for a in (c.a, c.b)))
    out: dict[tuple[int, str, str], float] = {}
    for metric in dict.fromkeys(c.metric for c in claim.checks):
        sign = 1.0 if METRIC_BY_COLUMN[metric].higher_is_better else -1.0
        fixed = claim.margin(metric)
        margin = fixed.value if fixed is not None else 0.0
        for size in claim.sizes:
            coord = (claim.split, size, metric)
            base = float(np.nanmean([table.arch_mean(claim.env, a, coord) for a in archs]))
            spread = float(np.nanmax([table.sd(claim.env, a, coord) for a in archs]))
            values: dict[str, float] | None = dict.fromkeys(archs, 0.0)
            if effect != "null":
                delta = _delta(claim, table, metric, size) * spread
                tries = [(slack, gap, side) for slack, gap in RELAXATIONS for side in (1.0, -1.0)]
                for slack, gap, side in tries:
                    values = _solve(_constraints(claim, size, metric, effect, boundary, side,
                                                 gap * LARGE_EFFECT * spread, delta, margin, slack * margin), archs)
                    if values is not None:
                        break
            if values is None:
                return None
            for arch in archs:
                out[(size, arch, metric)] = base + sign * values[arch]
    return out


def _truth(claim: engine.Claim, effect: str) -> str:
    if effect == "paper":
        return "true"
    if effect == "boundary":
        return "boundary"
    return "false" if any(c.kind == "better" for c in claim.checks) else "true"


# --- simulation ---------------------------------------------------------------------------------------------


def _verdicts(claim: engine.Claim, table: RunTable, means: dict, seeds: int, trials: int,
              rng: np.random.Generator, draw: str) -> dict[str, float]:
    archs = list(dict.fromkeys(a for _, a, _ in means))
    counts = dict.fromkeys((engine.HOLDS, engine.FAILS, engine.INCONCLUSIVE), 0)
    where = {arch: table.index(claim.env, arch) for arch in archs}
    for _ in range(trials):
        lookup = {}
        for arch in archs:
            runs = table.draw(claim.env, arch, seeds, rng, draw)
            for (size, a, metric), mu in means.items():
                if a == arch:
                    lookup[(claim.env, claim.split, size, arch, metric)] = mu + runs[:, where[arch][(claim.split,
                                                                                                     size, metric)]]
        result = engine.decide(claim, [engine.run_check(claim, c, lookup, with_ci=False) for c in claim.checks])
        counts[result.verdict] += 1
    return {v: n / trials for v, n in counts.items()}


def _row(claim: engine.Claim, seeds: int, effect: str, trials: int, rate: dict[str, float],
         boundary: str = "", checks: int = 1) -> Calibration:
    from scipy.stats import norm

    truth = _truth(claim, effect)
    false_holds = rate[engine.HOLDS] if truth in ("false", "boundary") else 0.0
    false_fails = rate[engine.FAILS] if truth in ("true", "boundary") else 0.0
    z = float(norm.ppf(1 - (1 - 0.95) / 2 / checks))  # 95% for one row, simultaneous over ``checks`` rows
    ci_h, ci_f = wilson(false_holds, trials, z), wilson(false_fails, trials, z)
    return Calibration(
        claim=claim.key, seeds=seeds, effect=effect, trials=trials, truth=truth, holds=rate[engine.HOLDS],
        does_not_hold=rate[engine.FAILS], inconclusive=rate[engine.INCONCLUSIVE], false_holds=false_holds,
        false_does_not_hold=false_fails, decided=1.0 - rate[engine.INCONCLUSIVE], false_holds_ci=ci_h,
        false_does_not_hold_ci=ci_f, within_level=ci_h[0] <= engine.ALPHA and ci_f[0] <= engine.ALPHA,
        boundary_check=boundary, boundary_checks=checks if effect == "boundary" else 0,
    )


def missing_archs(claim: engine.Claim, table: RunTable) -> list[str]:
    """The claim's archs of which the table has fewer than 2 whole runs."""
    archs = dict.fromkeys(a for c in claim.checks for a in (c.a, c.b))
    return [a for a in archs if table.runs(claim.env, a) < 2]


def calibrate_claim(claim: engine.Claim, table: RunTable, seeds: int, effect: str, trials: int,
                    rng: np.random.Generator, draw: str = "gaussian") -> Calibration:
    if effect != "boundary":
        means = true_means(claim, table, effect)
        assert means is not None  # only a boundary can contradict the other checks
        return _row(claim, seeds, effect, trials, _verdicts(claim, table, means, seeds, trials, rng, draw))
    rates = []
    for check in claim.checks:  # each check takes its turn on the boundary; the claim's row is the worst
        means = true_means(claim, table, effect, check)
        if means is not None:
            rates.append((check, _verdicts(claim, table, means, seeds, trials, rng, draw)))
    worst, rate = max(rates, key=lambda cr: (max(cr[1][engine.HOLDS], cr[1][engine.FAILS]), cr[1][engine.HOLDS]))
    return _row(claim, seeds, effect, trials, rate, worst.describe(), len(rates))


def calibrate(seeds: list[int], trials: int, effects: list[str], table: RunTable | None = None,
              claim_keys: list[str] | None = None, seed: int = SIM_SEED, draw: str = "gaussian",
              claims: tuple[engine.Claim, ...] | None = None) -> list[Calibration]:
    """One ``Calibration`` per claim x seed count x effect, reproducible for a given ``seed``. Claims whose
    archs the table lacks are left out (``missing_archs``)."""
    table = table or RunTable.read()
    chosen = [c for c in (claims or engine.CLAIMS) if (not claim_keys or c.key in claim_keys)
              and not missing_archs(c, table)]
    out = []
    for effect in effects:
        for n in seeds:
            for i, claim in enumerate(chosen):
                rng = np.random.default_rng([seed, n, EFFECTS.index(effect), i])
                out.append(calibrate_claim(claim, table, n, effect, trials, rng, draw))
    return out


def as_records(results: list[Calibration]) -> list[dict]:
    return [asdict(r) for r in results]


def _ci(ci: tuple[float, float]) -> str:
    return f"[{ci[0]:.3f}, {ci[1]:.3f}]"


def render(results: list[Calibration]) -> str:
    """A markdown table: one row per claim x seeds x effect."""
    lines = ["| claim | seeds | effect | truth | holds | does not hold | inconclusive | false holds (95% CI) "
             "| false does not hold (95% CI) | decided | at level | boundary check (worst) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r.claim} | {r.seeds} | {r.effect} | {r.truth} | {r.holds:.3f} | {r.does_not_hold:.3f} "
                     f"| {r.inconclusive:.3f} | {r.false_holds:.3f} {_ci(r.false_holds_ci)} "
                     f"| {r.false_does_not_hold:.3f} {_ci(r.false_does_not_hold_ci)} | {r.decided:.3f} "
                     f"| {'yes' if r.within_level else '**no**'} | {r.boundary_check} |")
    trials = {r.trials for r in results}
    if trials:
        lines += ["", f"{max(trials)} trials per row (boundary: per check on its boundary, each check of the claim "
                  "in turn; the row is the worst check). Each false rate has its Wilson 95% interval, simultaneous "
                  "over a boundary row's checks (Bonferroni: the largest of k estimates is biased upwards); "
                  "'at level' = both intervals reach 0.05 or below."]
    return "\n".join(lines)


def run_command(seeds: list[int], trials: int, effect: str, claim_keys: str | None, summary: Path | None,
                draw: str) -> list[Calibration]:
    """``capcli report calibrate``: its options checked (``UserError`` naming the bad one), then ``calibrate``."""
    from capcli.errors import UserError

    if any(n < 2 for n in seeds):
        raise UserError(f"--seeds must be at least 2 per arch (a permutation test needs 2), got {seeds}")
    effects = [e.strip() for e in effect.split(",") if e.strip()]
    if not effects or any(e not in EFFECTS for e in effects):
        hint = " ('margin' is now 'boundary': one check on its boundary)" if "margin" in effects else ""
        raise UserError(f"--effect must be one of {', '.join(EFFECTS)} (or a comma list), got {effect!r}{hint}")
    if draw not in DRAWS:
        raise UserError(f"--draw must be one of {', '.join(DRAWS)}, got {draw!r}")
    keys = [k.strip().upper() for k in claim_keys.split(",")] if claim_keys else None
    known = [c.key for c in engine.CLAIMS]
    if keys and any(k not in known for k in keys):
        raise UserError(f"--claims must name claims among {', '.join(known)}, got {claim_keys!r}")
    path = summary / "run_scores.csv" if summary is not None and summary.is_dir() else summary
    if path is not None and not path.is_file():
        raise UserError(f"--summary {summary} is not a file; pass a report's run_scores.csv or its report folder")
    try:
        table = RunTable.read(path)
    except (ValueError, OSError, pd.errors.ParserError) as err:
        raise UserError(f"--summary {summary}: {err}") from None
    lacking = {c.key: missing_archs(c, table) for c in engine.CLAIMS if not keys or c.key in keys}
    if all(lacking.values()):
        short = "; ".join(f"{k}: {', '.join(v)}" for k, v in lacking.items())
        raise UserError(f"--summary {summary}: no claim's archs have 2 or more whole runs there ({short})")
    return calibrate(seeds, trials, effects, table, keys, draw=draw)
