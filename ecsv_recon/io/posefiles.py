"""Reading and writing pose rows in the KITTI format (12 numbers: row-major 3x4 ``T_wc``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import orthonormalize, rotation_error
from .atomic import atomic_write_text


def read_kitti_poses(path: str | Path, expected: int | None = None) -> np.ndarray:
    """Read ``(N, 4, 4)`` camera-to-world poses from KITTI rows.

    Rotations printed with few digits are re-orthonormalised; a row whose rotation is
    not close to a rotation matrix (or has NaN/inf) is an :class:`InputError`.
    ``expected``: the number of frames; fewer rows than that is an error.
    """
    path = Path(path)
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            vals = np.array([float(x) for x in line.split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"line {lineno}: pose row is not numeric", path) from None
        if vals.size == 13:  # some tools prefix a timestamp or index
            vals = vals[1:]
        if vals.size != 12:
            raise InputError(f"line {lineno}: expected 12 numbers, found {vals.size}", path)
        T = np.eye(4)
        T[:3, :] = vals.reshape(3, 4)
        err = rotation_error(T[:3, :3])
        if not np.all(np.isfinite(T)) or err > 1e-2:
            raise InputError(f"line {lineno}: not a rigid pose (rotation error {err:.3g})", path)
        T[:3, :3] = orthonormalize(T[:3, :3])
        rows.append(T)
    if expected is not None and len(rows) < expected:
        raise InputError(f"has {len(rows)} pose rows but the sequence has {expected} frames", path)
    if not rows:
        raise InputError("no pose rows", path)
    return np.stack(rows)[: expected if expected is not None else len(rows)]


def format_kitti_poses(poses: np.ndarray) -> str:
    """KITTI text for ``(N, 4, 4)`` poses, one row each, trailing newline."""
    return "".join(" ".join(f"{v:.9e}" for v in T[:3, :].reshape(-1)) + "\n" for T in poses)


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write ``(N, 4, 4)`` poses as KITTI rows, atomically."""
    atomic_write_text(path, format_kitti_poses(poses))


def read_timestamps(path: str | Path, expected: int) -> np.ndarray:
    """Read one timestamp (seconds) per line; must be ``expected`` long and increasing."""
    path = Path(path)
    try:
        t = np.array([float(x) for x in path.read_text().split()], dtype=np.float64)
    except ValueError:
        raise InputError("timestamps are not numeric", path) from None
    if t.size < expected:
        raise InputError(f"has {t.size} timestamps but the sequence has {expected} frames", path)
    t = t[:expected]
    if not np.all(np.isfinite(t)):
        raise InputError("timestamps contain NaN or inf", path)
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise InputError(f"timestamps not strictly increasing at line {bad[0] + 2}", path)
    return t
