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
    return R1
