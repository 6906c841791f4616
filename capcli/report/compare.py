"""``capcli report --compare KEY[,KEY...]``: an experiment's runs side by side, grouped by named config keys.

The question a researcher asks most ("does this setting help?") needs what the paper's report refuses:
runs that differ in a setting. ``--compare`` names the keys that may differ; every other key must match
(``setup.check_setups`` still refuses what differs unnamed). Each setting of an architecture becomes one
group of the tables and figures (``CA(MLP) · algo.ent_coef=0.05``), and every pair of settings is compared
per env, split and metric with the claims' machinery: the probability of improvement over seeds (rliable,
bootstrap CI of whole runs) and the claims' whole-run test (``stats.run_pvalues``), with Holm's correction over
all of the report's comparisons so that "better" keeps its 5% error rate however many pairs there are.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from capcli.errors import UserError
from capcli.report import spec
from capcli.report.spec import ENV_TITLE, arch_label, env_metrics, split_order, split_title
from capcli.report.tables import markdown_table

ALPHA = 0.05
SEPARATOR = " · "
PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000",
           "#999999", "#882255")
"""Okabe-Ito, then two more: one colour per compared group, in the groups' order."""


@dataclass(frozen=True)
class Groups:
    """Which group each run belongs to, and what each group stands for."""

    keys: tuple[str, ...]
    of_run: dict[str, str]            # run name -> group label
    values: dict[str, dict[str, str]]  # group label -> {key: value}
    arch: dict[str, str]              # group label -> the architecture it is a setting of
    order: tuple[str, ...]            # groups in the order of tables and figures


def parse_keys(text: str) -> tuple[str, ...]:
    keys = tuple(k.strip() for k in text.split(",") if k.strip())
    if not keys:
        raise UserError("--compare needs at least one config key, e.g. --compare algo.ent_coef")
    return keys


def _value(setups: pd.DataFrame, key: str) -> pd.Series:
    """The key's value in each run, as text: a null (``env.comm_radius: null``, read as NaN) is ``null``."""
    return setups["arch"] if key in ("arch", "arch.name") else setups[key].map(_text)


def _text(value: object) -> str:
    if value is None or (isinstance(value, float) and value != value):
        return "null"
    return str(value)


def check_keys(setups: pd.DataFrame, keys: Sequence[str]) -> None:
    """UserError for a key no run's config has, or one that is the same in every run (nothing to compare),
    naming the keys that do differ. An architecture's own settings (a plugin's ``arch.emb``) count among its
    own runs: the other architectures do not have them."""
    from capcli.report.setup import own_arch_keys, setup_keys

    if setups.empty:
        return
    own = set(own_arch_keys(setups))
    known = set(setup_keys(setups)) | own | {"arch", "arch.name"}
    varying = sorted(k for k in known - {"arch.name"} if _settings(setups, k, own) > 1)
    for key in keys:
        if key not in known:
            raise UserError(
                f"--compare {key}: no run's config has that key (or it does not change what a run learns); "
                f"keys that differ between these runs: {', '.join(varying) or 'none'}")
        if _settings(setups, key, own) < 2:
            shown = _value(setups, key)[setups[key].notna()] if key in own else _value(setups, key)
            raise UserError(
                f"--compare {key}: every run has {key}={shown.iloc[0]}, so there is nothing to "
                f"compare; keys that differ between these runs: {', '.join(varying) or 'none'}")


def _settings(setups: pd.DataFrame, key: str, own: set[str]) -> int:
    """How many values ``key`` takes: over every run, or for an architecture's own key, the most among the runs
    of one architecture that has it."""
    if key not in own:
        return int(_value(setups, key).astype(str).nunique())
    having = setups[setups[key].notna()]
    return max((int(g[key].map(_text).nunique()) for _, g in having.groupby("arch")), default=0)


def resolve_groups(setups: pd.DataFrame, keys: Sequence[str]) -> Groups:
    """Each run's group from its config's values of ``keys`` (``check_keys`` first)."""
    from capcli.report.setup import own_arch_keys

    by_arch = "arch" in keys or "arch.name" in keys
    settings = [k for k in keys if k not in ("arch", "arch.name")]
    own = set(own_arch_keys(setups))
    of_run, values, arch = {}, {}, {}
    for _, row in setups.iterrows():  # an architecture's own key is no part of another architecture's group
        setting = {k: _text(row[k]) for k in settings if k not in own or _text(row[k]) != "null"}
        label = SEPARATOR.join([arch_label(row["arch"]), *(f"{k}={v}" for k, v in setting.items())])
        of_run[row["run"]] = label
        values[label] = {**({"arch": row["arch"]} if by_arch else {}), **setting}
        arch[label] = row["arch"]
    order = tuple(sorted(values, key=lambda g: (spec.arch_sort_key(arch[g]), _sort_values(values[g]))))
    return Groups(tuple(keys), of_run, values, arch, order)


