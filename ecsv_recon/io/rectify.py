"""On-the-fly rectification of a sequence whose rig is not rectified (EuRoC, an unrectified ``rig.yaml``).

The pipeline works in the rectified left camera; :class:`Rectification` keeps what is needed
to bring its depth and poses back to the raw left camera, the plate's own pixel grid (its
``K_left`` and OpenCV distortion ``dist_left``). Both cameras share the centre; the rectified
one is turned by ``R1``: ``x_rect = R1 x_raw`` (camera coordinates, metres).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import resize_nearest
from ..rig import StereoRig
from ..sequence import StereoSequence


MIN_PLATE_KEPT = 0.5
"""A rectification that keeps less of the left plate than this is refused: rigs whose views
are a degree or two apart keep 80-95 % (EuRoC 79 %); a K_right in other units, or a rotation
in degrees read as radians, keeps a few percent."""


def opencv_dist(dist: np.ndarray) -> np.ndarray:
    """A rig's OpenCV distortion coefficients, five zeros for a rig without any (``dist`` of
    size 0), which not every OpenCV function takes."""
    return dist if dist.size else np.zeros(5)


def undistort_to_normalised(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Distorted pixel positions ``(N, 1, 2)`` -> undistorted normalised coordinates ``(N, 1, 2)``
    (``z = 1``), iterated to convergence (OpenCV's default stops after 5 iterations, which
    leaves visible errors in the corners of strongly distorted lenses)."""
    dist = opencv_dist(dist)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    eye = np.eye(3)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x: the criteria are a separate function's
        return cv2.undistortPointsIter(pixels, K, dist, eye, eye, criteria)
    return cv2.undistortPoints(pixels, K, dist, None, eye, eye, criteria)


def pixel_bands(w: int, h: int, pixels: int = 2**18) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """The pixel coordinates of a ``w`` x ``h`` grid, a band of about ``pixels`` at a time
    (bounded scratch memory on large plates): ``(first row, u, v)``, ``u, v`` float64
    ``(rows, w)``."""
    band = max(1, pixels // w)
    for r in range(0, h, band):
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(r, min(r + band, h), dtype=np.float64))
        yield r, u, v


