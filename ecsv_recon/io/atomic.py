"""Atomic file writes: write to a temporary name in the same folder, fsync, rename.

A crash or Ctrl-C leaves either the old complete file or none, never a half-written one
under the final name. The file gets the mode a plain ``open`` would give it (``0666`` less
the process's umask), not the ``0600`` of the temporary file. Errors such as a full disk or missing permissions become
:class:`~ecsv_recon.errors.OutputError` naming the file.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from ..errors import OutputError


def _process_umask() -> int:
    """The umask, read once at import (``os.umask`` sets it to read it: not safe to do later,
    while other threads create files)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_process_umask()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    The temporary name keeps the suffix so that libraries choosing a format from the
    extension (OpenCV, Open3D) still work.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise as_output_error(exc, path) from None
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if not tmp_path.exists():
            raise OutputError("writer produced no file", path)
        _fsync_file(tmp_path)
        os.chmod(tmp_path, _FILE_MODE)
        os.replace(tmp_path, path)
    except OSError as exc:
        raise as_output_error(exc, path) from None
    except RuntimeError:  # torch.save reports a full disk as "unexpected pos" / "failed writing"
        if _disk_full(path.parent):
            raise as_output_error(OSError(errno.ENOSPC, "no space left on device"), path) from None
        raise
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file for writing (``"w"`` or ``"wb"``) that replaces ``path`` on success."""
    with atomic_path(path) as tmp:
        try:
            with open(tmp, mode) as fh:
                yield fh
                fh.flush()
        except OSError as exc:
            raise as_output_error(exc, Path(path)) from None


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_open(path, "w") as fh:
        fh.write(text)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _disk_full(folder: Path, margin: int = 1 << 20) -> bool:
    """True when the file system of ``folder`` has less than ``margin`` bytes free."""
    try:
        return shutil.disk_usage(folder).free < margin
    except OSError:
        return False


def as_output_error(exc: OSError, path: Path) -> OutputError:
    """The one-line :class:`OutputError` for a failed write of ``path`` (full disk, no permission, ...)."""
    if exc.errno == errno.ENOSPC:
        return OutputError("no space left on device; earlier outputs are intact", path)
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError("output location is not writable", path)
    return OutputError(f"cannot write ({exc.strerror or exc})", path)