def _sort_values(values: dict[str, str]) -> tuple:
    def key(v: str):
        try:
            return (0, float(v), "")
        except ValueError:
            return (1, 0.0, v)

    return tuple(key(v) for v in values.values())


def relabel(frame: pd.DataFrame, groups: Groups) -> pd.DataFrame:
    """``frame`` (episodes or curves, with a ``run`` column) with each row's ``arch`` replaced by its group,
    the architecture kept as ``base_arch`` and one column per compared key."""
    if frame.empty:
        return frame.assign(base_arch=pd.Series(dtype=str))
    label = frame["run"].map(groups.of_run)
    out = frame.assign(base_arch=frame["arch"], arch=label)
    for key in groups.keys:
        if key not in ("arch", "arch.name"):
            out[key] = label.map({g: v.get(key) for g, v in groups.values.items()})
    return out[label.notna()]


@contextmanager
def group_styles(groups: Groups) -> Iterator[None]:
    """Labels, colours and order for the groups while the figures are drawn (in this process)."""
    saved = dict(spec.ARCH_LABEL), dict(spec.ARCH_COLOUR), spec.EXTRA_ORDER
    spec.ARCH_LABEL.update({g: g for g in groups.order})
    spec.ARCH_COLOUR.update({g: PALETTE[i % len(PALETTE)] for i, g in enumerate(groups.order)})
    spec.EXTRA_ORDER = groups.order
    try:
        yield
    finally:
        spec.ARCH_LABEL.clear()
        spec.ARCH_LABEL.update(saved[0])
        spec.ARCH_COLOUR.clear()
        spec.ARCH_COLOUR.update(saved[1])
        spec.EXTRA_ORDER = saved[2]


def tested_metrics(scores: pd.DataFrame, names: Sequence[str]) -> tuple[str, ...]:
    """The metric columns ``--test-metrics`` names (all of the report's when none); ``UserError`` for one that
    no run's episodes have, naming those they have."""
    have = [m.column for m in spec.metrics() if m.column in set(scores["metric"])] if not scores.empty else []
    unknown = [n for n in names if n not in have]
    if unknown:
        raise UserError(f"--test-metrics {','.join(unknown)}: no such metric in these episodes; they have "
                        f"{', '.join(have) or 'none'}")
    return tuple(names) or tuple(have)


def _runs(part: pd.DataFrame, group: str, sizes: list) -> np.ndarray:
    """(runs, sizes) of one group's seed scores, aligned by seed: a run is the unit of every test."""
    from capcli.report.claims import run_matrix

    rows = part[part["arch"] == group]
    return run_matrix([rows.loc[rows["team_size"] == s].set_index("seed")["value"].astype(float) for s in sizes])


def comparisons(scores: pd.DataFrame, groups: Groups, metrics: Sequence[str] | None = None) -> pd.DataFrame:
    """Every pair of groups (of one architecture unless ``arch`` is compared) per env, split and metric:
    mean of each, P(A better than B) with its CI, the permutation p-values both ways and Holm's correction."""
    from capcli.report.stats import probability_of_improvement, run_pvalues

    by_arch = "arch" in groups.keys or "arch.name" in groups.keys
    rows = []
    for (env, split, metric), part in scores.groupby(["env", "split", "metric"], sort=True):
        higher = {m.column: m.higher_is_better for m in env_metrics(env)}.get(metric)
        if higher is None or (metrics is not None and metric not in metrics):
            continue
        present = [g for g in groups.order if g in set(part["arch"])]
        families = [present] if by_arch else [[g for g in present if groups.arch[g] == a]
                                              for a in dict.fromkeys(groups.arch[g] for g in present)]
        for a, b in (pair for family in families for pair in itertools.combinations(family, 2)):
            sizes = sorted(set(part.loc[part["arch"] == a, "team_size"])
                           & set(part.loc[part["arch"] == b, "team_size"]))
            x, y = (_runs(part, a, sizes), _runs(part, b, sizes)) if sizes else (np.zeros((0, 0)),) * 2
            if min(len(x), len(y)) < 2:
                continue  # one seed a side: no test
            sign = 1.0 if higher else -1.0
            prob = probability_of_improvement(sign * x, sign * y)
            p_a, p_b = run_pvalues(sign * x, sign * y)
            rows.append({"env": env, "split": split, "metric": metric, "a": a, "b": b,
                         "sizes": ",".join(map(str, sizes)), "seeds_a": len(x), "seeds_b": len(y),
                         "mean_a": float(x.mean()), "mean_b": float(y.mean()),
                         "p_improvement": prob.estimate, "p_improvement_low": prob.low,
                         "p_improvement_high": prob.high, "p_a_better": p_a, "p_b_better": p_b})
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    order = {m.column: i for i, m in enumerate(spec.METRICS)}
    table = table.assign(_m=table["metric"].map(order)).sort_values(["env", "split", "_m"], kind="stable")
    table = table.drop(columns="_m").reset_index(drop=True)
    from capcli.report.stats import holm

    # two one-sided tests per pair, both in the family: a "better" either way keeps its 5%
    both = holm(list(table["p_a_better"]) + list(table["p_b_better"]))
    table["p_a_better_holm"], table["p_b_better_holm"] = both[: len(table)], both[len(table):]
    from capcli.report.stats import smallest_pvalue

    # Holm's smallest adjusted p is the family's size times a pair's smallest p: above alpha, that pair can only
    # be described, never decided, and says so
    tests = 2 * len(table)
    floor = [tests * smallest_pvalue(na, nb) for na, nb in zip(table["seeds_a"], table["seeds_b"])]
    table["verdict"] = [f"{a} better" if pa <= ALPHA else f"{b} better" if pb <= ALPHA
                        else f"descriptive: {na} vs {nb} seeds cannot pass Holm over {tests} tests" if low > ALPHA
                        else "no difference shown"
                        for a, b, pa, pb, na, nb, low in zip(table["a"], table["b"], table["p_a_better_holm"],
                                                             table["p_b_better_holm"], table["seeds_a"],
                                                             table["seeds_b"], floor)]
    return table