@dataclass(frozen=True)
class Rectification:
    """The raw left camera of a rig rectified on the fly, against the rectified one.

    Attributes:
        raw: the rig as calibrated (``K_left``, ``dist_left``, ``width`` x ``height``).
        R1: ``(3, 3)`` raw left -> rectified left camera coordinates (``x_rect = R1 x_raw``).
        K_rect: ``(3, 3)`` intrinsics of the rectified left camera (same image size).
    """

    raw: StereoRig
    R1: np.ndarray
    K_rect: np.ndarray

    def to_dict(self) -> dict:
        """Plain data (``RUN/input/rectification.json``): the raw rig as in ``rig.yaml``, R1, K_rect."""
        return {"raw_rig": self.raw.to_dict(), "R1": np.asarray(self.R1).tolist(), "K_rect": np.asarray(self.K_rect).tolist()}

    @staticmethod
    def from_dict(data: dict, source: str | Path) -> "Rectification":
        """Inverse of :meth:`to_dict`; an :class:`InputError` naming ``source`` if malformed."""
        try:
            return Rectification(StereoRig.from_dict(data["raw_rig"], source), np.asarray(data["R1"], float).reshape(3, 3),
                                 np.asarray(data["K_rect"], float).reshape(3, 3))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed rectification record ({type(exc).__name__}: {exc})", source) from None

    @property
    def T_rect_raw(self) -> np.ndarray:
        """``(4, 4)`` rectified-from-raw left camera: ``T_w_raw = T_w_rect @ T_rect_raw``."""
        T = np.eye(4)
        T[:3, :3] = self.R1
        return T

    def rectified_positions(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Raw left pixels ``u, v`` (any shape) -> their position ``x, y`` in the rectified image
        (float32 pixels, centres at integers), ``z_raw / z_rect`` of the point each sees
        (float32), and whether that position is unknown (bool: outside the rectified image, or
        where the lens model cannot be inverted, 0.05 px or more off when projected back)."""
        w, h = self.raw.width, self.raw.height
        pix = np.stack([np.ravel(u), np.ravel(v)], -1).astype(np.float64)
        K, dist = self.raw.K_left, opencv_dist(self.raw.dist_left)
        xn = undistort_to_normalised(pix.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
        rays = np.concatenate([xn, np.ones((len(xn), 1))], 1)
        back = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
        rays = rays @ self.R1.T  # R1 [xn, yn, 1]
        ahead = rays[:, 2] > 1e-9
        proj = np.where(ahead[:, None], rays / np.where(ahead, rays[:, 2], 1.0)[:, None], -1e6) @ self.K_rect.T
        shape = np.shape(u)
        scale = np.where(ahead, 1.0 / np.where(ahead, rays[:, 2], 1.0), 1.0)
        x, y, scale = (a.reshape(shape).astype(np.float32) for a in (proj[:, 0], proj[:, 1], scale))
        unknown = ~(np.linalg.norm(back - pix, axis=1) < 0.05).reshape(shape) | ~ahead.reshape(shape)
        unknown |= (x < -0.5) | (x > w - 0.5) | (y < -0.5) | (y > h - 0.5)
        return x, y, scale, unknown

    @cached_property
    def raw_pixels_in_rectified(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`rectified_positions` of every raw pixel, ``(H, W)`` each (in bands of rows, so
        a 4K plate needs tens of MB of scratch, not GB)."""
        parts = [self.rectified_positions(u, v) for _, u, v in pixel_bands(self.raw.width, self.raw.height)]
        return tuple(np.concatenate(p) for p in zip(*parts))

    def plate_kept_share(self, samples: int = 8192) -> float:
        """Share of the raw left plate inside the rectified frames, from the centres of about
        ``samples`` equal cells of the plate, cheap enough for a check at opening."""
        w, h = self.raw.width, self.raw.height
        k = np.sqrt(samples / (w * h))
        nx, ny = max(2, min(w, round(w * k))), max(2, min(h, round(h * k)))
        u, v = np.meshgrid((np.arange(nx) + 0.5) * w / nx - 0.5, (np.arange(ny) + 0.5) * h / ny - 0.5)  # cell centres
        return float(1.0 - self.rectified_positions(u, v)[3].mean())

    @cached_property
    def rectified_from_raw(self) -> tuple[np.ndarray, np.ndarray]:
        """Per rectified pixel its raw position ``x, y`` (float32 ``(H, W)``): the left image's
        rectification maps."""
        return cv2.initUndistortRectifyMap(self.raw.K_left, opencv_dist(self.raw.dist_left), self.R1, self.K_rect,
                                           (self.raw.width, self.raw.height), cv2.CV_32FC1)

    def rectify_left(self, image: np.ndarray) -> np.ndarray:
        """The raw left image (any channels) as the rectified left camera sees it (bilinear)."""
        return cv2.remap(image, *self.rectified_from_raw, cv2.INTER_LINEAR)

    @cached_property
    def _rectified_z_scale(self) -> np.ndarray:
        """Per rectified pixel ``z_rect / z_raw`` of the point it sees (float32 ``(H, W)``)."""
        u, v = np.meshgrid(np.arange(self.raw.width, dtype=np.float64), np.arange(self.raw.height, dtype=np.float64))
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(self.K_rect).T @ self.R1  # R1^T K^-1 [u v 1]
        return (1.0 / rays[..., 2]).astype(np.float32)

    def rectify_depth(self, depth: np.ndarray) -> np.ndarray:
        """z-depth of the raw left camera ``(H, W)`` (metres, 0 = none; any size of the plate's
        aspect, read at the plate's size) -> that of the rectified left camera: each rectified
        pixel takes the depth of the raw pixel on its ray (nearest, so edges stay edges),
        rescaled from the raw camera's z axis to the rectified one's."""
        (x, y), scale = self.rectified_from_raw, self._rectified_z_scale
        if depth.shape != x.shape:
            depth = resize_nearest(depth, (self.raw.width, self.raw.height))
        z = cv2.remap(depth.astype(np.float32), x, y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        return np.where(z > 0, z * scale, 0.0).astype(np.float32)

    def to_raw_grid(self, depth: np.ndarray, confidence: np.ndarray | None = None,
                    max_rel_step: float = 0.05) -> tuple[np.ndarray, np.ndarray | None]:
        """Rectified left z-depth ``(H, W)`` (metres, 0 = none) and its confidence -> those of
        the raw left camera on its own (distorted) pixel grid, same size.

        Each raw pixel reads the depth where its ray meets the rectified image: bilinear where
        the four pixels around it agree within ``max_rel_step`` (relative), else the nearest
        one, so a depth edge stays a step instead of a ramp of depths between both sides. Its z
        is then rescaled to the raw camera's axis. Raw pixels whose ray leaves the rectified
        image (its ``alpha=0`` crop) take the depth of the nearest border pixel, confidence 0.
        """
        h, w = depth.shape
        if (w, h) != (self.raw.width, self.raw.height):
            raise ValueError(f"depth {w}x{h} is not on the rectified source grid {self.raw.width}x{self.raw.height}")
        i00, fx, fy, near, scale, unknown = self._raw_taps
        flat = depth.ravel()
        taps = [flat.take(i00), flat.take(i00 + 1), flat.take(i00 + w), flat.take(i00 + w + 1)]
        lo, hi = np.minimum.reduce(taps), np.maximum.reduce(taps)
        smooth = (lo > 0) & (hi <= lo * (1 + max_rel_step))

        def sample(img: np.ndarray, t: list[np.ndarray]) -> np.ndarray:
            bil = (1 - fy) * ((1 - fx) * t[0] + fx * t[1]) + fy * ((1 - fx) * t[2] + fx * t[3])
            return np.where(smooth, bil, img.ravel().take(near)).reshape(h, w).astype(np.float32)

        out = (sample(depth, taps) * scale).astype(np.float32)
        if confidence is None:
            return out, None
        c = confidence.ravel()
        conf = sample(confidence, [c.take(i00), c.take(i00 + 1), c.take(i00 + w), c.take(i00 + w + 1)])
        return out, np.where(unknown, 0.0, conf).astype(np.float32)

    @cached_property
    def _raw_taps(self) -> tuple[np.ndarray, ...]:
        """For :meth:`to_raw_grid`, per raw pixel (flat): the index of the top-left of the four
        rectified pixels around its position, the bilinear weights ``fx, fy``, the index of the
        nearest of the four, and (``(H, W)``) the z scale and the unknown mask."""
        w, h = self.raw.width, self.raw.height
        x, y, scale, unknown = self.raw_pixels_in_rectified
        x, y = np.clip(x, 0, w - 1).ravel(), np.clip(y, 0, h - 1).ravel()
        x0 = np.minimum(x.astype(np.int64), w - 2)  # floor: x >= 0
        y0 = np.minimum(y.astype(np.int64), h - 2)
        fx, fy = x - x0, y - y0
        near = (y0 + (fy >= 0.5)) * w + x0 + (fx >= 0.5)
        return y0 * w + x0, fx, fy, near, scale, unknown


def attach_rectification(seq: StereoSequence, source: Path) -> Rectification:
    """Make ``seq`` yield rectified frames; its rig becomes the rectified rig and
    ``seq.rectification`` (returned) keeps the raw left camera.

    Frames keep their size; ``alpha=0`` crops to valid pixels. ``source`` names the
    calibration file in errors.
    """
    raw = seq.rig
    size = (raw.width, raw.height)
    R = raw.T_rl[:3, :3]
    t = raw.T_rl[:3, 3].reshape(3, 1).copy()
    d_r = opencv_dist(raw.dist_right)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
        raw.K_left, opencv_dist(raw.dist_left), raw.K_right, d_r, size, R, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
    )
    rect = Rectification(raw, R1, P1[:3, :3].copy())
    kept = rect.plate_kept_share()
    if kept < MIN_PLATE_KEPT:
        raise InputError(f"rectifying this rig keeps {100 * kept:.0f} % of the left plate: the calibration does not "
                         "describe these views (check K_right against K_left, dist, and T_right_left's rotation "
                         "and units)", source)
    maps_r = cv2.initUndistortRectifyMap(raw.K_right, d_r, R2, P2, size, cv2.CV_32FC1)
    baseline = -P2[0, 3] / P2[0, 0]
    seq.rig = StereoRig.rectified_pair(P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], baseline, *size).validate(source)

    def rectify(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return rect.rectify_left(left), cv2.remap(right, maps_r[0], maps_r[1], cv2.INTER_LINEAR)

    seq.transform = rectify
    seq.notes.append("rectified on the fly (OpenCV stereoRectify)")
    seq.rectification = rect
    if seq.gt_poses is not None:  # world-from-raw-left -> world-from-rectified-left
        seq.gt_poses = seq.gt_poses @ np.linalg.inv(seq.rectification.T_rect_raw)
    if seq.gt_depth_paths is not None:
        seq.depth_transform = rect.rectify_depth
    return seq.rectification
