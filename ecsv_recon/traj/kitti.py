"""KITTI odometry devkit relative errors (t_rel, r_rel), which evo does not provide.

Definition (``evaluate_odometry.cpp`` of the KITTI odometry devkit): for every start frame
``f`` in steps of ``step`` frames and every segment length ``L`` (100, 200, ..., 800 m), take
the first frame ``l`` whose distance along the ground-truth path exceeds ``dist[f] + L``;
the error pose is ``E = inv(inv(P_f) P_l) @ (inv(Q_f) Q_l)`` (``P`` estimate, ``Q`` GT);
``t_err = |t(E)| / L`` and ``r_err = angle(E) / L``, with
``angle = acos(clip((trace(R) - 1) / 2, -1, 1))``. The benchmark averages both over all
segments and reports ``t_rel`` in % and ``r_rel`` in deg/m (the leaderboard prints deg/100 m;
we report deg/100 m and say so in every key).

The errors are invariant to a rigid change of world frame of either trajectory, so they do
not depend on SE3 alignment; they do depend on scale.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..geometry import invert_pose

KITTI_LENGTHS_M: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10
#: the short-segment variant for clips under 100 m: NOT the KITTI benchmark metric
SHORT_LENGTHS_M: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0)
SHORT_STEP_FRAMES = 1


@dataclass
class KittiErrors:
    """Averaged devkit segment errors.

    ``t_rel_pct``: mean translation error in % of segment length; ``r_rel_deg_per_100m``:
    mean rotation error in degrees per 100 m (= devkit deg/m x 100). Both None when the
    ground truth is shorter than the shortest segment (no segment fits).
    ``per_length``: ``{L: (n_segments, t_rel_pct, r_rel_deg_per_100m)}``.
    """

    label: str
    lengths_m: tuple[float, ...]
    step_frames: int
    n_segments: int
    t_rel_pct: float | None
    r_rel_deg_per_100m: float | None
    per_length: dict[float, tuple[int, float, float]] = field(default_factory=dict)

    @property
    def r_rel_deg_per_m(self) -> float | None:
        """The devkit's own unit, deg/m."""
        return None if self.r_rel_deg_per_100m is None else self.r_rel_deg_per_100m / 100.0

    def to_dict(self) -> dict:
        """JSON-ready dict; keys carry their units."""
        return {
            "label": self.label,
            "lengths_m": list(self.lengths_m),
            "step_frames": self.step_frames,
            "n_segments": self.n_segments,
            "t_rel_pct": self.t_rel_pct,
            "r_rel_deg_per_100m": self.r_rel_deg_per_100m,
            "r_rel_deg_per_m": self.r_rel_deg_per_m,
            "per_length": {
                f"{L:g}": {"n_segments": n, "t_rel_pct": t, "r_rel_deg_per_100m": r}
                for L, (n, t, r) in self.per_length.items()
            },
        }


def path_distances(T_gt: np.ndarray) -> np.ndarray:
    """``(N,)`` distance (m) along the path of ``(N, 4, 4)`` poses from the first one."""
    steps = np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def segment_errors(
    T_gt: np.ndarray, T_est: np.ndarray, lengths: Sequence[float], step: int
) -> list[tuple[int, float, float, float]]:
    """Per-segment ``(first_frame, length_m, t_err (fraction), r_err (rad/m))``.

    ``T_gt``, ``T_est``: ``(N, 4, 4)`` camera-to-world, row ``i`` of one matched with row ``i``
    of the other.
    """
    if T_gt.shape != T_est.shape:
        raise ValueError("ground truth and estimate must be matched row by row")
    dist = path_distances(T_gt)
    inv_gt = invert_pose(T_gt)
    inv_est = invert_pose(T_est)
    n = len(T_gt)
    firsts = np.arange(0, n, step)
    out = []
    for L in lengths:
        # first frame whose path distance exceeds dist[first] + L (devkit: strictly greater)
        last = np.searchsorted(dist, dist[firsts] + L, side="right")
        ok = last < n
        f, l = firsts[ok], last[ok]
        if f.size == 0:
            continue
        d_gt = inv_gt[f] @ T_gt[l]
        d_est = inv_est[f] @ T_est[l]
        E = invert_pose(d_est) @ d_gt
        c = 0.5 * (np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0)
        r = np.arccos(np.clip(c, -1.0, 1.0))
        t = np.linalg.norm(E[:, :3, 3], axis=1)
        out += [(int(a), float(L), float(b) / L, float(e) / L) for a, b, e in zip(f, t, r)]
    out.sort(key=lambda s: s[0])  # devkit order: by first frame, then length
    return out


def kitti_relative_errors(
    T_gt: np.ndarray,
    T_est: np.ndarray,
    lengths: Sequence[float] = KITTI_LENGTHS_M,
    step: int = KITTI_STEP_FRAMES,
    label: str = "KITTI odometry benchmark (100..800 m segments)",
) -> KittiErrors:
    """Average devkit errors over all segments; see the module docstring for the definition."""
    segs = segment_errors(T_gt, T_est, lengths, step)
    per_length: dict[float, tuple[int, float, float]] = {}
    for L in lengths:
        sel = [s for s in segs if s[1] == float(L)]
        if sel:
            per_length[float(L)] = (
                len(sel),
                100.0 * float(np.mean([s[2] for s in sel])),
                100.0 * float(np.degrees(np.mean([s[3] for s in sel]))),
            )
    if not segs:
        return KittiErrors(label, tuple(float(x) for x in lengths), step, 0, None, None, per_length)
    t_rel = 100.0 * float(np.mean([s[2] for s in segs]))
    r_rel = 100.0 * float(np.degrees(np.mean([s[3] for s in segs])))
    return KittiErrors(label, tuple(float(x) for x in lengths), step, len(segs), t_rel, r_rel, per_length)


def short_segment_errors(T_gt: np.ndarray, T_est: np.ndarray) -> KittiErrors:
    """The same errors over 10..50 m segments from every frame: NOT the KITTI benchmark metric."""
    return kitti_relative_errors(
        T_gt,
        T_est,
        SHORT_LENGTHS_M,
        SHORT_STEP_FRAMES,
        label="short segments (10..50 m, every frame; NOT the KITTI benchmark metric)",
    )