def render_comparisons(table: pd.DataFrame) -> str:
    if table.empty:
        return "No pair of settings has two or more seeds on each side in a split: nothing could be tested."
    blocks = []
    for (env, split), part in table.groupby(["env", "split"], sort=False):
        rows = [[spec.METRIC_BY_COLUMN[r.metric].label, r.a, r.b, f"{r.mean_a:.3g} vs {r.mean_b:.3g}",
                 f"{r.p_improvement:.2f} [{r.p_improvement_low:.2f}, {r.p_improvement_high:.2f}]",
                 f"{r.p_a_better:.3g} / {r.p_b_better:.3g}", f"{r.p_a_better_holm:.3g} / {r.p_b_better_holm:.3g}",
                 f"{r.seeds_a} / {r.seeds_b}", r.verdict] for r in part.itertuples()]
        blocks.append(f"### {ENV_TITLE.get(env, env)}, {split_title(split)} (team sizes "
                      f"{part['sizes'].iloc[0]})\n\n" + markdown_table(
                          ["metric", "A", "B", "mean A vs B", "P(A better) [95% CI]", "p A better / B better",
                           "Holm", "seeds", "verdict"], rows))
    return "\n\n".join(blocks)


def _in_order(summary: pd.DataFrame, groups: Groups) -> pd.DataFrame:
    """env, split (the study's order), team size, group (``groups.order``), metric (the spec's order)."""
    splits = split_order(summary["split"].unique())
    ranks = {"split": {s: i for i, s in enumerate(splits)}, "arch": {g: i for i, g in enumerate(groups.order)},
             "metric": {m.column: i for i, m in enumerate(spec.METRICS)}}
    ranked = summary.assign(**{f"_{c}": summary[c].map(r) for c, r in ranks.items()})
    columns = ["env", "_split", "team_size", "_arch", "_metric"]
    return ranked.sort_values(columns, kind="stable").drop(columns=[c for c in columns if c.startswith("_")])\
        .reset_index(drop=True)


def render_groups(groups: Groups, status: dict[str, str]) -> str:
    rows = []
    for g in groups.order:
        runs = sorted(r for r, label in groups.of_run.items() if label == g)
        seeds = sorted(r.rsplit("seed_", 1)[1] for r in runs)
        odd = [f"{r} ({status.get(r, '?')})" for r in runs if status.get(r) != "done"]
        rows.append([g, *[groups.values[g].get(k, "") for k in groups.keys if k not in ("arch.name",)],
                     f"{len(runs)} ({', '.join(seeds)})", "; ".join(odd) or "all done"])
    headers = ["group", *[k for k in groups.keys if k != "arch.name"], "runs (seeds)", "not done"]
    return markdown_table(headers, rows)


