"""Runs caught in a failure mode that a mean over seeds hides, named so a verdict is read with them in mind.

HMT's known one: a team that learns to carry one material and never discovers the other depot
(docs/hmt_reward.md, "The stuck seeds"). Such a seed meets no quota on any split and
pulls its architecture's mean far down, whatever the architecture could do; the report names it
instead of letting it pass as an average.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from capcli.report.spec import ENV_TITLE, arch_label, arch_sort_key

MATERIALS: tuple[tuple[str, str], ...] = (("lumber", "lumber_remaining_by_step"),
                                          ("concrete", "concrete_remaining_by_step"))
UNDELIVERED = 0.99
"""A material counts as never delivered in an episode when this share of its quota is still left at the end."""
MOST = 0.95
"""A run is named when that holds in at least this share of its evaluation episodes."""


def _left_at_end(series: pd.Series) -> np.ndarray:
    return np.array([s[-1] if len(s) else np.nan for s in series], dtype=float)


def one_material_runs(episodes: pd.DataFrame) -> list[str]:
    """One line per HMT run (env, arch, seed) that left a material untouched in most of its evaluation episodes."""
    needed = {"env", "arch", "seed", *(column for _, column in MATERIALS)}
    if episodes.empty or not needed <= set(episodes.columns):
        return []
    hmt = episodes[episodes["env"] == "hmt"]
    if hmt.empty:
        return []
    untouched = pd.DataFrame({name: _left_at_end(hmt[column]) >= UNDELIVERED for name, column in MATERIALS},
                             index=hmt.index)
    share = untouched.groupby([hmt["arch"], hmt["seed"]], observed=True).mean()
    counts = hmt.groupby(["arch", "seed"], observed=True).size()
    lines = []
    for (arch, seed), row in sorted(share.iterrows(), key=lambda kv: (arch_sort_key(kv[0][0]), kv[0][1])):
        stuck = [name for name, _ in MATERIALS if row[name] >= MOST]
        if not stuck:
            continue
        what = "neither material" if len(stuck) == len(MATERIALS) else f"no {stuck[0]}"
        pct = 100 * min(row[name] for name in stuck)
        lines.append(f"{ENV_TITLE['hmt']} {arch_label(arch)} seed {seed} delivered {what} in {pct:.0f}% of its "
                     f"{counts[(arch, seed)]:,} evaluation episodes: it meets no quota, and it pulls "
                     f"{arch_label(arch)}'s mean down with it")
    return lines
