"""A search's space: Hydra's sweep overrides as Optuna distributions (capcli's own copy of the rule of Hydra's
Optuna sweeper 1.3, so the ``tune`` extra is Optuna alone), their Optuna-2.10 spelling that names a study, and the
public ``suggest_*`` call of each. ``capcli.orchestration.search`` runs the trials."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from hydra.core.override_parser.types import Override

from capcli.errors import UserError
from capcli.orchestration.run import IDENTITY_KEYS

SEARCHABLE_GROUPS = ("arch", "algo")
"""Config groups a search may choose among (``arch=ca_mlp,ca_gnn``); keys below algo., arch., env. always."""


@dataclass(frozen=True)
class Space:
    """The search: each searched key's distribution, the overrides every trial shares, what it optimises."""

    distributions: dict[str, Any]  # key -> optuna distribution
    fixed: list[str]               # the task's other overrides, as given
    flags: list[str]               # force=true, extend=true, sweep_keys=[...]

    def job(self, params: dict[str, Any]) -> list[str]:
        return [*self.fixed, *(f"{k}={_spelled(v)}" for k, v in sorted(params.items())), *self.flags]

    def ends(self) -> list[dict[str, Any]]:
        """Two settings at the ends of every distribution (lowest, highest; first and last choice): composed
        before anything trains, so a key that does not exist or a value the schema refuses fails up front."""
        def end(dist: Any, last: bool) -> Any:
            if hasattr(dist, "choices"):
                return dist.choices[-1 if last else 0]
            value = dist.high if last else dist.low
            return int(value) if type(dist).__name__.startswith("Int") else value

        return [{k: end(d, last) for k, d in self.distributions.items()} for last in (False, True)]


def _spelled(value: Any) -> str:
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def distribution_of(override: Override) -> Any:
    """A sweep override as an Optuna distribution, by the rule of Hydra's Optuna sweeper 1.3 (capcli's own copy):

    - ``choice(a,b)``, ``a,b`` and ``shuffle(range(...))``: ``CategoricalDistribution`` of the values;
    - ``range(START,STOP[,STEP])``: ``IntDistribution(START, STOP, step)`` (STOP included, as the sweeper had it),
      ``FloatDistribution(..., step=STEP)`` when any of the three is a float;
    - ``interval(LOW,HIGH)``: ``IntDistribution`` when both are ints, else ``FloatDistribution``; ``tag(log,
      interval(...))`` the same with ``log=True``.

    ``UserError`` for what Optuna refuses (a log interval from 0, a bound the wrong way round)."""
    from hydra.core.override_parser.types import IntervalSweep, RangeSweep, Transformer
    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    value = override.value()
    try:
        if override.is_choice_sweep() or (isinstance(value, RangeSweep) and value.shuffle):
            choices: list[str | int | float | bool | None] = []
            for choice in override.sweep_iterator(transformer=Transformer.encode):
                if not isinstance(choice, (str, int, float, bool, type(None))):
                    raise ValueError(f"a choice is a str, int, float, bool or null, not {type(choice).__name__}")
                choices.append(choice)
            return CategoricalDistribution(choices)
        if isinstance(value, RangeSweep):
            assert value.start is not None and value.stop is not None
            if any(isinstance(v, float) for v in (value.start, value.stop, value.step)):
                return FloatDistribution(value.start, value.stop, step=value.step)
            return IntDistribution(int(value.start), int(value.stop), step=int(value.step))
        if isinstance(value, IntervalSweep):
            assert value.start is not None and value.end is not None
            log = "log" in value.tags
            if isinstance(value.start, int) and isinstance(value.end, int):
                return IntDistribution(value.start, value.end, log=log)
            return FloatDistribution(value.start, value.end, log=log)
    except ValueError as err:
        raise UserError(f"{override.input_line}: not a search space Optuna accepts ({err})") from None
    raise UserError(f"{override.input_line}: a search varies a key over choice(), range() or interval()")


def described(dist: Any) -> str:
    """A distribution as Optuna 2.10 spelled it (``LogUniformDistribution(high=0.01, low=0.0001)``): what names a
    study (its digest) and what a study holds as its space, so a search begun under Optuna 2.10 is found again."""
    name = type(dist).__name__
    if name == "CategoricalDistribution":
        return f"CategoricalDistribution(choices={tuple(dist.choices)})"
    if name == "IntDistribution":
        return (f"IntLogUniformDistribution(high={dist.high}, low={dist.low}, step=1)" if dist.log else
                f"IntUniformDistribution(high={dist.high}, low={dist.low}, step={dist.step})")
    if dist.log:
        return f"LogUniformDistribution(high={dist.high}, low={dist.low})"
    if dist.step is not None:
        return f"DiscreteUniformDistribution(high={dist.high}, low={dist.low}, q={dist.step})"
    return f"UniformDistribution(high={dist.high}, low={dist.low})"


def _suggest(trial: Any, key: str, dist: Any) -> Any:
    """Optuna's public suggest call for one of ``distribution_of``'s distributions."""
    if type(dist).__name__ == "CategoricalDistribution":
        return trial.suggest_categorical(key, dist.choices)
    if type(dist).__name__ == "IntDistribution":
        return trial.suggest_int(key, dist.low, dist.high, step=dist.step, log=dist.log)
    return trial.suggest_float(key, dist.low, dist.high, step=dist.step, log=dist.log)


def build_space(hydra: Any, task: Sequence[Override], flags: Sequence[str]) -> Space:
    """The search space from the task's sweep overrides and ``hydra.sweeper.params`` (Hydra's Optuna sweeper's
    rule, ``distribution_of``); ``UserError`` for a key a search cannot vary."""
    from capcli.orchestration.launch import parse

    sweeper = hydra.master.hydra.sweeper
    for unsupported in ("search_space", "custom_search_space"):
        if sweeper.get(unsupported):
            raise UserError(f"hydra.sweeper.{unsupported} is not supported by capcli's search; give the space as "
                            "KEY=interval(LOW,HIGH) overrides or hydra.sweeper.params.KEY=...")
    given = [*parse([f"{k}={v}" for k, v in (sweeper.get("params") or {}).items()]), *task]
    distributions: dict[str, Any] = {}
    fixed: list[str] = []
    for override in given:
        key = override.key_or_group
        if not override.is_sweep_override():
            fixed.append(override.input_line or f"{key}={override.get_value_element_as_str()}")
            continue
        if not (key.split(".")[0] in ("algo", "arch", "env") and "." in key or key in SEARCHABLE_GROUPS):
            raise UserError(f"{override.input_line}: a search varies algo.*, arch.* or env.* keys (or arch=, algo=); "
                            f"give {key} one value (a search compares trials of one experiment, env and seed)")
        distributions[key] = distribution_of(override)
    if not distributions:
        raise UserError("hydra/sweeper=optuna needs a search space: e.g. algo.ent_coef=tag(log,interval(0.001,0.1)) "
                        "or arch.hidden=choice(32,64,128)")
    keys = sorted(k for k in distributions if k not in IDENTITY_KEYS)
    flags = [*flags, *([f"sweep_keys=[{','.join(keys)}]"] if keys else [])]
    return Space(distributions, fixed, flags)
