"""The pose result type and its files in a run directory.

Files written by :func:`write_pose_result` under ``RUN/poses/``:

- ``<backend>.tum``: ``timestamp tx ty tz qx qy qz qw`` for the *valid* frames only
  (camera-to-world ``T_wc`` of the left camera; TUM is associated by timestamp).
- ``<backend>.kitti``: one row per input frame, 12 numbers (row-major 3x4 ``T_wc``);
  a frame without a valid pose is a row of 12 ``nan`` (never filled with a guess), so
  row ``i`` is always frame ``i``.
- ``<backend>.frames.json``: every frame's index, timestamp, tracking state, valid flag
  and segment id, plus the segments and notes.
- ``<backend>.timing.json``: seconds per stage and ``total``.

Segments: inclusive frame ranges ``(first, last)`` tracked in one map. Poses of
different segments are NOT in a common frame: each segment is expressed relative to its
own first valid frame (``T_wc`` = identity there), and no transform between segments
is invented.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from ..errors import InputError
from ..geometry import invert_pose
from ..io.atomic import atomic_write_text
from ..traj.io import Trajectory, read_kitti_poses, write_trajectory

FRAMES_FORMAT = "ecsv-recon-poses/1"


@dataclass
class PoseResult:
    """Per-frame poses of one backend.

    Attributes:
        backend: ``orbslam3``, ``colmap`` or ``colmap-rig``.
        T_wc: ``(N, 4, 4)`` left camera-to-world (metres, except mono ``colmap``: no
            scale); rows of NaN where ``valid`` is False.
        valid: ``(N,)`` bool.
        states: per-frame tracking state (``OK``, ``RECENTLY_LOST``, ``LOST``,
            ``NOT_INITIALIZED``, ``NOT_REGISTERED``, ...).
        segments: inclusive frame ranges tracked in one map (see module docstring).
        timings: seconds per stage, plus ``total``.
        notes: caveats for the user (scale-free, several segments, ...).
    """

    backend: str
    T_wc: np.ndarray
    valid: np.ndarray
    states: list[str]
    segments: list[tuple[int, int]]
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.states)

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.valid))

    def segment_ids(self) -> np.ndarray:
        """``(N,)`` int: the segment index of each frame, -1 outside every segment."""
        ids = -np.ones(len(self), dtype=np.int64)
        for k, (a, b) in enumerate(self.segments):
            ids[a : b + 1] = k
        return ids

    def main_segment(self) -> int | None:
        """Index of the segment with the most valid frames (None if no frame is valid)."""
        if not self.segments:
            return None
        counts = [int(self.valid[a : b + 1].sum()) for a, b in self.segments]
        return int(np.argmax(counts))

    def only_segment(self, k: int) -> "PoseResult":
        """The same result with frames outside segment ``k`` marked invalid."""
        a, b = self.segments[k]
        valid = self.valid.copy()
        valid[:a] = False
        valid[b + 1 :] = False
        T = self.T_wc.copy()
        T[~valid] = np.nan
        return PoseResult(self.backend, T, valid, list(self.states), [(a, b)], dict(self.timings),
                          self.notes + [f"restricted to segment {k} (frames {a}-{b})"])


def segments_from_runs(valid: np.ndarray, breaks: np.ndarray) -> list[tuple[int, int]]:
    """Segments from a valid mask and per-frame "a new map starts here" flags.

    A segment runs from a valid frame that starts a map to the last valid frame before
    the next start (invalid frames inside it, e.g. RECENTLY_LOST, stay in it).
    """
    segs: list[tuple[int, int]] = []
    start = last = None
    for i, ok in enumerate(valid):
        if not ok:
            continue
        if start is None or breaks[i]:
            if start is not None:
                segs.append((start, last))
            start = i
        last = i
    if start is not None:
        segs.append((start, last))
    return segs


def rebase_segments(T_wc: np.ndarray, valid: np.ndarray, segments: list[tuple[int, int]]) -> np.ndarray:
    """Express each segment relative to its first valid frame (identity there)."""
    out = np.full_like(T_wc, np.nan, dtype=np.float64)
    for a, b in segments:
        T0_inv = invert_pose(T_wc[a])
        for i in range(a, b + 1):
            if valid[i]:
                out[i] = T0_inv @ T_wc[i]
    return out


def _paths(run_dir: Path, backend: str) -> dict[str, Path]:
    d = Path(run_dir) / "poses"
    return {
        "tum": d / f"{backend}.tum",
        "kitti": d / f"{backend}.kitti",
        "frames": d / f"{backend}.frames.json",
        "timing": d / f"{backend}.timing.json",
    }


def write_pose_result(result: PoseResult, run_dir: Path, timestamps) -> dict[str, Path]:
    """Write ``RUN/poses/<backend>.{tum,kitti,frames.json,timing.json}`` atomically.

    Args:
        timestamps: ``(N,)`` seconds, one per frame of ``result``.
    Returns:
        The written paths by kind (``tum``, ``kitti``, ``frames``, ``timing``).
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    n = len(result)
    if ts.shape != (n,) or result.T_wc.shape != (n, 4, 4) or result.valid.shape != (n,):
        raise ValueError(f"inconsistent sizes: {n} states, {ts.shape} timestamps, {result.T_wc.shape} poses")
    paths = _paths(run_dir, result.backend)
    T = np.array(result.T_wc, dtype=np.float64)
    T[~result.valid] = np.nan  # never a guess for a frame without a pose
    traj = Trajectory(ts, T)
    seg_ids = result.segment_ids()
    frames = {
        "format": FRAMES_FORMAT,
        "backend": result.backend,
        "n_frames": n,
        "n_valid": result.n_valid,
        "segments": [list(s) for s in result.segments],
        "notes": list(result.notes),
        "kitti_invalid_rows": "nan",
        "frames": [
            {"index": i, "timestamp": float(ts[i]), "state": result.states[i],
             "valid": bool(result.valid[i]), "segment": int(seg_ids[i])}
            for i in range(n)
        ],
    }
    timing = {"backend": result.backend, "n_frames": n, "n_valid": result.n_valid,
              "seconds": {k: float(v) for k, v in result.timings.items()}}
    write_trajectory(paths["tum"], traj, "tum")
    write_trajectory(paths["kitti"], traj, "kitti")
    rows = frames.pop("frames")
    head = json.dumps(frames, indent=1)[:-2]  # one frame per line keeps the file readable
    body = ",\n  ".join(json.dumps(r) for r in rows)
    atomic_write_text(paths["frames"], f'{head},\n "frames": [\n  {body}\n ]\n}}\n')
    atomic_write_text(paths["timing"], json.dumps(timing, indent=2) + "\n")
    return paths


