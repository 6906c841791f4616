"""Where training curves flatten: each run's mean training return over windows of env steps.

``python scripts/flatten.py STORE EXPERIMENT ENV [--window 500000]`` prints, per arch, the
mean over seeds of the mean episode return in each window, and the change from the window
before as a share of the last window's |return|. A curve is called flat from the first window
after which no later window changes by more than 2%.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from capcli.store.training_log import read_training_log

FLAT = 0.02


def windows(progress: Path, width: int) -> pd.Series:
    frame, cut = read_training_log(progress, usecols=["time/total_timesteps", "rollout/ep_return_mean"],
                                   on_bad_lines="skip")
    if cut:
        print(cut, file=sys.stderr)
    frame = frame.dropna()
    steps = frame["time/total_timesteps"]
    last = max(int(steps.max()) // width * width, width)  # the few steps past the budget join the last window
    bucket = (((steps - 1) // width + 1) * width).clip(upper=last)
    return frame.groupby(bucket)["rollout/ep_return_mean"].mean()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path)
    parser.add_argument("experiment")
    parser.add_argument("env")
    parser.add_argument("--window", type=int, default=500_000)
    args = parser.parse_args(argv)
    root = args.store / args.experiment / args.env
    if not root.is_dir():
        print(f"error: no runs at {root}", file=sys.stderr)
        return 2
    for arch_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        curves = [windows(p, args.window) for p in sorted(arch_dir.glob("seed_*/train/progress.csv"))]
        if not curves:
            continue
        mean = pd.concat(curves, axis=1).mean(axis=1)
        change = mean.diff().abs() / max(abs(float(mean.iloc[-1])), 1e-9)
        later = change[::-1].cummax()[::-1]  # largest change from each window on
        flat_from = next((int(step) for step, c in later.items() if c <= FLAT), None)
        cells = " ".join(f"{v:8.2f}" for v in mean)
        print(f"{arch_dir.name:10s} seeds={len(curves)} {cells}  flat from: "
              f"{'not yet' if flat_from is None else f'{flat_from / 1e6:.1f}M'}")
    print("windows end at (M):", " ".join(f"{s / 1e6:8.1f}" for s in mean.index))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
