"""What every ``capcli`` command module shares: one message and exit 2 for a ``UserError``, a clean stop on
SIGTERM or Ctrl-C, comma lists of integers, the command line a run records, and the options that take one of a
fixed set of values.

Those options show their choices in ``--help`` (the metavar), are completed by the shell, and refuse anything else
at parse time in one line that lists them, exit 2. Typer's own ``Literal``/``Enum`` choices refuse in a boxed panel
and cannot take the comma lists of ``--split`` or the ``cuda:<index>`` of ``--device``."""

from __future__ import annotations

import functools
import os
import re
import shlex
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Optional, overload

import typer

from capcli.errors import UserError
from capcli.specs import SPLITS


def _fail(message: str, code: int = 2) -> None:
    """One line on stderr and exit ``code`` (also from inside parsing, before a command runs)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def user_errors(fn):
    """Turn a ``UserError`` raised by the work behind a command into one message and exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except UserError as err:
            _fail(str(err), err.exit_code)

    return wrapper


def stops_cleanly(what: str):
    """SIGTERM (and Ctrl-C) during the command: the work behind it cleans up as it unwinds (``KeyboardInterrupt``
    paths), then one line, ``what`` was left, and exit 143 (130 for Ctrl-C); never a traceback."""

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            from capcli import stopping

            try:
                with stopping.raising():
                    return fn(*args, **kwargs)
            except KeyboardInterrupt as err:
                code = getattr(err, "exit_code", 130)
                how = "stopped by SIGTERM" if code == stopping.EXIT_CODE else "interrupted"
                typer.echo(f"{how}; {what}", err=True)
                raise typer.Exit(code) from None

        return wrapper

    return decorate


@overload
def _csv_ints(text: str, what: str) -> list[int]: ...


@overload
def _csv_ints(text: None, what: str) -> None: ...


@overload
def _csv_ints(text: Optional[str], what: str) -> Optional[list[int]]: ...


def _csv_ints(text: Optional[str], what: str) -> Optional[list[int]]:
    if text is None:
        return None
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise UserError(f"{what} must be comma-separated integers like 3,4,5, got {text!r}") from None
    if not values or any(v <= 0 for v in values):
        raise UserError(f"{what} must be positive integers like 3,4,5, got {text!r}")
    return values


def command_line(words: Sequence[str], options: dict[str, object], command: str = "train") -> str:
    """``capcli COMMAND`` as a shell takes it back: the options given (a flag bare), then the positional words;
    rebuilt from what was parsed, so it reads the same however capcli was started (``python -m capcli``, a test)."""
    parts = ["capcli", command]
    for name, value in options.items():
        if value is True:
            parts.append(name)
        elif value is not None and value is not False:
            parts += [name, str(value)]
    return shlex.join([*parts, *words])


def checked_store(path: Path, what: str = "--store") -> Path:
    """``path`` unless it cannot be written into a UTF-8 file (config.yaml, REPORT.md): a folder whose name is
    not UTF-8 is refused by every command alike, before anything is read or written."""
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        shown = os.fsencode(path).decode("utf-8", "backslashreplace")
        raise UserError(f"{what} {shown} is not valid UTF-8, and capcli records paths in UTF-8 files (config.yaml, "
                        "run.json, REPORT.md); rename the folder to a UTF-8 name") from None
    return path


# --- options with a fixed set of values ----------------------------------------------------

SCENES = ("first", "all", "none")  # capcli.evaluation.options.SCENES, without its imports (a test holds them equal)
CFG_PARTS = ("job", "hydra", "all")
DRAWS = ("gaussian", "resample")  # capcli.report.calibrate.DRAWS (the same test)
DEVICES = ("cpu", "cuda", "cuda:<index>", "auto")
_CUDA_INDEX = re.compile(r"cuda:\d+")


def listed(values: Sequence[str]) -> str:
    return f"{', '.join(values[:-1])} or {values[-1]}" if len(values) > 1 else values[0]


def metavar(values: Sequence[str]) -> str:
    return "<" + "|".join(values) + ">"


