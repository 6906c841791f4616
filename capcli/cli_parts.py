"""What every ``capcli`` command module shares: one message and exit 2 for a ``UserError``, a clean stop on
SIGTERM or Ctrl-C, and comma lists of integers."""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Optional, overload

import typer

from capcli.errors import UserError


def _fail(message: str, code: int = 2) -> None:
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
