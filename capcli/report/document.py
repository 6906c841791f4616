"""REPORT.md: the tables, figures and claims as one document to read top to bottom."""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import pandas as pd

from capcli import __version__
from capcli.report.claims import FAILS, HOLDS, INCONCLUSIVE, ClaimResult
from capcli.report.diagnose import one_material_runs
from capcli.report.figures import Figure
from capcli.report.load import StoreData
from capcli.report.spec import SPLIT_TITLE, arch_label, arch_sort_key, env_title
from capcli.report.tables import markdown_table, study_order, summary_markdown


def command_line() -> str:
    """The capcli command that is writing the report, as a user would type it."""
    argv = sys.argv[:]
    if argv and Path(argv[0]).name in ("capcli", "__main__.py"):
        argv[0] = "capcli"
    return " ".join(shlex.quote(a) for a in argv) if argv and argv[0] == "capcli" else "capcli report"


def _inventory(data: StoreData) -> str:
    """Episodes per env x split x arch: what the report is built on."""
    ep = data.episodes
    if ep.empty:
        return "No evaluation episodes were found."
    counts = ep.groupby(["env", "split", "arch"], observed=True).agg(
        seeds=("seed", "nunique"), episodes=("seed", "size")
    )
    counts = study_order(counts.reset_index())
    rows = []
    for (env, split), g in counts.groupby(["env", "split"], sort=False):
        g = g.sort_values("arch", key=lambda s: s.map(arch_sort_key))
        cells = ", ".join(f"{arch_label(a)} {s} seed{'s' * (s != 1)} / {n} ep." for a, s, n in
                          zip(g["arch"], g["seeds"], g["episodes"]))
        sizes = ", ".join(map(str, sorted(ep[(ep["env"] == env) & (ep["split"] == split)]["team_size"].unique())))
        rows.append([env_title(env), SPLIT_TITLE.get(split, split), sizes, cells])
    return markdown_table(["env", "split", "team sizes", "arch: seeds / episodes"], rows)


def _glance(claims: list[ClaimResult], verdict: str, preliminary: dict[str, str | None]) -> str:
    """'C1, C2 (preliminary (5% of the paper's budget)); C5': keys grouped by their env's label."""
    groups: dict[str | None, list[str]] = {}
    for r in claims:
        if r.verdict == verdict:
            groups.setdefault(preliminary.get(r.claim.env), []).append(r.claim.key)
    parts = [", ".join(keys) + (f" — {label}" if label else "") for label, keys in groups.items()]
    return "; ".join(parts) or "none"


def render_report(data: StoreData, summary: pd.DataFrame, figures: list[Figure], claims: list[ClaimResult],
                  claims_md: str, out: Path, seconds: float, setups: dict | None = None) -> str:
    def rel(p: Path) -> str:
        try:
            return str(p.relative_to(out))
        except ValueError:
            return str(p)

    from capcli.report.setup import plugin_code_caveats, render_setups

    setups = setups or {}
    preliminary = {env: s.preliminary for env, s in setups.items()}
    lines = [
        f"# Report: experiment `{data.experiment}`", "",
        f"- store: `{data.store.resolve()}`",
        f"- command: `{command_line()}` (capcli {__version__})",
        f"- written: {time.strftime('%Y-%m-%d %H:%M:%S %Z')} in {seconds:.1f} s",
        f"- runs: {len(data.runs)}; episode files read: {len(data.files)}; episodes: {len(data.episodes):,}",
        "",
        "## Verdicts at a glance", "",
        f"- holds: {_glance(claims, HOLDS, preliminary)}",
        f"- does not hold: {_glance(claims, FAILS, preliminary)}",
        f"- inconclusive: {_glance(claims, INCONCLUSIVE, preliminary)}",
        *(f"- {caveat}" for caveat in data.caveats),  # runs and files pooled by a flag; mixed revisions
        *(f"- {caveat}" for caveat in plugin_code_caveats(data.setups)),  # several versions of a plugin's code
        "",
        "## What produced these numbers", "",
        render_setups(setups), "",
        "Details, statistics and decision rules: [claims.md](claims.md) (included below).", "",
        "## What the report is built on", "",
        _inventory(data), "",
    ]
    if data.warnings:
        lines += ["### Warnings", ""] + [f"- {w}" for w in data.warnings] + [""]
    if data.missing:
        lines += ["### Missing runs and splits", ""] + [f"- {m}" for m in data.missing] + [""]
    if data.notes:
        lines += ["### Notes", ""] + [f"- {n}" for n in data.notes] + [""]
    stuck = one_material_runs(data.episodes)
    if stuck:
        lines += ["### Runs that never deliver a material", "",
                  "A team that learns to carry one material and never finds the other depot is a known local "
                  "optimum of HMT (docs/hmt_reward.md). These runs are in every table and claim as they are; "
                  "read their architecture's spread with them in mind. An entropy coefficient of 0.03 "
                  "(`algo.ent_coef=0.03`) instead of 0.01 kept every seed tested there off it.", ""]
        lines += [f"- {s}" for s in stuck] + [""]
    lines += [
        "## Method", "",
        "Seeds are the unit of replication. For every env x split x team size x architecture, each "
        "seed's score is the mean of the metric over its episodes; the tables give the mean, std and "
        "IQM of the seed scores and a 95% percentile bootstrap CI of the mean over seeds "
        "(scipy.stats.bootstrap, 2000 resamples, fixed seed). With one seed there is no CI. With few "
        "seeds a percentile bootstrap CI is too narrow: in a simulation with normal seed scores it "
        "covered the true mean 76% of the time with 3 seeds and 89% with 10 (tests/test_report_stats.py). "
        "Read it as a description of the seeds. The claims never decide by a CI: every check is a "
        "permutation test with a p-value, a claim holds only when every check holds, and it does not "
        "hold only when a check fails after Holm's correction across the claim's checks, so the "
        "verdicts keep their 5% error rates with 3 seeds (`capcli report calibrate` measures them). "
        "More seeds make more verdicts decided.", "",
        "## Figures", "",
    ]
    for f in figures:
        lines += [f"### {f.title}", "", f"![{f.title}]({rel(f.path)})", "", f.caption, ""]
    if not figures:
        lines += ["No figures: nothing to draw yet.", ""]
    lines += ["## Tables", ""]
    lines += ["Files: [summary.csv](summary.csv), [summary.parquet](summary.parquet), "
              "[summary.md](summary.md), [episodes.parquet](episodes.parquet).", ""]
    lines += [summary_markdown(summary, heading_level=3), ""]
    claims_body = claims_md.split("\n", 1)[1] if claims_md.startswith("# ") else claims_md
    lines += ["## Claims", "", claims_body.replace("\n## ", "\n### ")]
    return "\n".join(lines) + "\n"
