"""Reading YAML that capcli did not just write itself (a run's config.yaml, a ``--config-dir`` option): bounded.

Such a file may come from anywhere: a copied store, a hand edit, someone else's folder. YAML lets a
1 KB file expand without limit (anchors of aliases of aliases, the "billion laughs"), and OmegaConf
then copies every expanded node: an alias bomb in a config.yaml hung ``report`` and ``evaluate``,
and a 58 MB one hung ``report`` for minutes. So every such file goes through ``load_yaml``: at
most ``MAX_BYTES`` are read, its parse events are checked first (at most ``MAX_ALIASES`` aliases,
which capcli never writes, and ``MAX_DEPTH`` levels), and the built document is counted, up to
``MAX_NODES`` with aliases expanded, before anything walks it.
Parsing is OmegaConf's own (its float rule, duplicate keys refused), so values read as before.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from capcli.errors import UserError

MAX_BYTES = 1 << 20
"""1 MiB; a config.yaml that capcli writes is about 2 KB."""
MAX_ALIASES = 16
MAX_DEPTH = 32
"""Lists and mappings nested in one another (capcli's config: 2)."""
MAX_NODES = 20_000
"""Scalars, lists and mappings after aliases are expanded (capcli's config has about 80)."""


class StoredYamlError(UserError):
    """A YAML file that cannot be used; ``problem`` says why as a phrase whose subject is the file."""

    def __init__(self, path: Path, problem: str, fix: str) -> None:
        super().__init__(f"{path} {problem}; {fix}")
        self.path, self.problem = path, problem


def _loader() -> type:
    """OmegaConf's loader (its float rule, duplicate keys refused), on libyaml's parser where there is one: a
    1 MB file then parses in well under a second."""
    import yaml
    from omegaconf._utils import get_yaml_loader

    base = get_yaml_loader()
    if not getattr(yaml, "__with_libyaml__", False):
        return base

    from yaml.cyaml import CParser

    class Fast(CParser, base):  # type: ignore[misc, valid-type]
        def __init__(self, stream: str) -> None:
            CParser.__init__(self, stream)
            yaml.constructor.SafeConstructor.__init__(self)
            yaml.resolver.Resolver.__init__(self)

    return Fast


def _check_events(text: str, loader: type) -> str:
    """'' or what makes the document unsafe to build: too many aliases or values, or too deep (the composer
    recurses). Read from the parser's events, before any node is built."""
    import yaml

    aliases = depth = nodes = 0
    for event in yaml.parse(text, Loader=loader):
        nodes += isinstance(event, yaml.NodeEvent)
        if nodes > MAX_NODES:
            return f"holds more than {MAX_NODES:,} values, which no config does"
        if isinstance(event, yaml.AliasEvent):
            aliases += 1
            if aliases > MAX_ALIASES:
                return f"uses more than {MAX_ALIASES} YAML aliases (*name), as an alias bomb does (capcli writes none)"
        elif isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                return f"nests lists or mappings more than {MAX_DEPTH} deep, which no config does"
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1
    return ""


def _expanded_size(data: Any, limit: int) -> int:
    """Nodes of ``data`` with every alias expanded, counted up to ``limit + 1`` (a loop of aliases stops
    there too)."""
    count, stack = 0, [data]
    while stack and count <= limit:
        node = stack.pop()
        count += 1
        if isinstance(node, dict):
            stack += node.keys()
            stack += node.values()
        elif isinstance(node, list):
            stack += node
    return count


def load_yaml(path: str | Path, fix: str) -> Any:
    """The document in ``path`` (None when it is empty), or ``StoredYamlError`` naming the file, what is wrong
    and ``fix`` (what to do about it)."""
    import yaml

    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_BYTES + 1)
    except OSError as err:
        raise StoredYamlError(path, f"cannot be read ({err.strerror or err})", fix) from None
    if len(raw) > MAX_BYTES:
        raise StoredYamlError(path, f"is over {MAX_BYTES:,} bytes, the limit for a config capcli reads "
                              "(capcli writes about 2 KB)", fix)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise StoredYamlError(path, f"is not UTF-8 text (byte {err.start})", fix) from None
    loader = _loader()
    try:
        if problem := _check_events(text, loader):
            raise StoredYamlError(path, problem, fix)
        data = yaml.load(text, Loader=loader)  # a safe loader: OmegaConf's, built on SafeConstructor
    except yaml.YAMLError as err:
        where = getattr(err, "problem_mark", None)
        at = f" (line {where.line + 1}, column {where.column + 1})" if where is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise StoredYamlError(path, f"is not valid YAML{at}: {problem}", fix) from None
    if _expanded_size(data, MAX_NODES) > MAX_NODES:
        raise StoredYamlError(path, f"expands to more than {MAX_NODES:,} values through its aliases, as an alias "
                              "bomb does", fix)
    return data


def load_mapping(path: str | Path, fix: str) -> dict[str, Any]:
    """``load_yaml``, refusing a file that is empty or holds anything but a mapping of settings."""
    data = load_yaml(path, fix)
    if data is None or data == {}:
        raise StoredYamlError(Path(path), "is empty", fix)
    if not isinstance(data, dict):
        kind = "a list" if isinstance(data, list) else f"the single value {str(data)[:40]!r}"
        raise StoredYamlError(Path(path), f"holds {kind}, not a mapping of settings", fix)
    return data
