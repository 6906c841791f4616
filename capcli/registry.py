"""The one registry of architectures and environments: capcli's own specs, then the plugins'.

Adding an arch or an env to capcli itself is its module (the actor or the simulator) plus one entry in
``BUILTIN_ARCHS`` or ``BUILTIN_ENVS`` below. A plugin registers specs from its own code (``capcli.plugins``:
entry points of groups ``capcli.archs`` / ``capcli.envs``, or dotted paths in a ``--config-dir``'s
``plugins.yaml``); its names may not clash with capcli's. Everything that asks "which archs or envs are
there, and what are they" asks here: ``capcli.study`` (the built-in vocabulary), the schema's checks at
composition, the policies and envs, the report, replay. Torch-free (``capcli.specs``): the light commands
read it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

from capcli import plugins
from capcli.specs import ArchSpec, EnvSpec, Inputs, Metric, Scene, Series

# Okabe-Ito colours (colour-blind safe): warm for ID baselines, cool for capability-aware ones.
BUILTIN_ARCHS: tuple[ArchSpec, ...] = (
    ArchSpec("id_mlp", "ID(MLP)", "#E69F00", Inputs.ID, False, "capcli.policies.mlp:build_id_mlp",
             "ID(MLP): own obs + one-hot pool id"),
    ArchSpec("id_gnn", "ID(GNN)", "#D55E00", Inputs.ID, True, "capcli.policies.gnn:build_id_gnn",
             "ID(GNN): one-hot pool id communicated"),
    ArchSpec("ca_mlp", "CA(MLP)", "#56B4E9", Inputs.CAPABILITY, False, "capcli.policies.mlp:build_ca_mlp",
             "CA(MLP): own obs + capability"),
    ArchSpec("ca_gnn", "CA(GNN)", "#009E73", Inputs.CAPABILITY, True, "capcli.policies.gnn:build_ca_gnn",
             "CA(GNN): capability only at the head"),
    ArchSpec("ca_cc_gnn", "CA+CC(GNN)", "#0072B2", Inputs.CAPABILITY_COMM, True,
             "capcli.policies.gnn:build_ca_cc_gnn", "CA+CC(GNN): capability communicated"),
)
"""capcli's architectures, in the study's order (ID baselines first)."""

HSN = EnvSpec(
    name="hsn", title="HSN", capabilities=("sensing radius",), episode_steps=81,
    env_class="capcli.envs.hsn:HSNEnv", pool="capcli.envs.teams:HSN_POOL",
    new_robots="capcli.envs.teams:hsn_new_robots",
    new_robots_text="radius ~ U(0.2, 0.6)", variants=("paper", "reference"), paper_total_steps=20_000_000,
    metrics=(
        Metric("overlap", "pairwise overlap", False),
        Metric("connected_final", "% fully connected (last step)", True, 100.0),
        Metric("connected_frac", "fraction of steps connected", True),
        Metric("violations", "violations", False),
        Metric("collisions", "collisions", False),
        Metric("boundary_violations", "boundary violations", False),
    ),
    table_columns=("return", "overlap", "connected_final", "connected_frac", "violations"),
    by_step=(Series("connected_by_step", "% fully connected"),),
    box_metrics=("return", "overlap"),
    summary="capcli.envs.summary:hsn_columns", geometry="capcli.envs.world:hsn_geometry",
    scene=Scene(disc_capability=0, label_names=("r",)),
)
"""Heterogeneous sensor network (MARBLER / Robotarium): capcli/envs/hsn.py."""

HMT = EnvSpec(
    name="hmt", title="HMT", capabilities=("lumber capacity", "concrete capacity"), episode_steps=100,
    env_class="capcli.envs.hmt:HMTEnv", pool="capcli.envs.teams:HMT_POOL",
    new_robots="capcli.envs.teams:hmt_new_robots",
    new_robots_text="lumber ~ U(0, 1), concrete = 1 - lumber", variants=("paper", "reference", "per_unit"),
    paper_total_steps=40_000_000,
    metrics=(
        Metric("steps_to_quota", "steps to meet quota", False),
        Metric("quota_met", "% quota met", True, 100.0),
        Metric("surplus", "surplus delivered", False),
    ),
    table_columns=("return", "steps", "quota_met", "surplus"),
    # Remaining quota is a fraction of the quota (negative = over-provision), as envs/hmt.py reports it.
    by_step=(
        Series("quota_met_by_step", "% episodes with quota met"),
        Series("lumber_remaining_by_step", "% lumber quota remaining", percent_of_episodes=False),
        Series("concrete_remaining_by_step", "% concrete quota remaining", percent_of_episodes=False),
    ),
    box_metrics=("return", "steps"),
    summary="capcli.envs.summary:hmt_columns", geometry="capcli.envs.world:hmt_geometry",
    scene=Scene(load_colours=True, label_names=("L", "C")),
)
"""Heterogeneous material transport (MPE): capcli/envs/hmt.py."""

BUILTIN_ENVS: tuple[EnvSpec, ...] = (HSN, HMT)

_ARCHS: dict[str, ArchSpec] = {s.name: s for s in BUILTIN_ARCHS}
_ENVS: dict[str, EnvSpec] = {s.name: s for s in BUILTIN_ENVS}


def builtin_arch_names() -> tuple[str, ...]:
    return tuple(s.name for s in BUILTIN_ARCHS)


def builtin_env_names() -> tuple[str, ...]:
    return tuple(s.name for s in BUILTIN_ENVS)


_LOADED: set[tuple[str, str | None]] = set()
_BROKEN: dict[tuple[str, str], plugins.PluginError] = {}
"""Installed plugins that did not load when every one was listed: each is said once (``_warn``) and skipped, so a
command that does not use it goes on; asking for it by name raises its error."""


def _plugins(kind: str, name: str | None) -> None:
    """Register the installed plugins of ``kind`` (just those named ``name``, when given), once each. Asked for
    by name, a broken plugin raises its ``PluginError``; listed (``name`` None), it is said once and skipped."""
    if (kind, name) in _LOADED or (kind, None) in _LOADED:
        if name is not None and (kind, name) in _BROKEN:
            raise _BROKEN[(kind, name)]
        return
    for ep in plugins.entry_points(kind):
        if (name is None or ep.name == name) and not _is_registered(kind, ep):
            try:
                register(kind, plugins.load_entry_point(kind, ep))
                _BROKEN.pop((kind, ep.name), None)
            except plugins.PluginError as err:
                if name is not None:
                    raise
                if (kind, ep.name) not in _BROKEN:
                    _BROKEN[(kind, ep.name)] = err
                    _warn(err)
    _LOADED.add((kind, name))  # only once every one loaded: a broken plugin says so every time it is asked for


def _warn(err: plugins.PluginError) -> None:
    import sys

    print(f"warning: {err} (skipped: commands that do not use it go on)", file=sys.stderr)


def load_installed() -> None:
    """Register every installed plugin that loads (those that do not are said once and skipped): what the options
    of ``train``'s help, Hydra's "Available options" and the valid group options list."""
    _plugins("archs", None)
    _plugins("envs", None)


def broken() -> dict[tuple[str, str], str]:
    """The installed plugins that did not load so far: (kind, name) -> the one-line reason."""
    return {key: str(err) for key, err in _BROKEN.items()}


def _is_registered(kind: str, ep: object) -> bool:
    spec = (_ARCHS if kind == "archs" else _ENVS).get(getattr(ep, "name", ""))
    return spec is not None and spec.source != "capcli" and spec.source == str(getattr(ep, "value", "")).split(":")[0]


RESERVED_ENV_NAMES = ("report", "search", "mlflow")
"""The folders capcli writes into ``STORE/<experiment>/`` itself (the report, a search, MLflow's store), where
each env has its folder too: no env may take one of these names (issue 29 §2)."""


def register(kind: str, spec: ArchSpec | EnvSpec) -> None:
    """Add a plugin's checked spec; ``PluginError`` when its name is capcli's own or another plugin's."""
    table: dict = _ARCHS if kind == "archs" else _ENVS
    own = builtin_arch_names() if kind == "archs" else builtin_env_names()
    what = "architecture" if kind == "archs" else "env"
    if spec.name in own:
        raise plugins.PluginError(f"plugin {spec.source}: its {what} {spec.name!r} clashes with capcli's own "
                                  f"{what} {spec.name!r}; give it another name")
    if kind == "envs" and spec.name in RESERVED_ENV_NAMES:  # an env's folder sits beside these, and is lost
        raise plugins.PluginError(f"plugin {spec.source}: its env {spec.name!r} would name a folder that capcli "
                                  f"itself uses in an experiment folder ({', '.join(RESERVED_ENV_NAMES)} are "
                                  "reserved); give it another name")
    old = table.get(spec.name)
    if old is not None and old.source != spec.source:
        raise plugins.PluginError(f"plugin {spec.source}: its {what} {spec.name!r} clashes with the one from "
                                  f"{old.source}; give one of them another name")
    table[spec.name] = spec


def register_arch(spec: ArchSpec | object, source: str = "user code") -> ArchSpec:
    """Register an architecture from Python (a script or a test); checked like a plugin's."""
    checked = plugins.check_spec(ArchSpec, spec, f"architecture from {source}")
    checked = replace(checked, source=source) if checked.source == "capcli" else checked
    register("archs", checked)
    return checked


def register_env(spec: EnvSpec | object, source: str = "user code") -> EnvSpec:
    checked = plugins.check_spec(EnvSpec, spec, f"env from {source}")
    checked = replace(checked, source=source) if checked.source == "capcli" else checked
    register("envs", checked)
    return checked


def load_config_dir(config_dir: str | Path) -> list[ArchSpec | EnvSpec]:
    """Register the specs a ``--config-dir``'s ``plugins.yaml`` names (the folder goes on ``sys.path``)."""
    base = Path(config_dir).resolve()
    loaded = []
    for kind, paths in plugins.file_plugins(base).items():
        for path in paths:
            spec = plugins.load_dotted(kind, path, base)
            register(kind, spec)
            _FILE_PLUGINS[(kind, spec.name)] = {"path": path, "dir": str(base)}
            loaded.append(spec)
    return loaded


_FILE_PLUGINS: dict[tuple[str, str], dict[str, str]] = {}
"""How each plugin from a config folder was loaded (its dotted path and folder), for run.json."""


def provenance(env: str, arch: str) -> dict[str, dict[str, str]]:
    """run.json's ``plugins``: for a plugin's env and arch, its name, module, version, the digest of its source
    (``provenance.source_digest``: what a re-run compares, as capcli's revision) and (a file plugin) the dotted
    path and folder it was loaded from; {} for capcli's own."""
    from capcli.provenance import source_digest

    out = {}
    for kind, spec in (("envs", get_env(env)), ("archs", get_arch(arch))):
        if spec.source != "capcli":
            out[kind] = {"name": spec.name, "module": spec.source, "version": spec.version,
                         "source_sha256": source_digest(spec), **_FILE_PLUGINS.get((kind, spec.name), {})}
    return out


def load_recorded(record: Mapping[str, object]) -> None:
    """Re-register the plugins a run.json records (``plugins``), so evaluate and replay find a plugin that is a
    file beside a config folder; an installed plugin's entry point is found without this. Never raises:
    a plugin that cannot be found again is reported where its name is looked up."""
    recorded = record.get("plugins")
    for kind, entry in recorded.items() if isinstance(recorded, Mapping) else ():
        if kind not in ("archs", "envs") or not isinstance(entry, Mapping):
            continue
        path, base = entry.get("path"), entry.get("dir")
        name = str(entry.get("name", ""))
        if name in (_ARCHS if kind == "archs" else _ENVS) or not isinstance(path, str):
            continue
        try:
            register(kind, plugins.load_dotted(kind, path, Path(str(base)) if base else None))
        except plugins.PluginError:
            continue


def get_arch(name: str) -> ArchSpec:
    """The spec of architecture ``name``; ``ValueError`` naming the known ones when there is none."""
    if name not in _ARCHS:
        _plugins("archs", name)  # a broken installed plugin of that name raises its own error here
    if name not in _ARCHS:
        raise ValueError(f"unknown architecture {name!r}; valid: {', '.join(_ARCHS)}")
    return _ARCHS[name]


def get_env(name: str) -> EnvSpec:
    """The spec of env ``name``; ``ValueError`` naming the known ones when there is none."""
    if name not in _ENVS:
        _plugins("envs", name)
    if name not in _ENVS:
        raise ValueError(f"unknown env {name!r}; expected one of {', '.join(_ENVS)}")
    return _ENVS[name]


def find_arch(name: str) -> ArchSpec | None:
    try:
        return get_arch(name)
    except ValueError:
        return None


def find_env(name: str) -> EnvSpec | None:
    try:
        return get_env(name)
    except ValueError:
        return None


def archs(installed: bool = True) -> dict[str, ArchSpec]:
    """Every architecture known now: capcli's, those registered so far, and (``installed``) every installed
    plugin's."""
    if installed:
        _plugins("archs", None)
    return dict(_ARCHS)


def envs(installed: bool = True) -> dict[str, EnvSpec]:
    if installed:
        _plugins("envs", None)
    return dict(_ENVS)


def add_arch(spec: ArchSpec) -> None:
    """Put a checked spec in the registry (``capcli.plugins.register_arch`` checks it first)."""
    _ARCHS[spec.name] = spec


def add_env(spec: EnvSpec) -> None:
    _ENVS[spec.name] = spec


def remove(kind: str, name: str) -> None:
    """Drop a plugin's spec (tests); capcli's own cannot be removed."""
    table = _ARCHS if kind == "archs" else _ENVS
    if name in (builtin_arch_names() if kind == "archs" else builtin_env_names()):
        raise ValueError(f"{name!r} is one of capcli's own {kind}")
    table.pop(name, None)
