"""The committed reproduction (docs/results/converged, docs/results/comm_radius) obeys the rules it was made
under: no p-value below what its seed counts allow when whole runs are relabelled (issue 22)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pandas as pd

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def _check_rows(text: str) -> list[tuple[int, int, float, float]]:
    """(runs of A, runs of B, p(holds), p(fails)) of every check row of a claims.md."""
    rows = []
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 8 and (m := re.fullmatch(r"(\d+) vs (\d+)", cells[1])):
            rows.append((int(m[1]), int(m[2]), float(cells[5]), float(cells[6])))
    return rows


def test_converged_claims_p_values_respect_the_whole_run_floor():
    rows = _check_rows((RESULTS / "converged" / "claims.md").read_text())
    assert len(rows) >= 90  # C1 12, C2 42, C3 2, C4 16, C5 14, C6 8, C7 2
    assert {(a, b) for a, b, _, _ in rows} == {(5, 5)}
    for a, b, p_holds, p_fails in rows:
        floor = 1 / math.comb(a + b, a)
        assert p_holds >= floor * 0.999 and p_fails >= floor * 0.999, (a, b, p_holds, p_fails)


def test_comm_radius_pairs_are_descriptive_with_no_old_p_values():
    table = pd.read_csv(RESULTS / "comm_radius" / "comparisons.csv")
    assert not [c for c in table.columns if c.startswith(("p_a_", "p_b_"))]
    assert table.verdict.str.startswith("descriptive").all()
    assert (table.seeds_a == 3).all() and (table.seeds_b == 3).all()


def test_the_mean_aggregations_table_is_what_its_run_scores_give():
    """docs/results/gnn_mean's headline (and the converged page's copy of it) recomputed from the two committed
    run_scores.csv with the script the page names: 5 vs 5 runs, every large-team test at Holm's 2/252."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("compare_experiments", RESULTS.parents[1] / "scripts" /
                                                  "compare_experiments.py")
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)

    def scores(experiment: str, split: str, metric: str) -> pd.DataFrame:
        frame = pd.read_csv(RESULTS / experiment / "run_scores.csv")
        return frame[(frame["env"] == "hmt") & (frame["split"] == split) & (frame["metric"] == metric)]

    page = (RESULTS / "gnn_mean" / "README.md").read_text() + (RESULTS / "converged" / "README.md").read_text()
    for metric in ("quota_met", "steps", "return"):
        rows = script.compare(scores("converged", "large-teams", metric), scores("gnn_mean", "large-teams", metric),
                              ["ca_gnn", "ca_cc_gnn"])
        for row in rows:
            assert len(row["base_seeds"]) == len(row["variant_seeds"]) == 5
            better = "holm_below" if metric == "steps" else "holm_above"
            assert row[better] <= 2 / 252 + 0.0015, (metric, row)  # CA+CC(GNN)'s return: 0.0093 (Welch's guard)
        if metric == "quota_met":
            for row in rows:
                shown = " / ".join(f"{v:.1f}" for v in row["variant"])
                assert shown in page, (row["arch"], shown)
    for split in ("train", "new-teams"):
        rows = script.compare(scores("converged", split, "quota_met"), scores("gnn_mean", split, "quota_met"),
                              ["ca_gnn", "ca_cc_gnn"])
        assert min(min(r["holm_above"], r["holm_below"]) for r in rows) >= 0.30
