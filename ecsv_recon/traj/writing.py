"""Writing :class:`.Trajectory` as TUM, KITTI or EuRoC csv text, and times files.

Rules (see :mod:`ecsv_recon.traj.io`): rotations are orthonormalised, values printed with
15 significant digits, TUM/EuRoC quaternions with ``qw >= 0``; KITTI keeps rows without a
pose as ``nan`` rows so row ``i`` stays frame ``i``. Files are written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import UserError
from ..geometry import orthonormalize
from ..io.atomic import atomic_write_text
from .reading import _EXTENSIONS, FORMATS
from .trajectory import Trajectory

#: significant digits of written pose values (float64 round trip to ~1e-15 relative)
_DIGITS = 15


def format_kitti_poses(T_wc: np.ndarray) -> str:
    """KITTI text for ``(N, 4, 4)`` poses, one row each (``nan`` rows for no pose)."""
    return format_trajectory(Trajectory.from_poses(T_wc), "kitti", drop_invalid=False)


def write_kitti_poses(path: str | Path, T_wc: np.ndarray) -> Path:
    """Write ``(N, 4, 4)`` poses as KITTI rows, atomically."""
    atomic_write_text(path, format_kitti_poses(T_wc))
    return Path(path)


def format_times(timestamps: np.ndarray) -> str:
    """Text of a times file: one timestamp (s) per line, nanosecond resolution."""
    return "".join(f"{t:.9f}\n" for t in np.asarray(timestamps, dtype=np.float64))


def _rotations_to_write(T_wc: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` orthonormalised rotations of valid ``(N, 4, 4)`` poses (what every writer prints)."""
    return np.stack([orthonormalize(T[:3, :3]) for T in T_wc]) if len(T_wc) else np.zeros((0, 3, 3))


def _num(v: float) -> str:
    return f"{v:.{_DIGITS}g}"


def format_trajectory(traj: Trajectory, fmt: str, drop_invalid: bool | None = None) -> str:
    """File text of ``traj`` in ``fmt``; ``drop_invalid`` defaults to True except for KITTI.

    KITTI keeps invalid rows as ``nan`` rows so that rows stay associated by index;
    TUM/EuRoC with ``drop_invalid=False`` write ``nan`` for the pose of such rows.
    Rotations are orthonormalised, quaternions have ``qw >= 0`` (module docstring).
    """
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise UserError(f"unknown trajectory format '{fmt}' (choose from {', '.join(FORMATS)})")
    if drop_invalid is None:
        drop_invalid = fmt != "kitti"
    tr = traj.subset(traj.valid) if drop_invalid else traj
    valid = tr.valid
    R = np.full((len(tr), 3, 3), np.nan)
    R[valid] = _rotations_to_write(tr.T_wc[valid])
    if fmt == "kitti":
        rows = []
        for Ri, T in zip(R, tr.T_wc):
            M = np.concatenate([Ri, T[:3, 3:4]], axis=1) if np.isfinite(Ri).all() else np.full((3, 4), np.nan)
            rows.append(" ".join(_num(v) for v in M.reshape(-1)) + "\n")
        return "".join(rows)
    quats = np.full((len(tr), 4), np.nan)
    if valid.any():
        q = Rotation.from_matrix(R[valid]).as_quat()  # x y z w
        q[q[:, 3] < 0] *= -1.0  # one sign, for reproducible files
        quats[valid] = q
    lines = []
    if fmt == "euroc":
        lines.append("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []\n")
    else:
        lines.append("# timestamp tx ty tz qx qy qz qw (T_wc of the left camera; s, m)\n")
    for t, T, q, ok in zip(tr.timestamps, tr.T_wc, quats, valid):
        p = T[:3, 3] if ok else np.full(3, np.nan)
        if fmt == "tum":
            lines.append(f"{t:.9f} " + " ".join(_num(v) for v in (*p, *q)) + "\n")
        else:
            ns = int(round(t * 1e9))
            lines.append(f"{ns}," + ",".join(_num(v) for v in (*p, q[3], q[0], q[1], q[2])) + "\n")
    return "".join(lines)


def write_trajectory(
    path: str | Path,
    traj: Trajectory,
    fmt: str | None = None,
    *,
    drop_invalid: bool | None = None,
    times_path: str | Path | None = None,
) -> Path:
    """Write ``traj`` atomically as ``fmt`` (None: from the extension, ``.txt`` = TUM).

    ``drop_invalid``: leave out rows without a pose (default: yes, except for KITTI, whose
    rows are matched by index and get ``nan`` rows instead). ``times_path``: also write
    the timestamps (one per line), the companion of a KITTI file.
    """
    path = Path(path)
    if fmt is None:
        fmt = _EXTENSIONS.get(path.suffix.lower(), "tum")
    atomic_write_text(path, format_trajectory(traj, fmt, drop_invalid))
    if times_path is not None:
        tr = traj.subset(traj.valid) if (drop_invalid if drop_invalid is not None else fmt != "kitti") else traj
        atomic_write_text(times_path, format_times(tr.timestamps))
    return path