def load_pose_result(run_dir: Path, backend: str) -> PoseResult:
    """Read back what :func:`write_pose_result` wrote (poses from the KITTI file)."""
    paths = _paths(run_dir, backend)
    for p in paths.values():
        if not p.is_file():
            raise InputError("pose result file not found", p)
    try:
        frames = json.loads(paths["frames"].read_text())
        timing = json.loads(paths["timing"].read_text())
        rows = frames["frames"]
        states = [str(r["state"]) for r in rows]
        valid = np.array([bool(r["valid"]) for r in rows], dtype=bool)
        segments = [(int(a), int(b)) for a, b in frames["segments"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"malformed pose sidecar ({type(exc).__name__}: {exc})", paths["frames"]) from None
    n = len(states)
    T = read_kitti_poses(paths["kitti"], allow_missing=True)
    if len(T) != n:
        raise InputError(f"has {len(T)} rows but the sidecar lists {n} frames", paths["kitti"])
    finite = np.all(np.isfinite(T.reshape(n, 16)), axis=1)
    if not np.array_equal(finite, valid):
        raise InputError(f"line {int(np.argmax(finite != valid)) + 1}: valid flag and pose row disagree",
                         paths["kitti"])
    return PoseResult(frames["backend"], T, valid, states, segments,
                      {k: float(v) for k, v in timing.get("seconds", {}).items()}, list(frames.get("notes", [])))
