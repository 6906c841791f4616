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