def write_report(data, keys: Sequence[str], out: Path, seconds_so_far: float,
                 test_metrics: Sequence[str] = ()) -> None:
    """Tables, figures and REPORT.md of a comparison (``build_report(compare=...)``)."""
    import time

    from capcli.report import figures, stats, tables
    from capcli.report.diagnose import one_material_runs
    from capcli.report.document import command_line
    from capcli.report.radius import own_radius, radius_figures, radius_points
    from capcli.store.atomic import atomic_write_text

    start = time.perf_counter()
    check_keys(data.setups, keys)
    groups = resolve_groups(data.setups, keys)
    episodes, curves = relabel(data.episodes, groups), relabel(data.curves, groups)
    scores = stats.seed_scores(episodes)
    summary = stats.summarise(scores, stats.episode_spread(episodes))
    if not summary.empty:
        summary = summary.assign(base_arch=summary["arch"].map(groups.arch),
                                 **{k: summary["arch"].map({g: v.get(k) for g, v in groups.values.items()})
                                    for k in groups.keys if k not in ("arch", "arch.name")})
        summary = _in_order(summary, groups)
    with group_styles(groups):
        tables.write_tables(episodes, summary, out)
        figs = figures.write_figures(episodes, curves, out, workers=1)
        points = radius_points(scores, own_radius(data.setups, groups.of_run))
        if not points.empty:
            figs += radius_figures(points, groups.order, out)
    table = comparisons(scores, groups, tested_metrics(scores, test_metrics))
    tables.write_parquet(table, out / "comparisons.parquet")
    atomic_write_text(out / "comparisons.csv", table.to_csv(index=False))
    stuck = one_material_runs(episodes)
    from capcli.report.search import read_searches, render_search

    found, unreadable = read_searches(data.store, data.experiment)
    data.warnings.extend(unreadable)
    searched = [line for search in found for line in render_search(search, out)]

    def rel(p: Path) -> str:
        return str(p.relative_to(out)) if p.is_relative_to(out) else str(p)

    lines = [
        f"# Comparison: experiment `{data.experiment}`, by {', '.join(f'`{k}`' for k in keys)}", "",
        f"- store: `{data.store.resolve()}`",
        f"- command: `{command_line()}`",
        f"- written: {time.strftime('%Y-%m-%d %H:%M:%S %Z')} in {seconds_so_far + time.perf_counter() - start:.1f} s",
        f"- runs: {len(data.runs)}; episode files read: {len(data.files)}; episodes: {len(data.episodes):,}",
        *(f"- {caveat}" for caveat in data.caveats), "",
        "Everything but the compared keys is the same in every run (the report refuses otherwise). The paper's "
        "claims are not judged here: run `capcli report` without `--compare` on an experiment of one setup.", "",
        *([] if points.empty else [
            "A split named `<split>@comm_radius=R` holds the same teams and starts as `<split>`, evaluated at "
            "communication radius R (`capcli evaluate --comm-radius R`); the plain split is each run at the radius "
            "it was trained with (its `env.comm_radius`, `null` = all pairs).", ""]),
        "## The groups", "", render_groups(groups, data.status), "",
        *searched,
        "## Which setting is better", "",
        f"For every pair of settings, per env, split and metric: the mean over seeds of each (seed score = mean "
        f"over a seed's episodes, averaged over team sizes), the probability that a seed of A scores better than "
        f"a seed of B (1 = always, 0.5 = no difference; rliable's probability of improvement, 95% bootstrap CI of "
        f"whole runs), and the one-sided tests of A better and of B better, each the larger p of a permutation "
        f"test that relabels whole runs (every team size of a run together) and Welch's t on the runs' means. "
        f"A verdict says \"better\" only when Holm's correction over all {2 * len(table)} tests of this report "
        f"leaves p <= {ALPHA}; \"no difference shown\" is not evidence of no difference. The smallest p is "
        "1 / C(na + nb, na) however many team sizes are pooled (0.05 at 3 vs 3 seeds, 1/252 at 5 vs 5), so a "
        "pair whose Holm-corrected p cannot reach it is marked *descriptive*: train more seeds, or test fewer "
        "metrics (`--test-metrics`). Files: [comparisons.csv](comparisons.csv), "
        "[comparisons.parquet](comparisons.parquet).", "",
        *([f"Tested metrics (`--test-metrics`): {', '.join(test_metrics)}; the tables and figures show every "
           "metric.", ""] if test_metrics else []),
        render_comparisons(table), "",
    ]
    if stuck:
        lines += ["## Runs that never deliver a material", "",
                  "Shown per setting, and pooled in their group's numbers as they are.", ""]
        lines += [f"- {s}" for s in stuck] + [""]
    for heading, items in (("Warnings", data.warnings), ("Missing runs and splits", data.missing),
                           ("Notes", data.notes)):
        if items:
            lines += [f"## {heading}", ""] + [f"- {m}" for m in items] + [""]
    lines += ["## Figures", ""]
    for f in figs:
        lines += [f"### {f.title}", "", f"![{f.title}]({rel(f.path)})", "", f.caption, ""]
    lines += ["## Tables", "", "Files: [summary.csv](summary.csv) (one column per compared key), "
              "[summary.parquet](summary.parquet), [summary.md](summary.md), [episodes.parquet](episodes.parquet).",
              ""]
    with group_styles(groups):
        lines += [tables.summary_markdown(summary, heading_level=3), ""]
    atomic_write_text(out / "REPORT.md", "\n".join(lines) + "\n")
