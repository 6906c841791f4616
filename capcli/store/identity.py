"""Run identity: what a checkpoint or an episode file says it is, checked against the folder it sits in.

Episode files. ``capcli evaluate`` (capcli/evaluation/command.py) writes exactly these keys into the
``capcli`` metadata record of ``eval/<split>.mcap``; ``read_metadata`` returns them with these types:

- ``experiment``, ``env``, ``arch`` (str): the run the episodes belong to (its folder's layout).
- ``seed`` (int): the run's seed.
- ``checkpoint_sha256`` (str): sha256 (hex) of the ``checkpoints/final.pt`` the episodes were made from.
- ``checkpoint_steps`` (int): that checkpoint's env steps.
- ``config_sha256`` (str): ``config_digest`` of the run's config.yaml when it was evaluated.
- ``split`` (str), ``split_seed``, ``episodes_per_team``, ``num_episodes`` (int), ``sizes`` (list of int),
  ``stochastic`` (bool), ``per_step`` (str: all, first or none), ``config`` (dict: the run's config.yaml),
  ``world`` (dict), ``env_seeds`` (dict: size -> int), ``teams`` (dict: size -> capabilities and ids),
  ``new_robots`` (str);
- and, added by the writer, ``capcli_version`` and ``git_rev`` (str).

Files written before this module existed lack ``checkpoint_sha256``, ``checkpoint_steps`` and
``config_sha256``; ``episode_file_problem`` says so rather than trusting them.

Checkpoints. ``capcli.ppo.checkpoint`` stores ``"identity"`` in every checkpoint: plain str and int values,
so it loads with ``torch.load(weights_only=True)``: ``experiment``, ``env``, ``arch`` (str), ``seed``,
``steps`` (int) and ``config_sha256`` (str). Older checkpoints hold the same facts in ``"config"`` and
``"counters"``; ``checkpoint_identity`` reads either. ``capcli evaluate`` and a resume by ``capcli train``
refuse a checkpoint whose identity is not its folder's (``checkpoint_mismatch``).

The config digest leaves out the keys the schema marks incidental in generation 1 (``force``, ``extend``,
``sweep_keys``, ``store``, ``device``, ``torch_threads``, ``algo.checkpoint_every``, the free-text
``experiment.description``; see ``capcli.schema.INCIDENTAL``): later marks leave the digest alone, so every
store's files keep verifying.
A config written before a key existed digests as if it held the key's default (``DIGESTED_KEYS``), and a key
the schema gains after those is left out while it holds its default: a run made before a key existed keeps
its digest, and a resume or an evaluate under today's config (the key at its default) still recognises it.
No torch here: the light commands (runs, report) import this.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from capcli.schema import DIGEST_GENERATION, TrainConfig, incidental_paths
from capcli.store.runs import RunDir

DIGEST_EXCLUDED: tuple[str, ...] = incidental_paths(DIGEST_GENERATION)
"""What the digest leaves out: top-level keys and ``group.key`` paths (the schema's generation-1 marks)."""
INCIDENTAL_KEYS = tuple(p for p in DIGEST_EXCLUDED if "." not in p)
INCIDENTAL_PATHS = tuple(p for p in DIGEST_EXCLUDED if "." in p)
NOTE_PATHS = ("experiment.description",)
"""Free text among them (older code reads this name)."""
IDENTITY_KEYS = ("experiment", "env", "arch", "seed", "steps", "config_sha256")
"""What a checkpoint's ``"identity"`` holds."""
EPISODE_IDENTITY_KEYS = ("experiment", "env", "arch", "seed")
DIGESTED_KEYS = (
    "env.name", "env.variant", "env.team_size", "env.comm_radius", "env.safety", "env.paper_total_steps",
    "arch.name", "arch.hidden", "arch.aggregation",
    "algo.name", "algo.total_steps", "algo.num_envs", "algo.num_steps", "algo.learning_rate", "algo.adam_eps",
    "algo.anneal_lr", "algo.gamma", "algo.advantage", "algo.gae_lambda", "algo.nstep", "algo.target_update_every",
    "algo.update_epochs", "algo.num_minibatches", "algo.clip_coef", "algo.clip_vloss", "algo.ent_coef",
    "algo.vf_coef", "algo.max_grad_norm", "algo.norm_adv", "algo.bootstrap_truncation", "algo.advantages_per_epoch",
    "algo.resample_every", "algo.log_every", "algo.log_stdout",
    "experiment.name", "experiment.revision", "seed",
)
"""The schema's keys that every recorded digest covers, frozen: those of the schema when checkpoints first
recorded a digest (4b9dd2e), less the generation-1 incidental ones (an architecture's own keys, a plugin's,
are digested as stored). A config missing one (``experiment.revision``, added at 7d71f87: configs from before
it) digests with the schema's default in its place. A key the schema gains from now on is not listed here, so
it is digested only when it holds something other than its default: adding a key moves no digest of any
store. Never edit this list: every checkpoint and episode file carries a digest that must keep verifying."""


def _canonical(value: Any) -> Any:
    """JSON-ready, with every number as a float: 2 and 2.0 (YAML and dataclass spellings) digest alike."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)):
        return float(value) if math.isfinite(value) else repr(float(value))
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    return str(value)


def schema_defaults() -> dict[str, Any]:
    """The schema's defaults as a nested dict in config.yaml's shape (``TrainConfig``'s own groups: an
    architecture's own config class may add keys, which have no default here); a field without a default is
    left out."""

    def of(cls: type) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                out[f.name] = copy.deepcopy(f.default)
            elif f.default_factory is not dataclasses.MISSING:
                factory = f.default_factory
                out[f.name] = of(factory) if isinstance(factory, type) and dataclasses.is_dataclass(factory) \
                    else factory()
        return out

    return of(TrainConfig)


def with_defaults(config: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of a stored ``config`` with every key the schema has and it lacks added at its default: a key a
    later capcli added (``experiment.revision``) is no change to a run made before it existed. What the config
    holds is kept as it is, keys the schema does not know included."""
    def fill(value: Any, defaults: Any) -> Any:
        if not isinstance(value, Mapping):
            return copy.deepcopy(value)
        out = {k: copy.deepcopy(v) for k, v in value.items()}
        if isinstance(defaults, Mapping):
            for key, default in defaults.items():
                out[key] = fill(out[key], default) if key in out else copy.deepcopy(default)
        return out

    return fill(config, schema_defaults())


@functools.lru_cache(maxsize=1)
def _schema_keys() -> dict[str, Any]:
    """{dotted key: canonical default} of every key of the schema's own groups."""
    out: dict[str, Any] = {}
    for key, value in schema_defaults().items():
        if isinstance(value, dict):
            out.update({f"{key}.{sub}": _canonical(v) for sub, v in value.items()})
        else:
            out[key] = _canonical(value)
    return out


def _get(config: dict[str, Any], path: str) -> tuple[dict[str, Any] | None, str]:
    """(the mapping that holds ``path``'s last part, that part), or (None, ...) when a group is not a mapping."""
    *groups, key = path.split(".")
    holder: Any = config
    for group in groups:
        holder = holder.get(group) if isinstance(holder, dict) else None
    return (holder if isinstance(holder, dict) else None), key


def config_digest(config: Any) -> str:
    """sha256 (hex) of a run's config (a nested dict, as in config.yaml or ``dataclasses.asdict``) without
    its incidental keys and ``experiment.description``; the schema's keys it lacks count at their defaults, and
    keys the schema gained after ``DIGESTED_KEYS`` count only when they hold something else."""
    value = _canonical(config)
    if isinstance(value, dict):
        defaults = _schema_keys()
        for path, default in defaults.items():
            holder, key = _get(value, path)
            if holder is None:
                continue
            if path in DIGESTED_KEYS and key not in holder:
                holder[key] = default  # written before the key existed: what it ran with was the default
            elif path not in DIGESTED_KEYS and key in holder and holder[key] == default:
                del holder[key]  # added after digests were first recorded: at its default, no change
        value = {k: v for k, v in value.items() if k not in INCIDENTAL_KEYS}
        for path in INCIDENTAL_PATHS:
            group, key = path.split(".")
            if isinstance(value.get(group), dict):
                value[group] = {k: v for k, v in value[group].items() if k != key}
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def identity_of(config: Mapping[str, Any], steps: int) -> dict[str, str | int]:
    """The identity a checkpoint of ``config`` after ``steps`` env steps carries (plain str/int values)."""
    return {
        "experiment": str(config["experiment"]["name"]), "env": str(config["env"]["name"]),
        "arch": str(config["arch"]["name"]), "seed": int(config["seed"]), "steps": int(steps),
        "config_sha256": config_digest(config),
    }


def checkpoint_identity(ckpt: Mapping[str, Any]) -> dict[str, Any]:
    """The identity recorded in a loaded checkpoint; derived from its ``config`` and ``counters`` when it was
    written before checkpoints carried one. Raises ``ValueError`` when neither is there."""
    recorded = ckpt.get("identity")
    if isinstance(recorded, Mapping) and all(k in recorded for k in IDENTITY_KEYS):
        return {k: recorded[k] for k in IDENTITY_KEYS}
    try:
        return identity_of(ckpt["config"], int(ckpt["counters"]["steps"]))
    except (KeyError, TypeError, ValueError):
        raise ValueError("it records no run identity (no 'identity', no 'config' and 'counters')") from None


def describe(identity: Mapping[str, Any]) -> str:
    """``experiment/env/arch/seed_k`` (then steps and config digest when known)."""
    text = f"{identity.get('experiment')}/{identity.get('env')}/{identity.get('arch')}/seed_{identity.get('seed')}"
    extra = []
    if isinstance(identity.get("steps"), int):
        extra.append(f"{identity['steps']:,} steps")
    if identity.get("config_sha256"):
        extra.append(f"config {str(identity['config_sha256'])[:12]}")
    return text + (f" ({', '.join(extra)})" if extra else "")


def folder_identity(run: RunDir, config: Any, steps: int | None = None) -> dict[str, Any]:
    """What a checkpoint in ``run`` must say: the folder's layout, the digest of ``config`` (the run's
    config.yaml, or the config it is trained with) and, when given, the steps run.json records."""
    identity: dict[str, Any] = {"experiment": run.experiment, "env": run.env, "arch": run.arch, "seed": run.seed,
                                "config_sha256": config_digest(config)}
    if steps is not None:
        identity["steps"] = steps
    return identity


def checkpoint_mismatch(path: Path, recorded: Mapping[str, Any], expected: Mapping[str, Any]) -> str | None:
    """None when the checkpoint at ``path`` (identity ``recorded``) is the run ``expected``, else one message
    naming both and what to do."""
    differs = [k for k in IDENTITY_KEYS if k in expected and str(recorded.get(k)) != str(expected[k])]
    if not differs:
        return None
    return (f"checkpoint {path} is not this run's: it was made by {describe(recorded)}, but it sits in "
            f"{describe(expected)} (they differ in {', '.join(differs)}); put it back in its own run folder, or "
            "retrain this run with `capcli train --force`")


_DIGESTS: dict[tuple[str, int, int, int], str] = {}


def file_sha256(path: str | Path) -> str | None:
    """sha256 (hex) of a file, or None when it cannot be read; cached per (path, inode, size, mtime)."""
    path = Path(path)
    try:
        st = path.stat()
        key = (str(path), st.st_ino, st.st_size, st.st_mtime_ns)
        if key not in _DIGESTS:
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            if len(_DIGESTS) > 4096:
                _DIGESTS.clear()
            _DIGESTS[key] = h.hexdigest()
        return _DIGESTS[key]
    except OSError:
        return None


def episode_file_problem(run_dir: Path, metadata: Mapping[str, Any]) -> str | None:
    """None when an episode file's metadata (``read_metadata``) names the run folder ``run_dir`` it sits in and
    was made from that run's current ``checkpoints/final.pt``; else one line saying why its episodes are not
    this run's (it reads well after ``"<file>: "``).

    Reasons: the recorded experiment/env/arch/seed are not the folder's (a file copied or moved in); no
    ``checkpoint_sha256`` (written before episode files carried one, so nothing ties it to the model); the run
    has no readable final checkpoint; or the digest is not the final checkpoint's (retrained since, e.g. by
    ``capcli train --force``). Hashes final.pt once per process per version of the file."""
    run = RunDir(Path(run_dir))
    expected = {"experiment": run.experiment, "env": run.env, "arch": run.arch, "seed": str(run.seed)}
    recorded = {k: metadata.get(k) for k in EPISODE_IDENTITY_KEYS}
    differs = [k for k in EPISODE_IDENTITY_KEYS if str(recorded[k]) != expected[k]]
    fix = "re-evaluate this run with `capcli evaluate --force`"
    if differs:
        return (f"its metadata names run {describe(recorded)}, not the folder it is in ({run.name}; they differ in "
                f"{', '.join(differs)}): its episodes are another run's; move it back or {fix}")
    digest = metadata.get("checkpoint_sha256")
    if not isinstance(digest, str) or not digest:
        return ("it records no checkpoint digest (written before episode files carried one), so nothing ties its "
                f"episodes to this run's current model; {fix}")
    current = file_sha256(run.final_checkpoint)
    if current is None:
        return f"its run has no readable final checkpoint ({run.final_checkpoint}); retrain it, then {fix}"
    if digest != current:
        return (f"it was made from checkpoint sha256 {digest[:12]}..., but {run.final_checkpoint} is now "
                f"{current[:12]}... (the run was retrained since, e.g. by `capcli train --force`): its episodes are "
                f"an older model's; {fix}")
    return None
