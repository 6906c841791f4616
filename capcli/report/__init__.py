"""``capcli report``: MCAP episodes -> pandas -> tables, statistics over seeds, figures, claims.

``build_report(store, experiment, out)`` re-runs on whatever the store holds: missing runs and
splits are listed and unreadable files named, never fatal. Parts: ``load`` (store -> frames),
``stats`` (seed scores, bootstrap CIs, comparisons), ``tables``, ``figures``, ``claims``,
``document`` (REPORT.md); ``spec`` holds the archs' order, labels and colours and the metrics.
"""

from __future__ import annotations

import time
from pathlib import Path

from capcli.store.atomic import atomic_write_text

__all__ = ["build_report"]


def build_report(store: Path, experiment: str | None = None, out: Path | None = None) -> Path:
    """Write the report of one experiment into ``out`` (default STORE/<experiment>/report); returns it."""
    from capcli.report import claims, document, figures, load, stats, tables

    start = time.perf_counter()
    store = Path(store)
    name = load.resolve_experiment(store, experiment)
    out = Path(out) if out is not None else store / name / "report"
    out.mkdir(parents=True, exist_ok=True)

    data = load.load_store(store, name)
    scores = stats.seed_scores(data.episodes)
    summary = tables.study_order(stats.summarise(scores, stats.episode_spread(data.episodes)))
    tables.write_tables(data.episodes, summary, out)
    figs = figures.write_figures(data.episodes, data.curves, out)
    results = claims.evaluate_claims(scores)
    claims_md = claims.render_claims(results)
    atomic_write_text(out / "claims.md", claims_md)
    report = document.render_report(data, summary, figs, results, claims_md, out, time.perf_counter() - start)
    atomic_write_text(out / "REPORT.md", report)
    return out
