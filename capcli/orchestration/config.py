"""Hydra composition of ``conf/`` against the typed schema in ``capcli.schema``.

The schema is registered in Hydra's ConfigStore as ``capcli_schema`` (the first entry of
``conf/config.yaml``'s defaults), so every composed config is type-checked and closed. Every
architecture and env of the registry that has no YAML option is a ConfigStore option of its group
(``arch=ca_attn`` for a plugin's arch, typed by its own config class), and the plugins a
``--config-dir``'s ``plugins.yaml`` names are registered before anything is composed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from capcli.errors import UserError
from capcli.schema import TrainConfig

SCHEMA_NAME = "capcli_schema"
GROUPS = ("env", "arch", "algo", "experiment")


def register_schema() -> None:
    ConfigStore.instance().store(name=SCHEMA_NAME, node=TrainConfig)


register_schema()


def register_plugin_options(overrides: Sequence[str] = ()) -> None:
    """Register the plugins of the ``--config-dir`` folders in ``overrides`` and those an ``arch=``/``env=``
    override names, then make every registered arch and env without a YAML option a ConfigStore option of
    its group: ``arch=NAME`` is then the spec's config class with its defaults, ``env=NAME`` the env's
    ``EnvConfig`` with its first variant. ``PluginError`` (one line) for a plugin that cannot be used."""
    from capcli import registry
    from capcli.schema import EnvConfig, arch_config_class

    for folder in _user_dirs(overrides):
        registry.load_config_dir(folder)
    for override in overrides:
        key, sep, value = override.partition("=")
        if sep and key.lstrip("+~") in ("arch", "env", "arch.name", "env.name"):
            for name in value.split(","):
                name = name.strip()
                if not name or name in group_options(key.lstrip("+~").split(".")[0], _user_dirs(overrides)):
                    continue
                find = registry.find_arch if key.lstrip("+~").startswith("arch") else registry.find_env
                find(name)  # loads the installed plugin of that name, if any
    store = ConfigStore.instance()
    own = {g: set(group_options(g)) for g in ("arch", "env")}
    for name in registry.archs(installed=False):
        if name not in own["arch"]:
            store.store(group="arch", name=name, node=arch_config_class(name)(name=name))
    for name, spec in registry.envs(installed=False).items():
        if name not in own["env"]:
            store.store(group="env", name=name, node=EnvConfig(name=name, variant=spec.variants[0]))


def conf_dir() -> Path:
    """capcli's own config tree: ``capcli/conf/`` inside an installed wheel (package data, copied there from
    the top-level ``conf/`` by setup.py's build step), else ``conf/`` beside the package (a source checkout
    or an editable install)."""
    from importlib.resources import files

    candidates = [Path(str(files("capcli") / "conf")), Path(__file__).resolve().parents[2] / "conf"]
    for path in candidates:
        if (path / "config.yaml").is_file():
            return path
    raise UserError(
        f"capcli's config tree was not found (looked in {candidates[0]} and {candidates[1]}); "
        "reinstall capcli (pip install . or the wheel)"
    )


def group_options(group: str, user_dirs: Sequence[Path] = ()) -> list[str]:
    """A group's options: capcli's own and those of the user's config folders (``--config-dir``)."""
    return sorted({p.stem for d in (conf_dir(), *user_dirs) for p in (Path(d) / group).glob("*.yaml")})


SEARCHPATH_KEY = "hydra.searchpath"


def user_config_override(config_dir: str | Path) -> str:
    """The Hydra override that adds a user's config folder (``capcli train --config-dir DIR``).

    The folder holds group options beside capcli's (``experiment/*.yaml``, ``env/``, ``arch/``,
    ``algo/``), composed and validated the same way. It is checked first, so a missing folder, a
    broken YAML file (or one too large, or an alias bomb: ``stored_yaml``) or an option named like one
    of capcli's own is one message naming the file.
    """
    from capcli.store.stored_yaml import load_yaml

    path = Path(config_dir).expanduser()
    if not path.is_dir():
        what = "is a file" if path.exists() else "does not exist"
        raise UserError(f"--config-dir {config_dir} {what}; give a folder holding experiment/*.yaml (or env/, "
                        "arch/, algo/ options)")
    path = path.resolve()
    own = conf_dir()
    for file in sorted(path.rglob("*.yaml")):
        load_yaml(file, "fix it, or move it out of the folder")  # Hydra would hang on an alias bomb
        relative = file.relative_to(path)
        if relative.parts[0] in GROUPS and (own / relative).is_file():
            raise UserError(f"{file}: {relative.parts[0]}={file.stem} is one of capcli's own options, and capcli's "
                            "would win; give yours another name")
    return f"{SEARCHPATH_KEY}=[file://{path}]"


