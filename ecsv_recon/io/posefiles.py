"""Old import path of the KITTI pose-file and times-file helpers.

Pose files have one home, :mod:`ecsv_recon.traj.io` (conventions in its docstring);
these names are re-exported for callers that still import them from here.
"""

from __future__ import annotations

from ..traj.io import format_kitti_poses, read_kitti_poses, read_timestamps, write_kitti_poses

__all__ = ["format_kitti_poses", "read_kitti_poses", "read_timestamps", "write_kitti_poses"]
