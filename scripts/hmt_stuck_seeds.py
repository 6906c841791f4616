"""What a stuck HMT seed looks like, for docs/hmt_reward.md: each seed's share of each quota left undelivered.

    python scripts/hmt_stuck_seeds.py STORE OUT.png LABEL=EXPERIMENT [LABEL=EXPERIMENT ...]

One column per experiment (e.g. ``"ent 0.01=hmt_stuck_ent0.01" "ent 0.03=hmt_stuck_ent0.03"``), two
rows (lumber, concrete): the training log's ``rollout/<material>_remaining_mean`` of every HMT run,
one line per seed. A seed whose line stays at 1.0 never delivers that material: the team has
learned to serve one depot and never found the other. The table printed beside it gives, per run,
the share left of each material over the last 10 updates and whether it met any quota.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pandas as pd

from capcli.report.spec import arch_label
from capcli.store.runs import STEP_KEY, episode_key, find_runs
from capcli.store.training_log import read_training_log

MATERIALS = ("lumber_remaining", "concrete_remaining")


def load(store: Path, experiments: dict[str, str]) -> pd.DataFrame:
    columns = {STEP_KEY: "step", episode_key("quota_met"): "quota_met", **{episode_key(m): m for m in MATERIALS}}
    frames = []
    for label, experiment in experiments.items():
        for run in find_runs(store, experiment=experiment):
            if run.env == "hmt" and run.progress_csv.exists():
                log, cut = read_training_log(run.progress_csv, usecols=lambda c: c in columns)
                if cut:
                    print(cut, file=sys.stderr)
                log = log.rename(columns=columns)
                frames.append(log.assign(label=label, arch=run.arch, seed=run.seed))
    if not frames:
        raise SystemExit(f"no HMT training logs in {store} for {sorted(experiments.values())}")
    return pd.concat(frames, ignore_index=True)


def draw(logs: pd.DataFrame, out: Path) -> None:
    labels = list(dict.fromkeys(logs["label"]))
    fig, axes = plt.subplots(len(MATERIALS), len(labels), figsize=(4.6 * len(labels), 5.6), squeeze=False,
                             sharey=True)
    for col, label in enumerate(labels):
        for (arch, seed), run in logs[logs["label"] == label].groupby(["arch", "seed"]):
            stuck = bool(run.tail(10)[list(MATERIALS)].mean().max() > 0.95)
            for row, material in enumerate(MATERIALS):
                ax = axes[row][col]
                ax.plot(run["step"], run[material].rolling(5, min_periods=1).mean(), lw=1.8 if stuck else 1.0,
                        ls="-" if stuck else "--", label=f"{arch_label(arch)} seed {seed}" + (" (stuck)" * stuck))
        for row, material in enumerate(MATERIALS):
            ax = axes[row][col]
            ax.set_title(f"{label}: {material.split('_')[0]}", fontsize=10)
            ax.set_xlabel("env steps", fontsize=9)
            ax.set_ylabel("share of the quota left at episode end", fontsize=8)
            ax.axhline(1.0, color="k", lw=0.5)
            ax.grid(alpha=0.3)
        axes[0][col].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def table(logs: pd.DataFrame) -> pd.DataFrame:
    last = logs.groupby(["label", "arch", "seed"], sort=False).tail(10)
    return last.groupby(["label", "arch", "seed"], sort=False)[["quota_met", *MATERIALS]].mean().round(3)


def main() -> None:
    if len(sys.argv) < 4 or any("=" not in arg for arg in sys.argv[3:]):
        raise SystemExit(__doc__)
    store, out = Path(sys.argv[1]), Path(sys.argv[2])
    logs = load(store, dict(arg.split("=", 1) for arg in sys.argv[3:]))
    draw(logs, out)
    print(table(logs).to_string())
    print(out)


if __name__ == "__main__":
    main()
