"""Pose files for other tools: TUM (``timestamp tx ty tz qx qy qz qw``) and KITTI (12
numbers, row-major 3x4), both camera-to-world ``T_wc`` of the left camera, metres.

Written by :mod:`ecsv_recon.traj.io`, the one home of pose files (conventions there).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_text
from ..traj.io import Trajectory, format_times, format_trajectory


def _trajectory(T_wc: np.ndarray, timestamps: np.ndarray, valid: np.ndarray | None) -> Trajectory:
    T = np.array(T_wc, dtype=np.float64)
    if valid is not None:
        T[~np.asarray(valid, dtype=bool)] = np.nan
    return Trajectory(np.asarray(timestamps, dtype=np.float64), T)


def format_tum(T_wc: np.ndarray, timestamps: np.ndarray, valid: np.ndarray | None = None) -> str:
    """TUM rows for the valid frames (TUM files are associated by timestamp)."""
    return format_trajectory(_trajectory(T_wc, timestamps, valid), "tum")


def format_kitti(T_wc: np.ndarray, valid: np.ndarray | None = None) -> str:
    """KITTI rows, one per frame; a frame without a pose is 12 ``nan`` (row i = frame i)."""
    return format_trajectory(_trajectory(T_wc, np.arange(len(T_wc), dtype=np.float64), valid), "kitti")


def write_pose_exports(out_dir: str | Path, T_wc: np.ndarray, timestamps: np.ndarray,
                       valid: np.ndarray | None = None) -> list[Path]:
    """Write ``poses_tum.txt``, ``poses_kitti.txt`` and ``times.txt`` into ``out_dir``."""
    out = Path(out_dir)
    paths = [out / "poses_tum.txt", out / "poses_kitti.txt", out / "times.txt"]
    atomic_write_text(paths[0], format_tum(T_wc, timestamps, valid))
    atomic_write_text(paths[1], format_kitti(T_wc, valid))
    atomic_write_text(paths[2], format_times(timestamps))
    return paths
