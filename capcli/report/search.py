"""The searches of an experiment in ``capcli report --compare``: each study's trials, its best setting, and its
objective against each searched key.

``orchestration.search`` writes ``STORE/<experiment>/search/<study>.json`` after every batch of trials (the
study itself is Optuna's SQLite file beside it); the report reads that file, so it needs neither Optuna nor
the extra that the search did. A summary names each distribution as Optuna 2.10 did (``LogUniformDistribution``),
and since Optuna 4 also says ``log`` and ``step``; summaries of either age read the same.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from capcli.report import figures_base
from capcli.report.tables import markdown_table

SEARCH_DIR = "search"  # as orchestration.search names it (the report may not import orchestration)


def read_searches(store: Path, experiment: str) -> tuple[list[dict[str, Any]], list[str]]:
    """Every search summary of the experiment, and a warning per file that cannot be read."""
    found, warnings = [], []
    for path in sorted((Path(store) / experiment / SEARCH_DIR).glob("*.json")):
        try:
            record = json.loads(path.read_text())
            if not isinstance(record, dict) or not isinstance(record.get("trials"), list):
                raise ValueError("not a search summary")
        except (OSError, ValueError) as err:
            warnings.append(f"{path}: cannot be read as a search summary ({err}); it is left out")
            continue
        found.append(record)
    return found, warnings


def _number(value: Any) -> str:
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.4g}" \
        if isinstance(value, float) else str(value)


def render_search(search: dict[str, Any], out: Path) -> list[str]:
    """REPORT.md's section of one search; draws its figure into ``out``."""
    keys = sorted(search.get("space", {}))
    trials = search["trials"]
    states: dict[str, int] = {}
    for trial in trials:
        states[trial["state"]] = states.get(trial["state"], 0) + 1
    lines = [f"## Search `{search['study']}`", "",
             f"- objective: `{search['objective']}` ({search['direction']}), Optuna storage `{search['storage']}`",
             "- space: " + "; ".join(f"`{k}` {_space(search['space'][k])}" for k in keys),
             f"- trials: {len(trials)} (" + ", ".join(f"{n} {s}" for s, n in sorted(states.items())) + ")", ""]
    best = search.get("best")
    if best:
        setting = ", ".join(f"`{k}={best['params'].get(k)}`" for k in keys)
        lines += [f"**Best setting**: {setting}, objective {_number(best['value'])} (trial {best['number']}, run "
                  f"`{best['run']}`). One seed per trial: a search ranks settings, it does not show that one is "
                  "better; train the best few with more seeds and compare them (`--compare`).", ""]
    rows = [[t["number"], t["state"], *[_number(t["params"].get(k)) for k in keys], _number(t["value"]),
             t.get("run", ""), t.get("error", "")[:80]] for t in trials]
    lines += [markdown_table(["trial", "state", *keys, search["objective"], "run", "error"], rows), ""]
    if any(t["value"] is not None for t in trials):
        shown = draw(search, out / f"search_{search['study']}.png")
        lines += [f"![objective against each searched key]({shown.name})", "",
                  f"Each point a complete trial; the best ringed. {search['objective']} against each searched key."
                  + figures_base.other_files(shown), ""]
    return lines


def _space(spec: dict[str, Any]) -> str:
    kind = spec.get("distribution", "")
    if "choices" in spec:
        return f"one of {', '.join(map(str, spec['choices']))}"
    return f"{kind.replace('Distribution', '').lower()} [{spec.get('low')}, {spec.get('high')}]"


def draw(search: dict[str, Any], path: Path) -> Path:
    """The objective against each searched key, one panel per key (log axis for a log distribution), in the
    formats of ``report --format``; returns the file REPORT.md shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted(search.get("space", {}))
    done = [t for t in search["trials"] if t["value"] is not None]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.7 * len(keys) + 0.8, 3.2), squeeze=False)
    best = search.get("best") or {}
    for ax, key in zip(axes[0], keys):
        spec = search["space"][key]
        xs = [t["params"].get(key) for t in done]
        categorical = "choices" in spec
        ticks = [str(c) for c in spec.get("choices", [])]
        position = [ticks.index(str(x)) if categorical else x for x in xs]
        ax.scatter(position, [t["value"] for t in done], s=24, color="#0072B2", zorder=3)
        if best.get("params", {}).get(key) is not None:
            b = best["params"][key]
            ax.scatter([ticks.index(str(b)) if categorical else b], [best["value"]], s=110, facecolors="none",
                       edgecolors="#D55E00", linewidths=1.5, zorder=4)
        if categorical:
            ax.set_xticks(range(len(ticks)), ticks)
        else:  # the whole range searched, so the points show where in it the trials fell
            if spec.get("log") or "Log" in spec.get("distribution", ""):  # "log" since Optuna 4; 2.10 named it
                from matplotlib.ticker import NullFormatter

                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels of a short decade overlap
            if spec.get("low") is not None and spec.get("high") is not None:
                ax.set_xlim(spec["low"], spec["high"])
        ax.set_xlabel(key)
        ax.set_ylabel(search["objective"])
        ax.grid(alpha=0.3)
    fig.suptitle(f"Search {search['study']}: {len(done)} complete trials", fontsize=11)
    fig.tight_layout()
    return figures_base.save(fig, path)
