"""Reading small text input files (calibration, rig, times, poses) with clear errors."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``.

    Raises:
        InputError: the file cannot be read or is not UTF-8 text (a binary file, say),
            naming the file.
    """
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{what} is not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r})",
                         path) from None
    except OSError as exc:
        raise InputError(f"cannot read the {what} ({exc.strerror or exc})", path) from None
