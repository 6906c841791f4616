"""Errors that are the user's to fix: the CLI prints their message and exits non-zero, no traceback."""


class UserError(Exception):
    """Bad input or a state of the store the user must resolve. The message says what and how."""

    exit_code: int = 2
