"""On-the-fly rectification of a sequence whose rig is not rectified (EuRoC, an unrectified ``rig.yaml``)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..rig import StereoRig
from ..sequence import StereoSequence


def attach_rectification(seq: StereoSequence, source: Path) -> np.ndarray:
    """Make ``seq`` yield rectified frames; its rig becomes the rectified rig. Returns R1.

    ``R1`` (3, 3) rotates raw left-camera coordinates into the rectified left camera's
    (``x_rect = R1 x_raw``); frames keep their size, ``alpha=0`` crops to valid pixels.
    ``source`` names the calibration file in errors.
    """
    raw = seq.rig
    size = (raw.width, raw.height)
    R = raw.T_rl[:3, :3]
    t = raw.T_rl[:3, 3].reshape(3, 1).copy()
    d_l = raw.dist_left if raw.dist_left.size else np.zeros(5)
    d_r = raw.dist_right if raw.dist_right.size else np.zeros(5)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
        raw.K_left, d_l, raw.K_right, d_r, size, R, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
    )
    maps_l = cv2.initUndistortRectifyMap(raw.K_left, d_l, R1, P1, size, cv2.CV_32FC1)
    maps_r = cv2.initUndistortRectifyMap(raw.K_right, d_r, R2, P2, size, cv2.CV_32FC1)
    baseline = -P2[0, 3] / P2[0, 0]
    seq.rig = StereoRig.rectified_pair(P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], baseline, *size).validate(source)

    def rectify(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (
            cv2.remap(left, maps_l[0], maps_l[1], cv2.INTER_LINEAR),
            cv2.remap(right, maps_r[0], maps_r[1], cv2.INTER_LINEAR),
        )

    seq.transform = rectify
    seq.notes.append("rectified on the fly (OpenCV stereoRectify)")
    R1_4 = np.eye(4)
    R1_4[:3, :3] = R1
    if seq.gt_poses is not None:  # world-from-raw-left -> world-from-rectified-left
        seq.gt_poses = seq.gt_poses @ R1_4.T
    if seq.gt_depth_paths is not None:
        seq.depth_transform = _depth_rectifier(maps_l, R1, P1[:3, :3], size)
    return R1


def _depth_rectifier(maps: tuple[np.ndarray, np.ndarray], R1: np.ndarray, K_rect: np.ndarray,
                     size: tuple[int, int]):
    """GT z-depth of the raw left camera ``(H, W)`` -> that of the rectified left camera: each
    rectified pixel takes the depth of the raw pixel on its ray (nearest, so edges stay edges)
    and rescales it from the raw camera's z axis to the rectified one's (same centre, rotated:
    ``z_rect = z_raw / (R1^T K_rect^-1 [u, v, 1])_z``)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K_rect).T @ R1  # rows: R1^T K^-1 [u v 1]
    scale = (1.0 / rays[..., 2]).astype(np.float32)

    def rectify_depth(depth: np.ndarray) -> np.ndarray:
        z = cv2.remap(depth.astype(np.float32), maps[0], maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=0.0)
        return np.where(z > 0, z * scale, 0.0).astype(np.float32)

    return rectify_depth
