"""Trajectories in memory and on disk: TUM, KITTI and EuRoC csv.

Convention: a :class:`Trajectory` holds camera-to-world poses ``T_wc`` (left camera, the
project convention of :mod:`ecsv_recon.geometry`) with timestamps in seconds. A row whose
pose contains NaN means "no pose for this frame" (a tracker that lost track); readers keep
such rows and evaluation drops them and counts them.

File formats (one pose per line, ``#`` lines are comments):

- ``tum``: ``t tx ty tz qx qy qz qw`` (seconds, metres, Hamilton quaternion, scalar last).
- ``kitti``: 12 numbers, the row-major top 3x4 of ``T_wc``; no timestamps (they come from
  an optional times file, one number per line, else the row index with ``timed=False``).
  13 numbers: the first one is taken as the timestamp.
- ``euroc``: csv ``#timestamp [ns], p_RS_R_x, p_RS_R_y, p_RS_R_z, q_RS_w, q_RS_x, q_RS_y,
  q_RS_z[, ...]`` (nanoseconds, scalar first); extra columns (velocities, biases of the
  EuRoC ground truth) are ignored. Note that EuRoC ground truth is the IMU body pose, not
  the camera: evaluate with ``se3``/``sim3`` alignment only when that offset is negligible.

This module is the one home of pose files: every TUM, KITTI and EuRoC pose file the
project reads or writes goes through it (the sequence readers' GT ``poses.txt``, the pose
stage's ``RUN/poses/<backend>.{tum,kitti}``, ``export/poses_*.txt``, ``eval-traj``, the
generic-layout writer). One behaviour for all of them:

- writers orthonormalise each rotation (nearest rotation, SVD) and print 15 significant
  digits, so write -> read gives the same ``T_wc`` to ~1e-12; TUM/EuRoC quaternions are
  written with ``qw >= 0`` (a rotation has two quaternions; one sign keeps files
  reproducible);
- readers accept rotations within :data:`RIGID_TOL` of a rotation (rows printed with few
  digits) and orthonormalise them; a row with a NaN pose is "no pose for this frame" (a
  row that mixes NaN and numbers is an error); KITTI keeps such rows as ``nan`` rows so row
  ``i`` stays frame ``i``, TUM/EuRoC drop them unless asked to keep them.
- a times file (``times.txt``: one timestamp in seconds per line, strictly increasing) is
  read by :func:`read_timestamps`.

Import from here; the code is in three parts: :mod:`.trajectory` (the :class:`Trajectory`
type), :mod:`.reading` (parsing and checks) and :mod:`.writing` (text and atomic files).
"""

from __future__ import annotations

from .reading import (
    FORMATS,
    MAX_TRANSLATION_M,
    RIGID_TOL,
    detect_format,
    read_kitti_poses,
    read_timestamps,
    read_trajectory,
)
from .trajectory import Trajectory
from .writing import (
    format_kitti_poses,
    format_times,
    format_trajectory,
    write_kitti_poses,
    write_trajectory,
)

__all__ = [
    "FORMATS",
    "MAX_TRANSLATION_M",
    "RIGID_TOL",
    "Trajectory",
    "detect_format",
    "format_kitti_poses",
    "format_times",
    "format_trajectory",
    "read_kitti_poses",
    "read_timestamps",
    "read_trajectory",
    "write_kitti_poses",
    "write_trajectory",
]
