"""Typed configuration: one dataclass per Hydra config group of ``conf/<group>/*.yaml``.

A leaf module (docs/architecture.md, "The walls"): the trainer receives a ``TrainConfig``, orchestration
composes one, the store names folders with ``check_name`` and the report and the digest read which keys are
incidental, so all of them import it and it imports only the torch-free registry. The defaults live here, and
only here: a group option's YAML holds only what it changes.

Hydra validates every composed config against these (structured configs), so a typo or a wrong
type fails at composition and names the key. ``TrainConfig`` is what ``ppo.train`` receives.

Values are checked by each dataclass's ``__post_init__`` (names that become store folders, that the registry
knows the arch and env and the env the variant, budgets, coefficients, advantage, seed). Hydra's
structured configs do not call it (OmegaConf builds a DictConfig from the class), so
``config.to_train_config`` instantiates the dataclasses right after composition: ``config.compose``,
the sweep's up-front validation and its task all go through it before any file or lock exists;
Python code that builds ``TrainConfig(...)`` gets the same checks.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Optional

from capcli import registry
from capcli.names import check_name
from capcli.study import NUM_TRAINING_TEAMS, TRAINING_TEAM_SIZE, TRAINING_TEAM_SIZES

__all__ = ["ADVANTAGES", "PRECISIONS", "AlgoConfig", "ArchConfig", "EnvConfig", "ExperimentConfig", "StoreConfig",
           "TrainConfig",
           "arch_config_class", "check_name", "config_type_problem", "incidental", "incidental_paths"]

INCIDENTAL = "incidental"
"""Field metadata key: the field cannot change what a run learns. Its value is the digest generation that first
left it out: ``1`` keys are left out of the config digest (``store.identity``), ``2`` keys only of resume's
config diff and of the report's setup. The digest keeps generation 1 for good, because every checkpoint and
episode file in a store carries a digest: widening it would make every earlier run's files unverifiable."""


def incidental(default: Any = dataclasses.MISSING, generation: int = 2, **kw: Any) -> Any:
    """A dataclass field that cannot change what a run learns (see ``INCIDENTAL``)."""
    return field(default=default, metadata={INCIDENTAL: generation}, **kw)


def _check(ok: bool, key: str, rule: str, value: object) -> None:
    if not ok:
        raise ValueError(f"{key} must be {rule}, got {value!r}")


def _finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


@dataclass
class EnvConfig:
    """Which world, and how it is set up."""

    name: str = "hsn"
    """Environment: 'hsn' (sensor network) or 'hmt' (material transport)."""
    variant: str = "paper"
    """Reward rules: 'paper' (the paper's text) or 'reference' (the authors' code)."""
    team_size: int = 4
    """Robots per team during training."""
    comm_radius: Optional[float] = None
    """Communication radius for the GNN graph; None = fully connected."""
    safety: bool = True
    """HSN only: barrier-certificate collision filter (ignored by HMT)."""
    paper_total_steps: Optional[int] = incidental(None)
    """The paper's training budget for this env (used by experiment=paper); None = the env spec's
    (``EnvSpec.paper_total_steps``: HSN 20M, HMT 40M), so a config built in Python gets its env's. A label."""

    def __post_init__(self) -> None:
        check_name("env.name", self.name)
        spec = registry.get_env(self.name)  # ValueError naming the known envs
        _check(self.team_size >= 1, "env.team_size", ">= 1", self.team_size)
        # else the run fails on a shape after its folder exists; every env's pool is 5 teams of 4 (EnvSpec.pool)
        pools = TRAINING_TEAM_SIZES.get(self.name, (TRAINING_TEAM_SIZE,))
        _check(self.team_size in pools, "env.team_size",
               f"{' or '.join(map(str, pools or ()))} for env {self.name} (its training pool is "
               f"{NUM_TRAINING_TEAMS} teams of {TRAINING_TEAM_SIZE} robots; evaluate other sizes with "
               "`capcli evaluate --sizes`)", self.team_size)
        _check(self.comm_radius is None or (_finite(self.comm_radius) and self.comm_radius > 0),
               "env.comm_radius", "null or a finite number > 0", self.comm_radius)
        if self.paper_total_steps is None:
            self.paper_total_steps = spec.paper_total_steps
        _check(self.paper_total_steps is None or self.paper_total_steps >= 1, "env.paper_total_steps", ">= 1",
               self.paper_total_steps)
        _check(self.variant in spec.variants, "env.variant", f"one of {list(spec.variants)} for env {self.name}",
               self.variant)


