"""Two experiments' runs of the same archs, tested against each other run by run (issue 22, part 5).

    python scripts/compare_experiments.py BASE/run_scores.csv VARIANT/run_scores.csv \
        --env hmt --split large-teams --metric quota_met [--archs ca_gnn,ca_cc_gnn] [--json OUT]

``report --compare KEY`` compares settings inside one experiment. A variant trained into an experiment of its
own (``experiment.name=gnn_mean`` beside ``converged``) is compared here instead, from each experiment's
``run_scores.csv`` (what ``capcli report`` writes: one row per run, split, team size and metric). Per arch:
both experiments' seed means at each team size of the split, and the claims' whole-run test
(``stats.run_pvalues``: a run's scores at every size move together under relabelling, and Welch's guard), one-
sided in each direction, Holm-corrected over the archs compared. The smallest p that 5 vs 5 runs allow is
1/252.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from capcli.report import stats


def run_matrix(scores: pd.DataFrame, arch: str) -> tuple[np.ndarray, list[int], list[int]]:
    """(runs x sizes) of one arch's scores, its seeds and sizes; only runs scored at every size."""
    part = scores[scores["arch"] == arch].pivot_table(index="seed", columns="team_size", values="value")
    part = part.dropna()
    return part.to_numpy(float), [int(s) for s in part.index], [int(n) for n in part.columns]


def compare(base: pd.DataFrame, variant: pd.DataFrame, archs: list[str]) -> list[dict]:
    rows = []
    for arch in archs:
        x, x_seeds, x_sizes = run_matrix(variant, arch)
        y, y_seeds, y_sizes = run_matrix(base, arch)
        if not len(x) or not len(y):
            raise SystemExit(f"{arch}: no runs scored at every size in {'the variant' if not len(x) else 'the base'}")
        if x_sizes != y_sizes:
            raise SystemExit(f"{arch}: the variant was scored at sizes {x_sizes}, the base at {y_sizes}")
        above, below = stats.run_pvalues(x, y)
        rows.append({"arch": arch, "sizes": x_sizes, "base_seeds": y_seeds, "variant_seeds": x_seeds,
                     "base": y.mean(axis=0).round(4).tolist(), "variant": x.mean(axis=0).round(4).tolist(),
                     "p_variant_above": above, "p_variant_below": below,
                     "smallest_p": stats.smallest_pvalue(len(x), len(y))})
    for side in ("above", "below"):
        for row, adjusted in zip(rows, stats.holm([r[f"p_variant_{side}"] for r in rows])):
            row[f"holm_{side}"] = adjusted
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("base", type=Path, help="run_scores.csv of the base experiment")
    parser.add_argument("variant", type=Path, help="run_scores.csv of the variant's experiment")
    parser.add_argument("--env", required=True)
    parser.add_argument("--split", required=True)
    parser.add_argument("--metric", required=True)
    parser.add_argument("--archs", help="comma list (default: every arch both experiments have)")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)

    def load(path: Path) -> pd.DataFrame:
        if not path.is_file():
            raise SystemExit(f"{path}: no such file (capcli report writes run_scores.csv into its folder)")
        scores = pd.read_csv(path)
        return scores[(scores["env"] == args.env) & (scores["split"] == args.split) & (scores["metric"] == args.metric)]

    base, variant = load(args.base), load(args.variant)
    archs = args.archs.split(",") if args.archs else sorted(set(base["arch"]) & set(variant["arch"]))
    if not archs:
        raise SystemExit(f"no arch has {args.metric} on {args.env} {args.split} in both files")
    rows = compare(base, variant, archs)
    print(f"{args.metric}, {args.env} {args.split}: seed means per team size, base -> variant; "
          "whole-run one-sided p (Holm over archs)")
    for r in rows:
        sizes = ", ".join(f"{n}: {b:.4g} -> {v:.4g}" for n, b, v in zip(r["sizes"], r["base"], r["variant"]))
        print(f"  {r['arch']} ({len(r['base_seeds'])} vs {len(r['variant_seeds'])} runs) {sizes}; variant above "
              f"p = {r['holm_above']:.4f}, below p = {r['holm_below']:.4f} (smallest possible {r['smallest_p']:.4f})")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
