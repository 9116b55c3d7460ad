"""Poses for the temporal loss: the sequence's ground truth or a trajectory file.

A file written by the pose stage (``RUN/poses/orbslam3.kitti``, ``.tum``, EuRoC csv) is
matched to the sequence's frames: KITTI rows by index (one row per frame), timestamped
rows (TUM/EuRoC) by nearest timestamp within half the median frame interval. Frames
without a matching pose get NaN rows (they drop out of L^T).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..sequence import StereoSequence


def load_sequence_poses(seq: StereoSequence, spec: str | Path) -> tuple[np.ndarray, str]:
    """``(N, 4, 4)`` camera-to-world left-camera poses for ``seq`` and a description.

    Args:
        spec: ``"gt"`` for the sequence's ground truth, or a trajectory file path.
    Raises:
        InputError: no GT poses, unreadable file, or a KITTI file whose row count differs
            from the frame count, or a file matching no frame.
    """
    n = len(seq)
    if str(spec) == "gt":
        if seq.gt_poses is None:
            raise InputError("the sequence has no ground-truth poses; give a trajectory file or use SLAM", seq.root)
        return np.asarray(seq.gt_poses, dtype=np.float64), "gt"
    from ..traj.io import read_trajectory

    path = Path(spec)
    traj = read_trajectory(path)
    if not traj.timed:
        if len(traj) != n:
            raise InputError(f"has {len(traj)} KITTI pose rows but the sequence has {n} frames", path)
        return traj.T_wc.copy(), str(path)
    out = np.full((n, 4, 4), np.nan)
    ts = np.asarray(seq.timestamps, dtype=np.float64)
    tol = 0.5 * float(np.median(np.diff(ts))) if n > 1 else 1e-3
    k = np.clip(np.searchsorted(traj.timestamps, ts), 0, len(traj) - 1)
    for i, t in enumerate(ts):
        cands = [c for c in (k[i] - 1, k[i]) if 0 <= c < len(traj)]
        best = min(cands, key=lambda c: abs(traj.timestamps[c] - t))
        if abs(traj.timestamps[best] - t) <= tol:
            out[i] = traj.T_wc[best]
    if not np.isfinite(out.reshape(n, -1)).all(axis=1).any():
        raise InputError("no pose timestamp matches a frame of the sequence", path)
    return out, str(path)
