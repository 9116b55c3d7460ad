"""Pose files for other tools: TUM (``timestamp tx ty tz qx qy qz qw``) and KITTI (12
numbers, row-major 3x4), both camera-to-world ``T_wc`` of the left camera, metres."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import orthonormalize
from ..io.atomic import atomic_write_text


def format_tum(T_wc: np.ndarray, timestamps: np.ndarray, valid: np.ndarray | None = None) -> str:
    """TUM rows for the valid frames (TUM files are associated by timestamp)."""
    valid = np.ones(len(T_wc), bool) if valid is None else valid
    rows = ["# timestamp tx ty tz qx qy qz qw (T_wc, left camera, metres)\n"]
    for t, T, ok in zip(timestamps, T_wc, valid):
        if not ok:
            continue
        q = Rotation.from_matrix(orthonormalize(T[:3, :3])).as_quat()
        rows.append(f"{t:.9f} " + " ".join(f"{v:.9f}" for v in T[:3, 3]) + " " + " ".join(f"{v:.9f}" for v in q) + "\n")
    return "".join(rows)


def format_kitti(T_wc: np.ndarray, valid: np.ndarray | None = None) -> str:
    """KITTI rows, one per frame; a frame without a pose is 12 ``nan`` (row i = frame i)."""
    valid = np.ones(len(T_wc), bool) if valid is None else valid
    return "".join((" ".join(f"{v:.9e}" for v in T[:3, :].reshape(-1)) if ok else " ".join(["nan"] * 12)) + "\n"
                   for T, ok in zip(T_wc, valid))


def write_pose_exports(out_dir: str | Path, T_wc: np.ndarray, timestamps: np.ndarray,
                       valid: np.ndarray | None = None) -> list[Path]:
    """Write ``poses_tum.txt``, ``poses_kitti.txt`` and ``times.txt`` into ``out_dir``."""
    out = Path(out_dir)
    paths = [out / "poses_tum.txt", out / "poses_kitti.txt", out / "times.txt"]
    atomic_write_text(paths[0], format_tum(T_wc, timestamps, valid))
    atomic_write_text(paths[1], format_kitti(T_wc, valid))
    atomic_write_text(paths[2], "".join(f"{t:.9f}\n" for t in timestamps))
    return paths