def _user_dirs(overrides: Sequence[str]) -> list[Path]:
    """The folders a ``hydra.searchpath=[file://...]`` override adds (for the error message's options)."""
    dirs = []
    for override in overrides:
        key, sep, value = override.partition("=")
        if sep and key.lstrip("+") == SEARCHPATH_KEY:
            entries = [v.replace("\\", "").strip(" '\"") for v in value.strip("[]").split(",")]  # un-escape
            dirs += [Path(v[len("file://"):]) for v in entries if v.startswith("file://")]
    return dirs


def to_train_config(cfg: DictConfig | dict[str, Any]) -> TrainConfig:
    """A composed (or loaded) config as the typed ``TrainConfig``; the ``hydra`` node is dropped. The ``arch``
    node is typed by its architecture's config class (``capcli.schema.arch_config_class``), so an
    architecture's own hyper-parameters are checked too; ``ValueError`` for an unknown architecture."""
    from capcli import registry
    from capcli.schema import ArchConfig, arch_config_class

    node = OmegaConf.create(cfg) if not isinstance(cfg, DictConfig) else cfg
    node = OmegaConf.masked_copy(node, [str(k) for k in node.keys() if k != "hydra"])
    name = OmegaConf.select(node, "arch.name", default=None)
    schema = OmegaConf.structured(TrainConfig)
    if isinstance(name, str) and registry.find_arch(name) is not None:  # else __post_init__ names the problem
        cls = arch_config_class(name)
        if cls is not ArchConfig:  # the class's defaults under the node's values; capcli's own keep the schema
            schema.arch = OmegaConf.structured(cls(name=name))
    merged = OmegaConf.merge(schema, node)
    return OmegaConf.to_object(merged)  # type: ignore[return-value]


def compose(overrides: Sequence[str] = ()) -> TrainConfig:
    """Compose one config (no sweeps) — for Python use and tests; the CLI goes through Hydra's launchers."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    register_plugin_options(overrides)
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = hydra_compose(config_name="config", overrides=list(overrides))
    except (HydraException, OmegaConfBaseException) as err:
        raise UserError(describe_config_error(err, _user_dirs(overrides))) from None
    return checked_train_config(cfg)


def checked_train_config(cfg: DictConfig | dict[str, Any]) -> TrainConfig:
    """``to_train_config``, with the schema's value checks (``__post_init__``) as a ``UserError``."""
    try:
        return to_train_config(cfg)
    except ValueError as err:
        raise UserError(f"bad configuration: {err}") from None


def describe_config_error(err: BaseException, user_dirs: Sequence[Path] = ()) -> str:
    """One paragraph: Hydra's own message and its cause (they name the key), plus the valid options."""
    parts: list[str] = []
    seen: BaseException | None = err
    while seen is not None:
        for line in str(seen).splitlines():
            line = line.strip()
            if (
                not line
                or "$VALUE" in line
                or line.startswith("invalid literal")
                or line.startswith(("full_key", "object_type", "reference_type", "Config search path", "provider="))
            ):
                continue
            if line.startswith("To append to your config use"):
                line = "there is no such key."
            if line not in parts:
                parts.append(line)
        seen = seen.__cause__ or seen.__context__
    from capcli import registry

    plugin = {"arch": list(registry.archs(installed=False)), "env": list(registry.envs(installed=False))}
    hints = "; ".join(f"{g}: {', '.join(sorted(set(group_options(g, user_dirs)) | set(plugin.get(g, []))))}"
                      for g in GROUPS)
    return (
        f"bad configuration: {' '.join(parts)}\n"
        f"valid group options: {hints}. Keys and types: capcli/schema.py; "
        "show the composed config with `capcli train --cfg job`."
    )
