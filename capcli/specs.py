"""What capcli knows about an architecture or an environment: one ``ArchSpec`` or ``EnvSpec`` each.

A spec is the one home of its facts; ``capcli.registry`` holds the specs (capcli's own and the plugins'),
and everything else (``study``, the schema's checks, the envs, the policies, the report, replay) reads them
there. Torch-free on purpose: the report and ``capcli runs`` read specs without loading torch, so whatever
needs torch (an actor builder, an env class, a pool, a summary) is a ``Ref``: the object itself, or the
``"module:attr"`` (or ``"module.attr"``) path of it, imported on first use.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

POOL_SIZE = 20
"""Robots in each env's training pool (5 teams of 4); ID architectures one-hot a pool id of this size."""
NUM_ACTIONS = 5
"""Every env's discrete actions: 0 stop, 1 -x, 2 +x, 3 -y, 4 +y (an actor returns logits over these)."""
SPLITS: tuple[str, ...] = ("train", "new-teams", "new-robots", "large-teams")
"""The evaluation splits; an env lists those that apply to it in ``EnvSpec.splits``."""

Ref = Any
"""An object, or the dotted path of one (a str, imported when first resolved)."""


def resolve(ref: Ref) -> Any:
    """The object ``ref`` names: ``"pkg.mod:attr"`` or ``"pkg.mod.attr"`` is imported; anything else is itself."""
    if not isinstance(ref, str):
        return ref
    module, sep, attr = ref.partition(":")
    if not sep:
        module, _, attr = ref.rpartition(".")
    if not module or not attr:
        raise ValueError(f"{ref!r} is not a dotted path (write 'package.module:attr')")
    value: Any = importlib.import_module(module)
    for part in attr.split("."):
        value = getattr(value, part)
    return value


class Extra(str, Enum):
    """What an architecture appends to each robot's own observation."""

    ID = "id"
    CAPABILITY = "capability"


class Inputs(str, Enum):
    """An architecture's input kind: what each robot adds to its observation, and whether it is communicated."""

    ID = "id"
    """A one-hot pool id (cannot act for robots outside the training pool)."""
    CAPABILITY = "capability"
    """The robot's capability vector, not sent to teammates."""
    CAPABILITY_COMM = "capability+comm"
    """The capability vector, also sent to teammates over the graph."""


ActorBuilder = Callable[..., Any]
"""``(obs_dim, cap_dim, arch_config) -> actor`` (``capcli.policies.protocol.Actor``)."""


@dataclass(frozen=True)
class ArchSpec:
    """Everything capcli knows about one architecture."""

    name: str
    """The store folder and the ``arch=`` option (letters, digits, ``_ . -``)."""
    label: str
    """How tables and figures name it, e.g. 'CA+CC(GNN)'."""
    colour: str
    """Its colour in figures (hex)."""
    inputs: Inputs
    graph: bool
    """Communicates over the env's graph (uses the adjacency)."""
    builder: Ref
    """``(obs_dim, cap_dim, arch_config) -> actor``; a ``Ref``, so reading the spec never loads torch."""
    description: str = ""
    config: Ref = None
    """Its config dataclass: a subclass of ``capcli.schema.ArchConfig`` holding its own hyper-parameters
    (validated at composition by its ``__post_init__``); None = ``ArchConfig`` (name, hidden, aggregation)."""
    source: str = "capcli"
    """Where the spec came from: 'capcli', or the plugin's module (set by the registry)."""
    version: str = ""
    """The plugin's distribution version, where it has one (set by the registry)."""

    @property
    def uses_ids(self) -> bool:
        return self.inputs is Inputs.ID

    @property
    def uses_capabilities(self) -> bool:
        return not self.uses_ids

    @property
    def extra(self) -> Extra:
        return Extra.ID if self.uses_ids else Extra.CAPABILITY

    def check_team(self, team: Any) -> None:
        """ValueError if this architecture cannot run ``team`` (an ID architecture and robots outside the pool)."""
        if self.uses_ids and bool(((team.ids < 0) | (team.ids >= POOL_SIZE)).any()):
            raise ValueError(
                f"ID architectures need pool robots: every team id must be in 0..{POOL_SIZE - 1}, but this team has "
                "robots with no pool id (-1, e.g. the new-robots split); use a capability-aware architecture for "
                "new robots"
            )


