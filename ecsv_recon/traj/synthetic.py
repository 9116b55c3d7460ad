"""Synthetic trajectories with exactly known errors, for tests and benchmarks.

Camera convention of the project (KITTI-like): x right, y down, z forward; a car drives
in the xz-plane and turns by yaw about the y axis.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .io import Trajectory


def rot_y(angle: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about the camera y axis (yaw), ``(3, 3)`` or ``(N, 3, 3)``."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 2] = s
    R[..., 1, 1] = 1.0
    R[..., 2, 0] = -s
    R[..., 2, 2] = c
    return R


def drive_trajectory(
    n: int = 200, length_m: float = 120.0, rate_hz: float = 10.0, curvature: float = 0.02, seed: int = 0
) -> Trajectory:
    """A car-like drive of ``n`` poses over ``length_m`` metres: gentle S-curves with a
    little height change (so positions span 3-D and Umeyama is well posed).

    The camera looks along the path tangent (yaw about y). ``curvature`` (1/m) = 0 gives
    a straight line along +z. Timestamps start at 0 s, ``1 / rate_hz`` apart.
    """
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, length_m, n)
    phase = rng.uniform(0, 2 * np.pi)
    # heading (yaw) varies smoothly: integral of curvature * sin(...)
    yaw = curvature * length_m / (2 * np.pi) * np.sin(2 * np.pi * s / length_m + phase) if curvature else 0 * s
    ds = np.gradient(s)
    x = np.cumsum(np.sin(yaw) * ds)
    z = np.cumsum(np.cos(yaw) * ds)
    y = 0.5 * np.sin(2 * np.pi * s / max(length_m, 1e-9) * 1.5) if curvature else 0 * s
    P = np.stack([x - x[0], y - y[0], z - z[0]], axis=1)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = rot_y(yaw)
    T[:, :3, 3] = P
    return Trajectory(np.arange(n) / rate_hz, T, timed=True, name="gt")


def straight_line(length_m: float, spacing_m: float, rate_hz: float = 10.0) -> Trajectory:
    """Poses every ``spacing_m`` metres along +z, identity rotation."""
    n = int(round(length_m / spacing_m)) + 1
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n) * spacing_m
    return Trajectory(np.arange(n) / rate_hz, T, timed=True, name="line")


def similarity_inverse_applied(traj: Trajectory, R: np.ndarray, t: np.ndarray, s: float) -> Trajectory:
    """The estimate that the alignment ``p_gt = s R p_est + t`` maps exactly onto ``traj``.

    Positions ``p_est = R^T (p_gt - t) / s``; orientations ``R_est = R^T R_gt``.
    """
    out = traj.T_wc.copy()
    out[:, :3, 3] = (traj.positions - t) @ R / s
    out[:, :3, :3] = np.einsum("ji,njk->nik", R, traj.T_wc[:, :3, :3])
    return Trajectory(traj.timestamps.copy(), out, traj.timed, "est")


def random_rotation(angle_rad: float, seed: int = 0) -> np.ndarray:
    """A rotation by ``angle_rad`` about a random axis."""
    axis = np.random.default_rng(seed).normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * angle_rad).as_matrix()
