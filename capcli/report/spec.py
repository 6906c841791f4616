"""How the report shows the study: architectures (labels, colours), split and env titles, metrics.

The facts themselves (which envs, splits, architectures, which use IDs) come from ``capcli.study``.

One table each, so every figure, table and claim uses the same order, names and colours.
"""

from __future__ import annotations

from typing import NamedTuple

from capcli import study


class Arch(NamedTuple):
    key: str
    label: str
    colour: str


# Okabe-Ito colours (colour-blind safe): warm for ID baselines, cool for capability-aware ones.
ARCHS: tuple[Arch, ...] = (
    Arch("id_mlp", "ID(MLP)", "#E69F00"),
    Arch("id_gnn", "ID(GNN)", "#D55E00"),
    Arch("ca_mlp", "CA(MLP)", "#56B4E9"),
    Arch("ca_gnn", "CA(GNN)", "#009E73"),
    Arch("ca_cc_gnn", "CA+CC(GNN)", "#0072B2"),
)
ARCH_ORDER: tuple[str, ...] = study.ARCHS
ARCH_LABEL: dict[str, str] = {a.key: a.label for a in ARCHS}
ARCH_COLOUR: dict[str, str] = {a.key: a.colour for a in ARCHS}
ID_ARCHS: tuple[str, ...] = study.ID_ARCHS
CA_ARCHS: tuple[str, ...] = tuple(a for a in study.ARCHS if not study.uses_ids(a))
OTHER_COLOUR = "#777777"  # an arch the study does not know still gets drawn

SPLITS: tuple[str, ...] = study.SPLITS
SPLIT_TITLE: dict[str, str] = {
    "train": "training teams",
    "new-teams": "new teams",
    "new-robots": "new robots",
    "large-teams": "large teams",
}
ENVS: tuple[str, ...] = tuple(sorted(study.ENVS))  # the report's order: HMT first, as the paper
ENV_TITLE: dict[str, str] = {"hmt": "HMT", "hsn": "HSN"}


def arch_label(key: str) -> str:
    return ARCH_LABEL.get(key, key)


def arch_colour(key: str) -> str:
    return ARCH_COLOUR.get(key, OTHER_COLOUR)


EXTRA_ORDER: tuple[str, ...] = ()
"""Groups that are not archs of the study, in the order to show them (``report.compare.group_styles`` sets it)."""


def arch_sort_key(key: str) -> tuple[int, str]:
    if key in ARCH_ORDER:
        return (ARCH_ORDER.index(key), key)
    return (len(ARCH_ORDER) + (EXTRA_ORDER.index(key) if key in EXTRA_ORDER else len(EXTRA_ORDER)), key)


applies = study.applies


class Metric(NamedTuple):
    column: str          # episode column
    label: str           # axis / table label
    env: str | None      # None: every env
    scale: float         # bool columns x 100 -> percent
    higher_is_better: bool


METRICS: tuple[Metric, ...] = (
    Metric("return", "team return", None, 1.0, True),
    Metric("steps", "episode steps", None, 1.0, False),
    Metric("steps_to_quota", "steps to meet quota", "hmt", 1.0, False),
    Metric("quota_met", "% quota met", "hmt", 100.0, True),
    Metric("surplus", "surplus delivered", "hmt", 1.0, False),
    Metric("overlap", "pairwise overlap", "hsn", 1.0, False),
    Metric("connected_final", "% fully connected (last step)", "hsn", 100.0, True),
    Metric("connected_frac", "fraction of steps connected", "hsn", 1.0, True),
    Metric("violations", "violations", "hsn", 1.0, False),
    Metric("collisions", "collisions", "hsn", 1.0, False),
    Metric("boundary_violations", "boundary violations", "hsn", 1.0, False),
)
METRIC_BY_COLUMN: dict[str, Metric] = {m.column: m for m in METRICS}


def env_metrics(env: str) -> tuple[Metric, ...]:
    return tuple(m for m in METRICS if m.env in (None, env))


class Series(NamedTuple):
    """A per-step series column and how to show it (mean over episodes, in percent)."""

    column: str
    label: str
    env: str
    scale: float
    percent_of_episodes: bool  # a share of episodes: the axis shows 0..100 whatever the data


# Remaining quota is a fraction of the quota (negative = over-provision), as envs/hmt.py reports it.
BY_STEP: tuple[Series, ...] = (
    Series("quota_met_by_step", "% episodes with quota met", "hmt", 100.0, True),
    Series("lumber_remaining_by_step", "% lumber quota remaining", "hmt", 100.0, False),
    Series("concrete_remaining_by_step", "% concrete quota remaining", "hmt", 100.0, False),
    Series("connected_by_step", "% fully connected", "hsn", 100.0, True),
)

# The metrics drawn as box plots per split and team size, as in the paper's figures.
BOX_METRICS: dict[str, tuple[str, ...]] = {"hmt": ("return", "steps"), "hsn": ("return", "overlap")}