def _completer(values: Sequence[str]) -> Callable[[str], list[str]]:
    return lambda incomplete: [v for v in values if v.startswith(incomplete) and "<" not in v]


def one_of(option: str, values: Sequence[str]) -> Callable[[Optional[str]], Optional[str]]:
    def parse(value: Optional[str]) -> Optional[str]:
        if value is not None and value not in values:
            _fail(f"unknown {option} {value!r}; expected {listed(values)}")
        return value

    return parse


def parse_splits(value: str) -> str:
    """``--split`` of evaluate: one split, a comma list of them, or ``all``."""
    names = [s.strip() for s in value.split(",") if s.strip()]
    bad = [s for s in names if s not in SPLITS]
    if value != "all" and (bad or not names):
        shown = bad[0] if bad else value
        _fail(f"unknown split {shown!r} in --split; expected {listed(SPLITS)}, a comma list of them, or all")
    return value


def parse_device(value: str) -> str:
    """``--device``: its form only; whether this machine has that device is checked where it is used."""
    if value not in DEVICES[:2] + DEVICES[3:] and not _CUDA_INDEX.fullmatch(value):
        _fail(f"unknown --device {value!r}; expected {listed(DEVICES)}")
    return value


def choice(option: str, values: Sequence[str], **kwargs: Any) -> Any:
    """A ``typer.Option`` named ``option`` that accepts only ``values``."""
    return typer.Option(kwargs.pop("default"), option, parser=one_of(option, values), metavar=metavar(values),
                        autocompletion=_completer(values), **kwargs)


def split_option(**kwargs: Any) -> Any:
    return typer.Option(..., "--split", parser=parse_splits, metavar=metavar((*SPLITS, "all")),
                        autocompletion=_completer((*SPLITS, "all")), **kwargs)


def device_option(**kwargs: Any) -> Any:
    return typer.Option("cpu", "--device", parser=parse_device, metavar=metavar(DEVICES),
                        autocompletion=_completer(DEVICES), **kwargs)


# --- the plugins a command's help lists -----------------------------------------------------


def option_values(args: Sequence[str], option: str) -> list[str]:
    """The values ``option`` is given in raw command-line ``args`` (``--opt V`` or ``--opt=V``): what a help
    text reads before the command has parsed anything (``--config-dir DIR --help``)."""
    values = []
    for i, arg in enumerate(args):
        if arg == option and i + 1 < len(args):
            values.append(args[i + 1])
        elif arg.startswith(option + "="):
            values.append(arg.split("=", 1)[1])
    return values


def plugin_names(kind: str, config_dirs: Sequence[str] = (), stores: Sequence[str] = ()) -> list[str]:
    """Every arch (``kind`` "archs") or env name there is: capcli's, the installed plugins' (one that does not
    load is said once and left out), those of ``config_dirs``' plugins.yaml and those the runs of ``stores``
    record; for help texts, so nothing here raises."""
    from capcli import registry
    from capcli.store.runs import find_runs

    registry.load_installed()
    for folder in config_dirs:
        try:
            registry.load_config_dir(folder)
        except UserError as err:
            typer.echo(f"warning: {err}", err=True)
    for store in stores:
        for run in find_runs(store) if Path(store).is_dir() else []:
            try:
                registry.load_recorded(run.read_run_json())
            except (UserError, OSError):
                continue
    return list(registry.archs(installed=False) if kind == "archs" else registry.envs(installed=False))


def plugin_versions(store: Path) -> list[str]:
    """``capcli runs``' lines under its table: each plugin code the store's runs were trained with, and how many runs
    each (capcli's own arch and env need none: capcli's revision is in run.json)."""
    from collections import Counter

    from capcli.provenance import code_label
    from capcli.store.runs import find_runs

    counts: Counter[str] = Counter()
    for run in find_runs(store):
        try:
            recorded = run.read_run_json().get("plugins")
        except (UserError, OSError):
            continue
        for entry in recorded.values() if isinstance(recorded, dict) else ():
            if isinstance(entry, dict):
                counts[code_label(entry)] += 1
    return [f"plugin {label}: {n} run{'s' * (n != 1)}" for label, n in sorted(counts.items())]
