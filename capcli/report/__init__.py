"""``capcli report``: MCAP episodes -> pandas -> tables, statistics over seeds, figures, claims.

``build_report(store, experiment, out)`` re-runs on whatever the store holds: missing runs and
splits are listed and unreadable files named, never fatal. What it cannot vouch for is refused
(``vouch.refuse_unvouched``): runs without a readable config, runs not done and partial episode
files, the last two unless ``allow_unfinished`` / ``allow_partial`` let them in with a label.
Parts: ``load`` (store -> frames), ``vouch`` (what is refused or labelled), ``stats`` (seed scores,
bootstrap CIs, comparisons), ``tables``, ``figures``, ``claims``, ``document`` (REPORT.md); ``spec`` holds the
archs' order, labels and colours and the metrics.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

from capcli.store.atomic import atomic_write_text

__all__ = ["build_report"]


def build_report(store: Path, experiment: str | None = None, out: Path | None = None,
                 allow_unfinished: bool = False, allow_partial: bool = False, compare: Sequence[str] = (),
                 test_metrics: Sequence[str] = ()) -> Path:
    """Write the report of one experiment into ``out`` (default STORE/<experiment>/report); returns it.
    ``allow_unfinished``: pool runs that are not done; ``allow_partial``: pool repaired or short episode
    files; either way REPORT.md lists them at a glance. ``compare``: config keys whose settings are put side
    by side (``report.compare``) instead of the paper's claims; ``test_metrics``: the metrics it tests (all)."""
    from capcli.report import claims, document, figures, load, paper_claims, setup, stats, tables, vouch

    start = time.perf_counter()
    store = Path(store)
    name = load.resolve_experiment(store, experiment)
    out = Path(out) if out is not None else store / name / "report"
    out.mkdir(parents=True, exist_ok=True)  # a read-only store says so first; the CLI removes it on refusal

    data = load.load_store(store, name, variants=bool(compare))
    # refused before anything is written: unvouched runs and files, mixed setups and evaluation settings
    if compare:  # a key that cannot be compared is the first thing to say
        from capcli.report.compare import check_keys

        check_keys(data.setups, compare)
    vouch.refuse_unvouched(data, allow_unfinished, allow_partial, compare)
    if compare:
        from capcli.report.compare import write_report

        write_report(data, compare, out, time.perf_counter() - start, test_metrics)
        return out
    setups = setup.env_setups(data.setups, data.evals)
    scores = stats.seed_scores(data.episodes)
    summary = tables.study_order(stats.summarise(scores, stats.episode_spread(data.episodes)))
    tables.write_tables(data.episodes, summary, out, setups)
    # every run's score per group and metric: what the claims test, and what `report calibrate --summary` resamples
    atomic_write_text(out / "run_scores.csv", scores.to_csv(index=False))
    figs = figures.write_figures(data.episodes, data.curves, out)
    shown = paper_claims.claims_for(zip(data.setups.get("env", ()), data.setups.get("arch", ())))
    results = claims.evaluate_claims(scores, shown) if shown else []
    preliminary = {env: s.preliminary for env, s in setups.items()}
    setup_md = setup.render_setups(setups)
    if data.caveats:  # claims.md carries what REPORT.md says at a glance
        setup_md += "\n\n" + "\n".join(f"- {c}" for c in data.caveats)
    claims_md = claims.render_claims(results, preliminary, setup_md) if shown else paper_claims.NO_CLAIMS
    atomic_write_text(out / "claims.md", claims_md)
    report = document.render_report(data, summary, figs, results, claims_md, out, time.perf_counter() - start,
                                    setups)
    atomic_write_text(out / "REPORT.md", report)
    return out
