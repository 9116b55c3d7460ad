"""Camera geometry and the project's conventions, stated once.

Conventions
-----------
- **Units**: metres for every length (depth, translation, baseline, voxel size);
  pixels for disparity and flow; seconds for timestamps.
- **Camera frame**: x right, y down, z forward (OpenCV / KITTI).
- **Pixel centres**: the pixel in column ``u``, row ``v`` (0-based) has its centre at
  image coordinates ``(u, v)``; the top-left pixel's area spans ``[-0.5, 0.5]^2``. ``K``
  maps camera coordinates to these image coordinates: ``[u, v, 1]^T ~ K [x, y, z]^T``.
- **Depth** is the z-coordinate in the camera frame (not the length of the ray), in
  metres. 0 (or a non-finite value) marks "no depth".
- **Disparity** ``d = x_left - x_right`` in pixels (positive for points in front of a
  rectified rig whose right camera is to the right of the left one), and
  ``D = f * B / d`` with focal length ``f`` in pixels and baseline ``B`` in metres.
- **Poses** are stored camera-to-world, ``T_wc`` (4x4, maps a point in camera
  coordinates to world coordinates), for the *left* camera. ``T_cw = inv(T_wc)`` is what
  Open3D's TSDF integration calls the "extrinsic". A relative transform ``T_ab`` maps
  points from frame ``b`` into frame ``a``; the rig stores ``T_rl`` (right-from-left).
- **Images** are numpy arrays in row-major ``(H, W)`` for grey or ``(H, W, 3)`` RGB
  (not BGR), uint8; torch tensors are ``(B, C, H, W)`` float in ``[0, 1]``.
"""

from __future__ import annotations

import numpy as np


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates ``(u, v)``, each ``(H, W)`` float64, ``u`` along columns."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Lift a depth map to camera-frame points.

    Args:
        depth: ``(H, W)`` z-depth in metres.
        K: ``(3, 3)`` intrinsics.
    Returns:
        ``(H, W, 3)`` points ``depth * K^-1 [u, v, 1]`` in the camera frame (metres).
    """
    h, w = depth.shape
    u, v = pixel_grid(h, w)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    return np.stack([x * depth, y * depth, depth.astype(np.float64)], axis=-1)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points ``(..., 3)`` to pixels ``(..., 2)`` and depths ``(...)``.

    Points with ``z <= 0`` get non-finite pixel coordinates.
    """
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = points @ K.T
        uv = uvw[..., :2] / z[..., None]
    uv[z <= 0] = np.nan
    return uv, z


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid (or similarity) transform to ``(..., 3)`` points."""
    return points @ T[:3, :3].T + T[:3, 3]


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (or a stack ``(N, 4, 4)``), exact for rotations."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T, dtype=np.float64)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def relative_pose(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """``T_ab = inv(T_wa) @ T_wb``: maps points of camera ``b`` into camera ``a``."""
    return invert_pose(T_w_a) @ T_w_b


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a ``(3, 3)`` rotation and a ``(3,)`` translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def rotation_error(R: np.ndarray) -> float:
    """How far ``R`` is from a rotation: ``max |R^T R - I|``, and ``inf`` if det < 0."""
    R = np.asarray(R, dtype=np.float64)
    if not np.all(np.isfinite(R)):
        return float("inf")
    if np.linalg.det(R) <= 0:
        return float("inf")
    return float(np.abs(R.T @ R - np.eye(3)).max())


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """True if ``T`` is a finite 4x4 rigid transform (orthonormal rotation, det +1)."""
    T = np.asarray(T, dtype=np.float64)
    return (
        T.shape == (4, 4)
        and bool(np.all(np.isfinite(T)))
        and np.allclose(T[3], [0, 0, 0, 1])
        and rotation_error(T[:3, :3]) < tol
    )


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix to ``R`` (SVD), for rows read from text with few digits."""
    U, _, Vt = np.linalg.svd(R)
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0:
        U[:, -1] *= -1
        Rn = U @ Vt
    return Rn


def depth_to_disparity(depth: np.ndarray, focal: float, baseline: float) -> np.ndarray:
    """Disparity in pixels ``f * B / D``, float32 (as the depth maps are); 0 where depth is 0 or not finite."""
    out = np.zeros_like(depth, dtype=np.float32)
    ok = np.isfinite(depth) & (depth > 0)
    out[ok] = focal * baseline / depth[ok]
    return out


def disparity_to_depth(disparity: np.ndarray, focal: float, baseline: float) -> np.ndarray:
    """Metric depth ``D = f * B / d`` in metres, float32 (as the depth maps are); 0 where disparity is <= 0 or
    not finite."""
    out = np.zeros_like(disparity, dtype=np.float32)
    ok = np.isfinite(disparity) & (disparity > 0)
    out[ok] = focal * baseline / disparity[ok]
    return out


def resize_nearest(values: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Per-pixel values (depth, disparity, masks) resampled to ``size = (W, H)`` by taking,
    for each target pixel, the source pixel nearest its centre.

    Pixel centres follow the module convention: target pixel ``u`` sits at source
    coordinate ``(u + 0.5) * W_src / W - 0.5``. (OpenCV's ``INTER_NEAREST`` floors
    ``u * W_src / W`` instead, up to a pixel off for large factors, which shifts depth edges.)
    Values are copied, never mixed, so depth steps stay steps.
    """
    h_src, w_src = values.shape[:2]
    w, h = size
    xs = np.clip(np.round((np.arange(w) + 0.5) * w_src / w - 0.5).astype(int), 0, w_src - 1)
    ys = np.clip(np.round((np.arange(h) + 0.5) * h_src / h - 0.5).astype(int), 0, h_src - 1)
    return values[np.ix_(ys, xs)]
