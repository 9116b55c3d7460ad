"""Poses for the temporal loss: the sequence's ground truth or a trajectory file.

A file written by the pose stage (``RUN/poses/orbslam3.kitti``, ``.tum``, EuRoC csv) is
matched to the sequence's frames: KITTI rows by index (one row per frame), timestamped
rows (TUM/EuRoC, KITTI with a 13th column) by the nearest timestamp within
:data:`MATCH_TOL_S` and a quarter of the median frame interval. A first column that counts
0, 1, 2, ... where the frames' times do not is a frame index (a 13-column KITTI file
written that way), and its rows are matched by index. Frames without a matching pose get
NaN rows (they drop out of L^T).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..sequence import StereoSequence

if TYPE_CHECKING:
    from ..traj.trajectory import Trajectory


def load_sequence_poses(seq: StereoSequence, spec: str | Path) -> tuple[np.ndarray, str]:
    """``(N, 4, 4)`` camera-to-world left-camera poses for ``seq`` and a description.

    Args:
        spec: ``"gt"`` for the sequence's ground truth, or a trajectory file path.
    Raises:
        InputError: no GT poses, unreadable file, or a KITTI file whose row count differs
            from the frame count, or a file matching no frame.
    """
    if str(spec) == "gt":
        if seq.gt_poses is None:
            raise InputError("the sequence has no ground-truth poses; give a trajectory file or use SLAM", seq.root)
        return np.asarray(seq.gt_poses, dtype=np.float64), "gt"
    from ..traj.io import read_trajectory

    path = Path(spec)
    return poses_of_frames(read_trajectory(path), np.asarray(seq.timestamps, dtype=np.float64), path)[0], str(path)


def poses_of_frames(traj: Trajectory, ts: np.ndarray, path: Path, source_rows: np.ndarray | None = None
                    ) -> tuple[np.ndarray, bool]:
    """``(N, 4, 4)`` T_wc of the frames at times ``ts`` ``(N,)`` s from the trajectory ``traj``
    read from ``path`` (as the module docstring matches them), and whether its rows were taken
    by ``source_rows``: the frames' indices in the source clip, for a file with one row per
    source frame (rows by frame, more than the frames, enough for the last index)."""
    n = len(ts)
    if not traj.timed or counts_frames(traj.timestamps, ts):
        if source_rows is not None and len(traj) != n and len(traj) > max(source_rows):
            return traj.T_wc[np.asarray(source_rows)].copy(), True
        if len(traj) != n:
            what = "KITTI pose rows" if not traj.timed else "pose rows numbered by frame (first column 0, 1, 2, ...)"
            raise InputError(f"has {len(traj)} {what} but the sequence has {n} frames", path)
        return traj.T_wc.copy(), False
    out = np.full((n, 4, 4), np.nan)
    tol = match_tolerance(ts)
    k = np.clip(np.searchsorted(traj.timestamps, ts), 0, len(traj) - 1)
    for i, t in enumerate(ts):
        cands = [c for c in (k[i] - 1, k[i]) if 0 <= c < len(traj)]
        best = min(cands, key=lambda c: abs(traj.timestamps[c] - t))
        if abs(traj.timestamps[best] - t) <= tol:
            out[i] = traj.T_wc[best]
    if not np.isfinite(out.reshape(n, -1)).all(axis=1).any():
        first = f"{traj.timestamps[0]:.6f}-{traj.timestamps[-1]:.6f} s"
        raise InputError(f"no pose timestamp ({first}) is within {tol * 1e3:.4g} ms of a frame's "
                         f"({ts[0]:.6f}-{ts[-1]:.6f} s): the file belongs to another clip or clock", path)
    return out, False


MATCH_TOL_S = 0.01
"""Largest difference (s) between a pose's timestamp and its frame's, as ``eval-traj``'s
default ``--max-diff``."""


def match_tolerance(frame_times: np.ndarray) -> float:
    """The timestamp tolerance (s) of a pose-to-frame match: :data:`MATCH_TOL_S`, at most a
    quarter of the median frame interval, so that a file one frame off matches no frame
    instead of the neighbouring one."""
    if len(frame_times) < 2:
        return MATCH_TOL_S
    return min(MATCH_TOL_S, 0.25 * float(np.median(np.diff(frame_times))))


def counts_frames(first_column: np.ndarray, frame_times: np.ndarray) -> bool:
    """Whether a pose file's first column is ``0, 1, 2, ...`` (frame numbers) where the frames'
    times are not those numbers (a clip at 1 Hz from 0 s reads the same either way)."""
    m = len(first_column)
    counts = np.array_equal(np.asarray(first_column, np.float64), np.arange(m, dtype=np.float64))
    return counts and not (len(frame_times) >= m and np.allclose(frame_times[:m], np.arange(m), rtol=0, atol=1e-6))
