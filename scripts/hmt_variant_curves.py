"""HMT learning curves under each reward rule set, for docs/hmt_reward.md.

    python scripts/hmt_variant_curves.py STORE OUT.png [VARIANT=EXPERIMENT ...]

Each VARIANT=EXPERIMENT pair names the store experiment that trained that rule set
(default: paper=hmt_paper_10m reference=hmt_reference_10m per_unit=hmt_per_unit_10m); a label
may be any text, e.g. "per_unit, ent 0.03=hmt_per_unit_10m_ent0.03". Every architecture the
experiments share is drawn: one column per metric (return, % episodes meeting the quota,
steps to quota), one row per architecture, one line per rule set: the mean over seeds, with
a band showing the range over seeds. It also prints two markdown tables: each rule set's training
quota met and return over its last 10 logged updates, and, where the runs were evaluated on
new-teams, the greedy share of 4-robot episodes that met the quota; each as the mean over seeds
with the range over seeds.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from capcli.report.load import StoreData, _read_curves, load_store
from capcli.report.spec import arch_label
from capcli.store.runs import find_runs

DEFAULT = {"paper": "hmt_paper_10m", "reference": "hmt_reference_10m", "per_unit": "hmt_per_unit_10m"}
COLOURS = {"paper": "#d62728", "reference": "#7f7f7f", "per_unit": "#1f77b4", "per_unit, ent 0.03": "#2ca02c"}
PANELS = (("return", "team return (training)", 1.0), ("quota_met", "% episodes meeting the quota", 100.0),
          ("steps_to_quota", "steps to quota (100 = not met)", 1.0))


def load(store: Path, experiments: dict[str, str]) -> pd.DataFrame:
    frames = []
    for variant, experiment in experiments.items():
        runs = [r for r in find_runs(store, experiment=experiment) if r.env == "hmt"]
        data = StoreData(store, experiment, runs, pd.DataFrame(), pd.DataFrame())
        curves = _read_curves(runs, data)
        frames.append(curves.assign(variant=variant))
    return pd.concat(frames, ignore_index=True)


def draw(curves: pd.DataFrame, out: Path) -> None:
    archs = [a for a in ("ca_mlp", "ca_cc_gnn", "id_mlp", "ca_gnn", "id_gnn")
             if (curves["arch"] == a).any()]
    fig, axes = plt.subplots(len(archs), len(PANELS), figsize=(4.2 * len(PANELS), 3.0 * len(archs)), squeeze=False)
    for row, arch in zip(axes, archs):
        for ax, (column, label, scale) in zip(row, PANELS):
            for variant, runs in curves[curves["arch"] == arch].groupby("variant"):
                runs = runs.dropna(subset=[column])
                if runs.empty:
                    continue
                per_seed = [g.sort_values("step") for _, g in runs.groupby("seed")]
                hi = min(g["step"].iloc[-1] for g in per_seed)
                x = np.linspace(0, hi, 200)
                y = scale * np.stack([np.interp(x, g["step"], g[column]) for g in per_seed])
                ax.plot(x, y.mean(0), color=COLOURS.get(variant), lw=1.6,
                        label=f"{variant} ({len(per_seed)} seed{'s' * (len(per_seed) != 1)})")
                ax.fill_between(x, y.min(0), y.max(0), color=COLOURS.get(variant), alpha=0.15, lw=0)
            ax.set_title(f"HMT {arch_label(arch)}", fontsize=10)
            ax.set_xlabel("env steps", fontsize=9)
            ax.set_ylabel(label, fontsize=9)
            ax.grid(alpha=0.3)
        row[0].legend(fontsize=8, title="reward rules", title_fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def _cell(values: pd.Series, scale: float, digits: int) -> str:
    v = scale * values
    return f"{v.mean():.{digits}f} [{v.min():.{digits}f}, {v.max():.{digits}f}]"


def final_table(curves: pd.DataFrame) -> str:
    """Training quota met (%) and return over the last 10 updates: mean [min, max] over seeds."""
    rows = ["| rules | architecture | seeds | env steps | quota met (%) | return |", "|---|---|---|---|---|---|"]
    for (variant, arch), runs in curves.groupby(["variant", "arch"], sort=False):
        last = runs.sort_values("step").groupby("seed").tail(10).groupby("seed")
        per_seed, steps = last[["quota_met", "return"]].mean(), last["step"].max().min()
        rows.append(f"| {variant} | {arch_label(arch)} | {len(per_seed)} | {steps / 1e6:.1f}M | "
                    f"{_cell(per_seed['quota_met'], 100, 1)} | {_cell(per_seed['return'], 1, 2)} |")
    return "\n".join(rows)


def greedy_table(store: Path, experiments: dict[str, str]) -> str:
    """Greedy new-teams, 4 robots: % of episodes meeting the quota per seed, and mean over seeds."""
    rows = ["| rules | architecture | per seed (%) | mean (%) |", "|---|---|---|---|"]
    for variant, experiment in experiments.items():
        episodes = load_store(store, experiment).episodes
        if episodes.empty:
            continue
        four = episodes[(episodes["env"] == "hmt") & (episodes["split"] == "new-teams") & (episodes["team_size"] == 4)]
        for arch, runs in four.groupby("arch"):
            per_seed = 100 * runs.groupby("seed")["quota_met"].mean()
            rows.append(f"| {variant} | {arch_label(arch)} | {', '.join(f'{v:.1f}' for v in per_seed)} | "
                        f"{per_seed.mean():.1f} |")
    return "\n".join(rows)


def main() -> None:
    if len(sys.argv) < 3 or any("=" not in arg for arg in sys.argv[3:]):
        raise SystemExit(__doc__)
    store, out = Path(sys.argv[1]), Path(sys.argv[2])
    pairs = dict(arg.split("=", 1) for arg in sys.argv[3:]) or DEFAULT
    curves = load(store, pairs)
    draw(curves, out)
    print(final_table(curves), "", greedy_table(store, pairs), "", out, sep="\n")


if __name__ == "__main__":
    main()