@dataclass
class ArchConfig:
    """Which actor architecture (``capcli.registry``), and the settings every built-in one takes.

    An architecture with hyper-parameters of its own has a subclass of this as its spec's ``config``
    (``ArchSpec.config``); its ``__post_init__`` checks them and calls this one."""

    name: str = "ca_cc_gnn"
    """One of the registry's architectures: id_mlp, id_gnn, ca_mlp, ca_gnn, ca_cc_gnn, or a plugin's."""
    hidden: int = 64
    """Width of every hidden layer."""
    aggregation: str = "paper"
    """GNN message aggregation: 'paper' (phi per node, self term, outer ReLU), 'reference' (the authors' code), or
    'mean' (the paper's layer with the neighbours' sum divided by their count: the same scale at any team size)."""

    def __post_init__(self) -> None:
        check_name("arch.name", self.name)
        wanted = arch_config_class(self.name)
        if not isinstance(self, wanted):
            raise ValueError(f"arch.name={self.name} takes the settings of {wanted.__qualname__}; choose it with "
                             f"arch={self.name} rather than by setting arch.name")
        _check(self.hidden >= 1, "arch.hidden", ">= 1", self.hidden)
        if self.aggregation not in ("paper", "reference", "mean"):
            raise ValueError(f"unknown GNN aggregation {self.aggregation!r}: arch.aggregation must be 'paper', "
                             "'reference' or 'mean'")


