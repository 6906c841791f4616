"""How the report shows the study: architectures (labels, colours), split and env titles, metrics.

Every fact comes from the specs in ``capcli.registry`` (capcli's own and the plugins' registered so far): an
arch's label and colour, an env's title, its metrics and their direction, its by-step series and box plots.
The constants below are capcli's own, in the study's order; the functions also answer for a plugin's arch or
env (``report.load`` registers the plugins a store's runs name before anything is drawn).

One table each, so every figure, table and claim uses the same order, names and colours.
"""

from __future__ import annotations

from typing import NamedTuple

from capcli import registry, study


class Arch(NamedTuple):
    key: str
    label: str
    colour: str


ARCHS: tuple[Arch, ...] = tuple(Arch(s.name, s.label, s.colour) for s in registry.BUILTIN_ARCHS)
ARCH_ORDER: tuple[str, ...] = study.ARCHS
ARCH_LABEL: dict[str, str] = {a.key: a.label for a in ARCHS}
ARCH_COLOUR: dict[str, str] = {a.key: a.colour for a in ARCHS}
ID_ARCHS: tuple[str, ...] = study.ID_ARCHS
CA_ARCHS: tuple[str, ...] = tuple(a for a in study.ARCHS if not study.uses_ids(a))
OTHER_COLOUR = "#777777"  # an arch whose spec gives no colour (or that no spec describes) still gets drawn

SPLITS: tuple[str, ...] = study.SPLITS
SPLIT_TITLE: dict[str, str] = {
    "train": "training teams",
    "new-teams": "new teams",
    "new-robots": "new robots",
    "large-teams": "large teams",
}


def split_title(name: str) -> str:
    """A split's title; an evaluation variant (``new-teams@comm_radius=0.6``) adds the setting it was run at."""
    from capcli.store.folder_names import parse_eval_name

    parsed = parse_eval_name(name)
    if parsed is None or not parsed[1]:
        return SPLIT_TITLE.get(name, name)
    split, overrides = parsed
    radius = overrides["env.comm_radius"]
    return f"{SPLIT_TITLE.get(split, split)}, evaluated at comm radius {'full' if radius is None else f'{radius:g} m'}"


def split_order(names) -> list[str]:
    """The names of ``names`` in the study's split order, each split followed by its evaluation variants."""
    from capcli.store.folder_names import parse_eval_name

    names = set(names)
    base = {n: (parse_eval_name(n) or (n, {}))[0] for n in names}
    rank = {s: i for i, s in enumerate(SPLITS)}
    return sorted(names, key=lambda n: (rank.get(base[n], len(rank)), base[n], n != base[n], n))


ENVS: tuple[str, ...] = tuple(sorted(study.ENVS))  # the report's order: HMT first, as the paper
ENV_TITLE: dict[str, str] = {s.name: s.title for s in registry.BUILTIN_ENVS}


def _registered_arch(key: str):
    return registry.archs(installed=False).get(key)


def arch_label(key: str) -> str:
    """``ARCH_LABEL`` (capcli's, or what ``report.compare`` puts there for a while), else the arch's spec."""
    if key in ARCH_LABEL:
        return ARCH_LABEL[key]
    spec = _registered_arch(key)
    return spec.label if spec is not None else key


def arch_colour(key: str) -> str:
    if key in ARCH_COLOUR:
        return ARCH_COLOUR[key]
    spec = _registered_arch(key)
    return spec.colour if spec is not None and spec.colour else OTHER_COLOUR


EXTRA_ORDER: tuple[str, ...] = ()
"""Groups that are not archs of the study, in the order to show them (``report.compare.group_styles`` sets it)."""


def arch_sort_key(key: str) -> tuple[int, str]:
    """capcli's archs in the study's order, then the groups ``EXTRA_ORDER`` names, then every other by name."""
    if key in ARCH_ORDER:
        return (ARCH_ORDER.index(key), key)
    return (len(ARCH_ORDER) + (EXTRA_ORDER.index(key) if key in EXTRA_ORDER else len(EXTRA_ORDER)), key)


def env_title(env: str) -> str:
    spec = registry.envs(installed=False).get(env)
    return spec.title if spec is not None else env


def paper_total_steps(env: str) -> int | None:
    """The env spec's paper budget (None for an env the registry does not know, or one without)."""
    spec = registry.envs(installed=False).get(env)
    return spec.paper_total_steps if spec is not None else None


applies = study.applies


class Metric(NamedTuple):
    column: str          # episode column
    label: str           # axis / table label
    env: str | None      # None: every env
    scale: float         # bool columns x 100 -> percent
    higher_is_better: bool


COMMON_METRICS: tuple[Metric, ...] = (
    Metric("return", "team return", None, 1.0, True),
    Metric("steps", "episode steps", None, 1.0, False),
)


def _env_metrics(spec) -> tuple[Metric, ...]:
    return tuple(Metric(m.column, m.label, spec.name, m.scale, m.higher_is_better) for m in spec.metrics)


def metrics() -> tuple[Metric, ...]:
    """Every metric column once: the common ones, then each registered env's (capcli's first; a column two envs
    share, as a plugin reusing HSN's metrics does, is listed by the first)."""
    out = {m.column: m for m in COMMON_METRICS}
    for env in registry.envs(installed=False).values():
        for m in _env_metrics(env):
            out.setdefault(m.column, m)
    return tuple(out.values())


METRICS: tuple[Metric, ...] = metrics()
"""capcli's own envs' metrics (``metrics()`` also holds the plugins')."""
METRIC_BY_COLUMN: dict[str, Metric] = {m.column: m for m in METRICS}


def metric(column: str) -> Metric:
    """The metric of an episode column (KeyError when no registered env has it)."""
    return METRIC_BY_COLUMN.get(column) or {m.column: m for m in metrics()}[column]


def train_metric_higher_is_better(name: str) -> bool:
    """Whether more is better for a training log's episode metric (``return``, ``length``, an env's own);
    True for one no env declares."""
    known = METRIC_BY_COLUMN.get("steps" if name in ("length", "steps_to_quota") else name)
    return True if known is None else known.higher_is_better


def env_metrics(env: str) -> tuple[Metric, ...]:
    """The common metrics and ``env``'s own (labelled with ``env``)."""
    spec = registry.envs(installed=False).get(env)
    return COMMON_METRICS + (_env_metrics(spec) if spec is not None else ())


class Series(NamedTuple):
    """A per-step series column and how to show it (mean over episodes, in percent)."""

    column: str
    label: str
    env: str
    scale: float
    percent_of_episodes: bool  # a share of episodes: the axis shows 0..100 whatever the data


def by_step() -> tuple[Series, ...]:
    return tuple(Series(s.column, s.label, env.name, s.scale, s.percent_of_episodes)
                 for env in registry.envs(installed=False).values() for s in env.by_step)


BY_STEP: tuple[Series, ...] = by_step()


def box_metrics(env: str) -> tuple[str, ...]:
    """The metrics drawn as box plots per split and team size, as in the paper's figures."""
    spec = registry.envs(installed=False).get(env)
    return spec.box_metrics if spec is not None else ("return",)


BOX_METRICS: dict[str, tuple[str, ...]] = {s.name: s.box_metrics for s in registry.BUILTIN_ENVS}


def table_columns(env: str) -> tuple[str, ...]:
    """The columns of summary.md for ``env`` (summary.csv has every metric)."""
    spec = registry.envs(installed=False).get(env)
    return spec.table_columns if spec is not None else ()
