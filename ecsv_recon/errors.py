"""Exceptions for errors the user can fix (bad input, bad config, unwritable output).

Anything raised as :class:`UserError` is shown by the CLI as one line, exit code 2,
with no traceback, and so is a :class:`PermissionError` that names a path (a file or folder
the user may not read or write; ``--debug`` shows its traceback). Every other exception is a
bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """An error caused by the input or the environment, explained in one line."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else None
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class InputError(UserError):
    """A sequence, calibration, pose or image file that cannot be used as it is."""


class ConfigError(UserError):
    """A config file or override with an unknown key or a value of the wrong type."""


class OutputError(UserError):
    """An output location that cannot be written (permissions, full disk, old run dir)."""


def as_user_error(exc: BaseException) -> UserError | None:
    """``exc`` as the one-line error the user can fix, or None for a bug: a :class:`UserError`
    itself, or a :class:`PermissionError` that names a path (a file or folder the user may not
    read or write: a ``chmod``, another user's files); one without a path is a bug."""
    if isinstance(exc, UserError):
        return exc
    if isinstance(exc, PermissionError) and exc.filename is not None:
        other = f" (and {exc.filename2})" if exc.filename2 else ""
        return UserError(f"{exc.strerror or 'permission denied'}{other}: check the owner and mode of the file or "
                         "folder (--debug for the traceback)", exc.filename)
    return None