@dataclass
class AlgoConfig:
    """Shared-parameter PPO with a centralised critic (``capcli.ppo``)."""

    name: str = incidental("mappo")
    """Preset name, for the record."""
    total_steps: int = 2_000_000
    """Training budget in env steps (one joint action of one team); whole updates, so it may overshoot."""
    num_envs: int = 64
    """Parallel envs per rollout (64 learned most per env step of 64/128/256 on HSN; 256 is ~1.3x faster)."""
    num_steps: int = 81
    """Rollout length T per env before each update (81 = one HSN episode)."""
    learning_rate: float = 5e-4
    """Adam learning rate (actor and critic)."""
    adam_eps: float = 1e-5
    """Adam epsilon (CleanRL's PPO value; torch's default is 1e-8)."""
    anneal_lr: bool = False
    """Linearly anneal the learning rate to 0 over the budget."""
    gamma: float = 0.99
    """Discount factor."""
    advantage: str = "gae"
    """'gae' (GAE(lambda) with the current critic) or 'nstep' (the paper's n-step returns, target critic)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    nstep: int = 5
    """n for 'nstep' returns (the paper's 5)."""
    target_update_every: int = 200
    """PPO updates between hard copies of the critic into the target critic ('nstep' only; the paper's 200)."""
    update_epochs: int = 4
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per epoch, split over (step, env) so a team's robots stay together."""
    clip_coef: float = 0.2
    """PPO surrogate clip range."""
    clip_vloss: bool = False
    """Clip the value loss like the policy ratio."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip, applied to the actor and to the critic separately."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    bootstrap_truncation: bool = True
    """Bootstrap V(final obs) where an episode hits its time limit (False: treat it as terminal, as the authors did)."""
    advantages_per_epoch: bool = False
    """Recompute advantages and returns with the current critic before every epoch (the authors' code), not once."""
    resample_every: int = 10
    """Episodes between training-team resamples, per env."""
    precision: str = "fp32"
    """'fp32', or 'bf16': the networks' forward and backward under CPU autocast (weights and Adam stay fp32)."""
    checkpoint_every: int = incidental(200_000, generation=1)
    """Env steps between checkpoints of latest.pt (at the first update past each multiple, plus one at the end);
    a resume is exact from any update boundary."""
    log_every: int = incidental(1)
    """Updates between log lines."""
    log_stdout: bool = incidental(False)
    """Also print SB3's log table to stdout (off: the CLI draws a progress bar)."""

    def __post_init__(self) -> None:
        """Reject budgets and coefficients that would train nonsense (every composed config passes here)."""
        for key in ("total_steps", "num_envs", "num_steps", "nstep", "target_update_every", "update_epochs",
                    "num_minibatches", "resample_every", "checkpoint_every", "log_every"):
            _check(getattr(self, key) >= 1, f"algo.{key}", ">= 1", getattr(self, key))
        _check(_finite(self.gamma) and 0 < self.gamma <= 1, "algo.gamma", "in (0, 1]", self.gamma)
        _check(_finite(self.gae_lambda) and 0 <= self.gae_lambda <= 1, "algo.gae_lambda", "in [0, 1]",
               self.gae_lambda)
        _check(_finite(self.clip_coef) and self.clip_coef > 0, "algo.clip_coef", "a finite number > 0",
               self.clip_coef)
        _check(_finite(self.learning_rate) and self.learning_rate > 0, "algo.learning_rate",
               "a finite number > 0", self.learning_rate)
        _check(_finite(self.adam_eps) and self.adam_eps > 0, "algo.adam_eps", "a finite number > 0", self.adam_eps)
        for key in ("ent_coef", "vf_coef"):
            _check(_finite(getattr(self, key)) and getattr(self, key) >= 0, f"algo.{key}", "a finite number >= 0",
                   getattr(self, key))
        _check(not math.isnan(self.max_grad_norm) and self.max_grad_norm > 0, "algo.max_grad_norm", "> 0",
               self.max_grad_norm)
        _check(self.advantage in ADVANTAGES, "algo.advantage", f"one of {list(ADVANTAGES)}", self.advantage)
        _check(self.precision in PRECISIONS, "algo.precision", f"one of {list(PRECISIONS)}", self.precision)


@dataclass
class ExperimentConfig:
    """A named preset; the YAML of an experiment only holds what it changes elsewhere."""

    name: str = "default"
    """Folder under the store root that holds this experiment's runs."""
    description: str = incidental("", generation=1)
    """One line for humans."""
    revision: str = ""
    """A pinned preset's record of the capcli revision it was trained at ('' = not pinned; run.json has each run's)."""

    def __post_init__(self) -> None:
        check_name("experiment.name", self.name)


@dataclass
class StoreConfig:
    root: str = "runs"
    """Root folder of the result store."""


@dataclass
class TrainConfig:
    """One training run, fully resolved."""

    env: EnvConfig = field(default_factory=EnvConfig)
    arch: ArchConfig = field(default_factory=ArchConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    store: StoreConfig = incidental(generation=1, default_factory=StoreConfig)
    seed: int = 0
    """Seed of every random stream of the run."""
    device: str = incidental("cpu", generation=1)
    """'cpu', 'cuda', 'cuda:1', or 'auto' (CUDA when present)."""
    torch_threads: int = incidental(1, generation=1)
    """Torch intra-op threads for this run (0 = torch's default). 1 is fastest here: the batched
    env and the small networks stall on intra-op parallelism; scale out with parallel jobs instead."""
    force: bool = incidental(False, generation=1)
    """Retrain from scratch even if the run is done (set by ``capcli train --force``)."""
    sweep_keys: list[str] = incidental(generation=1, default_factory=list)
    """The config keys (dotted) that the command's sweep varies besides env, arch and seed (set by
    ``capcli train``); each setting of them trains into its own folder of the store (``store.runs.setting_name``)."""
    extend: bool = incidental(False, generation=1)
    """Continue a done or interrupted run to a larger ``algo.total_steps`` from its last checkpoint (set by
    ``capcli train --extend``); the result equals a run trained to that budget from the start."""

    def __post_init__(self) -> None:
        _check(isinstance(self.seed, int) and 0 <= self.seed < 2**32, "seed", "an integer in [0, 2**32)", self.seed)
        _check(self.torch_threads >= 0, "torch_threads", ">= 0", self.torch_threads)


ADVANTAGES = ("gae", "nstep")
PRECISIONS = ("fp32", "bf16")
"""``algo.advantage``: GAE(lambda) with the current critic, or the paper's n-step returns with a target critic."""


def arch_config_class(name: str) -> type[ArchConfig]:
    """The config dataclass of architecture ``name`` (``ValueError`` for an unknown one)."""
    from capcli.specs import resolve

    cls = resolve(registry.get_arch(name).config) or ArchConfig
    if not (isinstance(cls, type) and issubclass(cls, ArchConfig)):
        raise ValueError(f"architecture {name!r}: its spec's config is {cls!r}, not a subclass of "
                         "capcli.schema.ArchConfig")
    return cls


def incidental_paths(generation: int | None = None) -> tuple[str, ...]:
    """Dotted keys of ``TrainConfig`` marked incidental (``generation``: only those of that generation or
    earlier), e.g. ``("store", "device", ..., "algo.checkpoint_every")``; a group marked whole is one key."""

    def marked(f: dataclasses.Field) -> bool:
        mark = f.metadata.get(INCIDENTAL)
        return mark is not None and (generation is None or mark <= generation)

    out = []
    for f in dataclasses.fields(TrainConfig):
        group = f.default_factory if f.default_factory is not dataclasses.MISSING else None
        if marked(f):
            out.append(f.name)
        elif isinstance(group, type) and dataclasses.is_dataclass(group):
            out += [f"{f.name}.{sub.name}" for sub in dataclasses.fields(group) if marked(sub)]
    return tuple(out)


DIGEST_GENERATION = 1
"""The generation of incidental keys the config digest leaves out, for good (``INCIDENTAL``)."""


def config_type_problem(config: dict, cls: type = TrainConfig, prefix: str = "") -> str:
    """'' when every key of a stored ``config`` that the schema knows holds a value of the schema's type, else
    the first that does not (``algo.total_steps is 'abc', not an integer``). Keys the schema does not know are
    left alone: configs written by older versions may hold keys since dropped."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name not in config:
            continue
        key, value, hint = f"{prefix}{f.name}", config[f.name], hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):  # a nested group (a class, not an instance)
            if not isinstance(value, dict):
                return f"{key} is {value!r}, not a mapping of {key}.* settings"
            if problem := config_type_problem(value, hint, f"{key}."):
                return problem
        elif not _accepts(hint, value):
            return f"{key} is {value!r}, not {_type_name(hint)}"
    return ""


def _accepts(hint: object, value: object) -> bool:
    import typing

    options = typing.get_args(hint) if typing.get_origin(hint) is typing.Union else (hint,)
    if value is None:
        return type(None) in options
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    return any(
        (t is bool and isinstance(value, bool)) or (t is int and number and isinstance(value, int))
        or (t is float and number) or (t is str and isinstance(value, str))
        or t not in (bool, int, float, str, type(None))
        for t in options)


def _type_name(hint: object) -> str:
    import typing

    options = typing.get_args(hint) if typing.get_origin(hint) is typing.Union else (hint,)
    names = {bool: "true or false", int: "an integer", float: "a number", str: "text", type(None): "null"}
    return " or ".join(names.get(t, str(t)) for t in options)
