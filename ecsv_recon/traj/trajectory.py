"""The in-memory trajectory: timestamped camera-to-world poses of the left camera.

``T_wc`` follows the project convention of :mod:`ecsv_recon.geometry` (camera-to-world,
metres); a row whose pose contains NaN means "no pose for this frame" (a tracker that lost
track). File formats live in :mod:`.io` (reading in :mod:`.reading`, writing in :mod:`.writing`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Trajectory:
    """Timestamped camera-to-world poses.

    ``timestamps``: ``(N,)`` float64 seconds, strictly increasing.
    ``T_wc``: ``(N, 4, 4)`` float64 camera-to-world (left camera); a row with NaN = no pose.
    ``timed``: False when the timestamps are only frame indices (KITTI without a times
    file); evaluation then associates by index.
    ``name``: label for tables and plots (the file stem when read from a file).
    """

    timestamps: np.ndarray
    T_wc: np.ndarray
    timed: bool = True
    name: str = ""
    source: Path | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.T_wc = np.asarray(self.T_wc, dtype=np.float64)
        n = self.timestamps.shape[0]
        if self.T_wc.shape != (n, 4, 4):
            raise ValueError(f"T_wc must have shape ({n}, 4, 4), got {self.T_wc.shape}")
        if not np.all(np.isfinite(self.timestamps)):
            raise ValueError("timestamps must be finite")

    @classmethod
    def from_poses(cls, T_wc: np.ndarray, timestamps: np.ndarray | None = None, name: str = "") -> Trajectory:
        """Wrap ``(N, 4, 4)`` poses; without timestamps the frame index is used (``timed=False``)."""
        T_wc = np.asarray(T_wc, dtype=np.float64)
        if timestamps is None:
            return cls(np.arange(len(T_wc), dtype=np.float64), T_wc, timed=False, name=name)
        return cls(np.asarray(timestamps, dtype=np.float64), T_wc, timed=True, name=name)

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def valid(self) -> np.ndarray:
        """``(N,)`` bool: True where the row holds a finite pose."""
        return np.all(np.isfinite(self.T_wc.reshape(len(self), 16)), axis=1)

    @property
    def positions(self) -> np.ndarray:
        """``(N, 3)`` camera centres in world coordinates (metres)."""
        return self.T_wc[:, :3, 3]

    def subset(self, idx: np.ndarray) -> Trajectory:
        """Rows selected by an index array or a boolean mask (a copy)."""
        return Trajectory(self.timestamps[idx].copy(), self.T_wc[idx].copy(), self.timed, self.name, self.source)

    def path_length(self) -> float:
        """Summed distance between consecutive valid camera centres (metres)."""
        p = self.positions[self.valid]
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0
