"""Specs from the user's own code: installed entry points, or dotted paths beside a ``--config-dir``.

- An installed package declares entry points of group ``capcli.archs`` or ``capcli.envs``, each named like
  the spec it points to: ``ca_attn = my_pkg.specs:CA_ATTN`` (an ``ArchSpec``/``EnvSpec``, a mapping of its
  fields, or a function returning either). ``capcli.registry`` loads one when its name is asked for.
- A ``--config-dir`` folder may hold ``plugins.yaml`` (``archs: [module:attr, ...]``, ``envs: [...]``); the
  folder is put on ``sys.path`` for that run, so a plugin can be one file beside the configs.

Whatever goes wrong is one ``PluginError`` line that names the plugin and the problem, raised before any run
folder exists: a module that does not import, a spec missing a field or of the wrong type, a name that
clashes with capcli's own. (An actor whose output has the wrong shape is caught by ``capcli.policies.probe``
when the run is composed.) Torch-free: importing a plugin's spec module must not need torch either, so its
builder and env class are ``Ref`` paths (docs/extending.md).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from capcli.errors import UserError
from capcli.names import SAFE_NAME
from capcli.specs import ArchSpec, EnvSpec, Inputs, Metric, Scene, Series, resolve

GROUPS = {"archs": "capcli.archs", "envs": "capcli.envs"}
PLUGINS_FILE = "plugins.yaml"


class PluginError(UserError):
    """A plugin that cannot be used: one line naming it and what is wrong."""


def _required(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]


def _from_mapping(cls: type, fields: Mapping[str, Any], where: str) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    missing = [k for k in _required(cls) if k not in fields]
    unknown = sorted(set(fields) - names)
    if missing or unknown:
        parts = ([f"misses field(s) {', '.join(missing)}"] if missing else []) + (
            [f"has unknown field(s) {', '.join(unknown)}"] if unknown else [])
        raise PluginError(f"{where}: the {cls.__name__} {' and '.join(parts)} (fields: {', '.join(sorted(names))})")
    values = dict(fields)
    if cls is ArchSpec and isinstance(values.get("inputs"), str):
        try:
            values["inputs"] = Inputs(values["inputs"])
        except ValueError:
            raise PluginError(f"{where}: inputs={values['inputs']!r} is not one of "
                              f"{', '.join(i.value for i in Inputs)}") from None
    if cls is EnvSpec:
        values["metrics"] = tuple(Metric(**m) if isinstance(m, Mapping) else m for m in values.get("metrics", ()))
        values["by_step"] = tuple(Series(**s) if isinstance(s, Mapping) else s for s in values.get("by_step", ()))
        if isinstance(values.get("scene"), Mapping):
            values["scene"] = Scene(**values["scene"])
        for key in ("capabilities", "variants", "table_columns", "box_metrics", "splits"):
            if isinstance(values.get(key), list):
                values[key] = tuple(values[key])
    return cls(**values)


def check_spec(cls: type[ArchSpec] | type[EnvSpec], obj: Any, where: str, name: str | None = None) -> Any:
    """``obj`` as a checked ``cls`` (``ArchSpec`` or ``EnvSpec``); ``PluginError`` naming ``where`` otherwise.
    ``name``: the name it was asked for (an entry point's), which it must carry."""
    if callable(obj) and not isinstance(obj, (type, ArchSpec, EnvSpec)):
        try:
            obj = obj()
        except Exception as err:
            raise PluginError(f"{where}: calling it to get its spec failed ({type(err).__name__}: {err})") from None
    if isinstance(obj, Mapping):
        obj = _from_mapping(cls, obj, where)
    if not isinstance(obj, cls):
        raise PluginError(f"{where}: it is a {type(obj).__name__}, not a capcli.specs.{cls.__name__}")
    problems = []
    if not isinstance(obj.name, str) or not SAFE_NAME.fullmatch(obj.name) or ".." in obj.name:
        problems.append(f"name {obj.name!r} cannot name a store folder (letters, digits and _ . - only)")
    elif name is not None and obj.name != name:
        problems.append(f"its entry point is named {name!r} but the spec is named {obj.name!r}; name them alike")
    if isinstance(obj, ArchSpec):
        if not isinstance(obj.inputs, Inputs):
            problems.append(f"inputs is {obj.inputs!r}, not a capcli.specs.Inputs")
        if obj.builder is None:
            problems.append("builder is missing")
    else:
        if not obj.capabilities or not all(isinstance(c, str) for c in obj.capabilities):
            problems.append("capabilities must name at least one capability dim")
        if not isinstance(obj.episode_steps, int) or obj.episode_steps < 1:
            problems.append(f"episode_steps must be an int >= 1, got {obj.episode_steps!r}")
        if not obj.variants:
            problems.append("variants must hold at least one reward rule")
        elif obj.default_variant is not None and obj.default_variant not in obj.variants:
            problems.append(f"default_variant {obj.default_variant!r} is not one of its variants "
                            f"({', '.join(obj.variants)})")
        for key in ("env_class", "pool", "new_robots"):
            if getattr(obj, key) is None:
                problems.append(f"{key} is missing")
    if problems:
        raise PluginError(f"{where}: {'; '.join(problems)}")
    return obj


def _version(module: str) -> str:
    """The installed distribution version of ``module``'s top package, or its ``__version__``, or ''."""
    from importlib import metadata

    top = module.split(".")[0]
    try:
        for dist in metadata.packages_distributions().get(top, []):
            return metadata.version(dist)
    except Exception:
        pass
    return str(getattr(sys.modules.get(top), "__version__", "") or "")


def entry_points(kind: str) -> list[Any]:
    from importlib import metadata

    return list(metadata.entry_points(group=GROUPS[kind]))


def load_entry_point(kind: str, ep: Any) -> Any:
    """The checked spec an entry point names (``PluginError`` if it does not import or is not a spec)."""
    cls = ArchSpec if kind == "archs" else EnvSpec
    dist = getattr(ep, "dist", None)
    version = str(getattr(dist, "version", "") or "")
    where = f"plugin {GROUPS[kind]} {ep.name!r} ({ep.value}" + (f", {dist.name} {version}" if dist else "") + ")"
    try:
        obj = ep.load()
    except Exception as err:
        raise PluginError(f"{where}: it does not import ({type(err).__name__}: {err})") from None
    spec = check_spec(cls, obj, where, name=ep.name)
    module = ep.value.split(":")[0].strip()
    return dataclasses.replace(spec, source=module, version=version or _version(module))


def load_dotted(kind: str, path: str, base: Path | None = None) -> Any:
    """The checked spec at dotted ``path`` (``module:attr``), with ``base`` put on ``sys.path`` first."""
    cls = ArchSpec if kind == "archs" else EnvSpec
    where = f"plugin {path!r}" + (f" (from {base / PLUGINS_FILE})" if base else "")
    if base is not None and str(base) not in sys.path:
        sys.path.insert(0, str(base))
    try:
        obj = resolve(path)
    except Exception as err:
        raise PluginError(f"{where}: it does not import ({type(err).__name__}: {err})") from None
    spec = check_spec(cls, obj, where)
    module = path.split(":")[0]
    return dataclasses.replace(spec, source=module, version=_version(module))


def file_plugins(config_dir: Path) -> dict[str, list[str]]:
    """The dotted paths a config folder's ``plugins.yaml`` lists, per kind ({} when there is none)."""
    import yaml

    file = Path(config_dir) / PLUGINS_FILE
    if not file.is_file():
        return {}
    try:
        data = yaml.safe_load(file.read_text()) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise PluginError(f"{file}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(data, dict) or set(data) - set(GROUPS) or not all(
            isinstance(v, list) and all(isinstance(p, str) for p in v) for v in data.values()):
        raise PluginError(f"{file}: must map archs and/or envs to lists of 'module:attr' paths")
    return {k: list(v) for k, v in data.items()}