@dataclass(frozen=True)
class Metric:
    """One column of an episode summary as the report shows it."""

    column: str
    label: str
    higher_is_better: bool
    scale: float = 1.0
    """Bool columns x 100 -> percent."""


@dataclass(frozen=True)
class Series:
    """A per-step column of an episode summary (a list per episode), drawn as its mean over episodes."""

    column: str
    label: str
    scale: float = 100.0
    percent_of_episodes: bool = True
    """A share of episodes: the axis shows 0..100 whatever the data."""


@dataclass(frozen=True)
class Scene:
    """How replay and Foxglove draw an env's robots, as data (the drawing code is generic)."""

    disc_capability: int | None = None
    """Draw a disc of this capability dim's value as radius around each robot (HSN's sensing radius)."""
    load_colours: bool = False
    """Fill a robot with the colour of what it carries (HMT: lumber brown, concrete grey, empty white)."""
    label_names: tuple[str, ...] = ()
    """Short names of the capability dims in robot labels, e.g. ('L', 'C'); () = the spec's capability names."""


@dataclass(frozen=True)
class EnvSpec:
    """Everything capcli knows about one environment."""

    name: str
    title: str
    """How the report names it, e.g. 'HSN'."""
    capabilities: tuple[str, ...]
    """The names of the capability dims, in order (their count is the env's cap_dim)."""
    episode_steps: int
    """Decision steps per episode (the time limit)."""
    env_class: Ref
    """``(num_envs, team_size, *, variant, seed, device, **options) -> Env`` (``capcli.envs.api.Env``)."""
    pool: Ref
    """The training pool: capabilities of the 20 pool robots, ``(20, C)`` (a tensor or nested sequence, or a
    function returning one); pool robot ``4 k + j`` is robot j of training team k + 1."""
    new_robots: Ref
    """``u (...,) uniforms in [0, 1) -> capabilities (..., C)`` of robots never seen in training."""
    new_robots_text: str = ""
    """The new robots' distribution in words, for episode files and reports."""
    variants: tuple[str, ...] = ("paper",)
    """Reward rules it knows; the first is the default (``env=NAME`` composes ``env.variant`` to it)."""
    default_variant: str | None = None
    """The reward rule ``env=NAME`` composes to, when it is not the first of ``variants``: a spec made from HMT's
    with ``dataclasses.replace`` sets its own default without reordering them (None: the first). It is moved to
    the front of ``variants``, so ``variants[0]`` is always the default."""
    paper_total_steps: int | None = None
    """The paper's budget per run, in env steps (None: the paper has none; reports then show no share)."""
    metrics: tuple[Metric, ...] = ()
    """Its own episode-summary columns and their direction (the report adds return and steps)."""
    table_columns: tuple[str, ...] = ("return", "steps")
    """The columns of the report's summary table."""
    by_step: tuple[Series, ...] = ()
    box_metrics: tuple[str, ...] = ("return", "steps")
    """Box plots per split and team size, as the paper's figures."""
    summary: Ref = None
    """``(metrics, length, alive, terminated, quotas, max_steps) -> {column: list}``: its summary columns
    (``capcli.envs.summary``); None = none beyond the common ones."""
    geometry: Ref = None
    """``() -> {"arena": [x0, x1, y0, y1], "zones": [...], "step_seconds": float}`` for replay and Foxglove;
    None = the generic square [-1, 1]^2 without zones."""
    scene: Scene = field(default_factory=Scene)
    splits: tuple[str, ...] = SPLITS
    """The evaluation splits that apply."""
    source: str = "capcli"
    version: str = ""

    def __post_init__(self) -> None:
        default = self.default_variant
        if default is not None and default in self.variants and self.variants[0] != default:
            object.__setattr__(self, "variants", (default, *(v for v in self.variants if v != default)))

    @property
    def cap_dim(self) -> int:
        return len(self.capabilities)


GENERIC_WORLD: dict[str, Any] = {"arena": [-1.0, 1.0, -1.0, 1.0], "zones": [], "step_seconds": 0.1}
"""The world drawn for an env that gives no geometry."""
