"""Build ``capcli/report/calibration_spread.csv`` (the seed spread ``capcli report calibrate`` simulates)
from reports' ``summary.csv`` files: ``python scripts/calibration_spread.py OUT ENV=SUMMARY.csv [...]``.

Each ENV takes its rows (return and steps, every split, size and arch: mean and std over seeds) from
its own summary, so the spread of each env can come from the longest runs that exist for it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

COLUMNS = ["env", "split", "team_size", "arch", "metric", "n_seeds", "mean", "std"]


def main(argv: list[str]) -> int:
    if len(argv) < 2 or any("=" not in a for a in argv[1:]):
        print(__doc__, file=sys.stderr)
        return 2
    out, parts, sources = Path(argv[0]), [], []
    for arg in argv[1:]:
        env, path = arg.split("=", 1)
        frame = pd.read_csv(path, comment="#")
        rows = frame[(frame["env"] == env) & frame["metric"].isin(["return", "steps"])][COLUMNS]
        if rows.empty:
            print(f"error: {path} has no {env} rows", file=sys.stderr)
            return 2
        parts.append(rows)
        budget = frame.loc[frame["env"] == env, "budget_steps"].iloc[0] if "budget_steps" in frame else "?"
        sources.append(f"# {env}: {path} ({int(rows['n_seeds'].max())} seeds, {budget} env steps per run)")
    with out.open("w") as f:
        f.write("# Seed spread for `capcli report calibrate`: mean and std over seeds per group. Sources:\n")
        f.write("\n".join(sources) + "\n")
        pd.concat(parts).to_csv(f, index=False, float_format="%.6g")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
