"""The stereo rig: two pinhole cameras and the right-from-left extrinsic.

See :mod:`ecsv_recon.geometry` for the conventions (metres, pixel centres, ``T_rl``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from .errors import InputError
from .geometry import invert_pose, is_rigid

RIG_FORMAT = "ecsv-recon-rig/1"
MAX_SKEW = 1e-4
"""Largest skew ``K[0, 1]`` accepted, as a share of fx (a rounding residue of a calibration
tool; the exports' camera models have no skew)."""


RIG_KEYS = ("format", "image_size", "rectified", "left", "right", "T_right_left", "baseline_m")
"""The keys of ``rig.yaml`` (:meth:`StereoRig.to_dict`); ``baseline_m`` is informative and
must agree with ``T_right_left``."""
CAMERA_KEYS = ("K", "dist")
DIST_SIZES = (0, 4, 5, 8, 12, 14)
"""Lengths of an OpenCV distortion vector (0: none)."""
MAX_BASELINE_M = 5.0
"""Baselines beyond this (metres) are refused: wide driving rigs are ~0.5-1.5 m, and a
baseline in millimetres (120 for 12 cm) would make every depth 1000x too far."""


OFF_CENTRE = 0.2
"""A principal point further than this share of the image size from its centre gets a warning:
the sign of intrinsics calibrated at another resolution than the frames (the common mistake:
at half or 1.5x the frames' size it lies at 25 % or more)."""
MAX_RECTIFIED_ROTATION_DEG = 0.06
"""A rectified rig's views may turn against each other by at most this (about 1e-3 rad, a
rounding residue): more means the frames are not rectified."""
MAX_OFF_AXIS = 0.01
"""A rectified rig's right camera may sit off the x axis by at most this share of the baseline
(KITTI's colour pair: 0.6 %, from the projection matrices' y and z offsets): a vertical
disparity of 1 % of the horizontal one."""


def _check_keys(data: dict, known: tuple[str, ...], prefix: str, source: str | Path) -> None:
    """Raise :class:`InputError` for a key of ``data`` not in ``known``, with the nearest known one."""
    import difflib

    for key in data:
        if key not in known:
            near = difflib.get_close_matches(str(key), known, n=1, cutoff=0.5)
            hint = f" (did you mean '{prefix}{near[0]}'?)" if near else f" (known: {', '.join(known)})"
            raise InputError(f"unknown key '{prefix}{key}'{hint}", source)


@dataclass(frozen=True)
class StereoRig:
    """A calibrated stereo pair.

    Attributes:
        K_left, K_right: ``(3, 3)`` intrinsics in pixels.
        width, height: image size in pixels (both views).
        T_rl: ``(4, 4)`` right-from-left transform: ``X_right = T_rl @ X_left`` (metres).
        dist_left, dist_right: OpenCV distortion coefficients (empty if none).
        rectified: True if the pair is row-aligned (``T_rl`` a pure x shift,
            equal intrinsics), so that disparity is along image rows.
    """

    K_left: np.ndarray
    K_right: np.ndarray
    width: int
    height: int
    T_rl: np.ndarray
    dist_left: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dist_right: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rectified: bool = True

    @property
    def rectification_residue(self) -> tuple[float, float]:
        """``(rotation between the views in degrees, distance of the right camera from the left
        one's x axis in metres)``: both 0 for a row-aligned pair."""
        angle = math.degrees(math.acos(np.clip((np.trace(self.T_rl[:3, :3]) - 1) / 2, -1.0, 1.0)))
        return angle, float(np.abs(self.T_lr[1:3, 3]).max())

    @property
    def row_aligned(self) -> bool:
        """True when matches lie on the same image row: ``rectified``, no rotation between
        the views and the right camera shifted along x (within :data:`MAX_RECTIFIED_ROTATION_DEG`
        and :data:`MAX_OFF_AXIS`; :meth:`validate` refuses a rectified rig beyond them)."""
        angle, off_axis = self.rectification_residue
        return bool(self.rectified and angle <= MAX_RECTIFIED_ROTATION_DEG and off_axis <= MAX_OFF_AXIS * self.baseline)

    @property
    def baseline(self) -> float:
        """Distance between the optical centres in metres."""
        return float(np.linalg.norm(self.T_rl[:3, 3]))

    @property
    def focal(self) -> float:
        """Horizontal focal length of the left camera in pixels (``f`` in ``D = f B / d``)."""
        return float(self.K_left[0, 0])

    @property
    def T_lr(self) -> np.ndarray:
        """Left-from-right transform."""
        return invert_pose(self.T_rl)

    def scaled(self, width: int, height: int) -> "StereoRig":
        """The same rig for images resized to ``width x height`` (pixel-centre exact)."""
        sx, sy = width / self.width, height / self.height
        return StereoRig(
            _scale_K(self.K_left, sx, sy),
            _scale_K(self.K_right, sx, sy),
            width,
            height,
            self.T_rl.copy(),
            self.dist_left.copy(),
            self.dist_right.copy(),
            self.rectified,
        )

    def validate(self, source: str | Path) -> "StereoRig":
        """Raise :class:`InputError` naming ``source`` if the rig is not usable."""
        for name, K in (("left", self.K_left), ("right", self.K_right)):
            if K.shape != (3, 3) or not np.all(np.isfinite(K)):
                raise InputError(f"{name} intrinsics are not a finite 3x3 matrix", source)
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                raise InputError(
                    f"{name} focal length must be positive (fx={K[0, 0]:g}, fy={K[1, 1]:g})",
                    source,
                )
            if abs(K[0, 1]) > MAX_SKEW * K[0, 0] or K[1, 0] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)):
                raise InputError(f"{name}.K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), not "
                                 f"{np.array2string(K, separator=', ')}".replace("\n", ""), source)
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"image size {self.width}x{self.height} is not positive", source)
        for name, dist in (("left", self.dist_left), ("right", self.dist_right)):
            if dist.ndim != 1 or dist.size not in DIST_SIZES:
                given = f"{dist.size}" + ("" if dist.ndim == 1 else f" in shape {list(dist.shape)}")
                raise InputError(f"{name}.dist must be a flat list of 4, 5, 8, 12 or 14 numbers (OpenCV's k1, k2, "
                                 f"p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tx, ty]]]]), not {given}", source)
            if not np.all(np.isfinite(dist)):
                raise InputError(f"{name}.dist holds a value that is not a finite number: {dist.tolist()}", source)
        if self.rectified:
            for name, dist in (("left", self.dist_left), ("right", self.dist_right)):
                if np.any(dist != 0):
                    raise InputError(f"rectified: true, but {name}.dist is not zero: rectified frames have no "
                                     "distortion; remove dist, or set 'rectified: false' if the frames are the "
                                     "cameras' own (they are then undistorted and rectified on the fly)", source)
        if not is_rigid(self.T_rl, tol=1e-3):
            raise InputError("right-from-left extrinsic is not a finite rigid transform", source)
        b = self.baseline
        if not math.isfinite(b) or b <= 1e-6:
            raise InputError(f"stereo baseline is {b:g} m; it must be positive", source)
        if b > MAX_BASELINE_M:
            raise InputError(f"stereo baseline is {b:g} m, more than any video stereo rig "
                             f"({MAX_BASELINE_M:g} m): calibration takes metres; is it in millimetres?", source)
        if self.rectified:
            gap = np.abs(self.K_left - self.K_right).max()
            if gap > 1e-3 * max(1.0, abs(float(self.K_left[0, 0]))):
                raise InputError(
                    "a rectified rig needs the same left and right intrinsics (the largest "
                    f"difference is {gap:g} px), since depth is f*B/d along rows; "
                    "for a raw pair set 'rectified: false' to rectify it on the fly",
                    source,
                )
        # The right camera sits at C_r = -R^T t in left coordinates; for a rectified rig
        # (and for any rig the stereo network can use) it must be to the right.
        c_right = self.T_lr[:3, 3]
        if abs(c_right[0]) < np.abs(c_right[1:]).max():
            raise InputError(f"the right camera is not beside the left one (it sits at x, y, z = "
                             f"{c_right[0] + 0:.3f}, {c_right[1] + 0:.3f}, {c_right[2] + 0:.3f} m): only side-by-side "
                             "stereo is supported, not a vertical or forward pair", source)
        if self.rectified and not self.row_aligned:
            angle, off_axis = self.rectification_residue
            raise InputError(
                f"rectified: true, but T_right_left is not a pure x shift (rotation {angle:.3g} deg, right "
                f"camera {off_axis:.3g} m off the x axis): rectified frames need one; for raw frames set "
                f"'rectified: false' (rectified on the fly), for frames already rectified the x shift alone "
                f"(translation [{-b:g}, 0, 0], no rotation)", source)
        if self.rectified and c_right[0] <= 0:
            raise InputError(
                "the right camera is to the left of the left camera "
                f"(x = {c_right[0]:.3f} m): left and right views look swapped",
                source,
            )
        return self

    def calibration_warnings(self) -> list[str]:
        """Doubts about the intrinsics that do not make the rig unusable: a principal point further
        than :data:`OFF_CENTRE` of the image from its centre, the sign of intrinsics calibrated
        at another resolution than the frames' (depth then off by the ratio) unless the frames are
        a crop."""
        out = []
        for name, K in (("left", self.K_left), ("right", self.K_right)):
            cx, cy = float(K[0, 2]), float(K[1, 2])
            if abs(cx + 0.5 - self.width / 2) > OFF_CENTRE * self.width or \
                    abs(cy + 0.5 - self.height / 2) > OFF_CENTRE * self.height:
                w, h = 2 * cx + 1, 2 * cy + 1
                other = f" (it is the centre of {w:.0f}x{h:.0f} frames)" if min(w, h) >= 1 else ""
                out.append(f"the {name} principal point ({cx:g}, {cy:g}) is far from the centre of the "
                           f"{self.width}x{self.height} frames{other}: K and image_size must be those of the frames' "
                           "own resolution (scale K by the ratio of the sizes); for a crop this is expected")
        return out

    def to_dict(self) -> dict:
        """Plain-data form written to ``rig.yaml``."""
        return {
            "format": RIG_FORMAT,
            "image_size": [int(self.width), int(self.height)],
            "rectified": bool(self.rectified),
            "left": {"K": self.K_left.tolist(), "dist": self.dist_left.tolist()},
            "right": {"K": self.K_right.tolist(), "dist": self.dist_right.tolist()},
            "T_right_left": self.T_rl.tolist(),
            "baseline_m": self.baseline,
        }

    @staticmethod
    def from_dict(data: dict, source: str | Path) -> "StereoRig":
        """Inverse of :meth:`to_dict`; raises :class:`InputError` naming ``source`` for a
        missing, unknown (a typo would be dropped silently) or contradictory key."""
        _check_keys(data, RIG_KEYS, "", source)
        for side in ("left", "right"):
            if isinstance(data.get(side), dict):
                _check_keys(data[side], CAMERA_KEYS, f"{side}.", source)
        for key in ("image_size", "left", "right", "T_right_left"):
            if key not in data:
                raise InputError(f"missing key '{key}'", source)
        for side in ("left", "right"):
            if isinstance(data[side], dict) and "K" not in data[side]:
                raise InputError(f"missing key '{side}.K' (the camera matrix)", source)
        fmt = data.get("format", RIG_FORMAT)
        if fmt != RIG_FORMAT:
            raise InputError(f"format {fmt!r} is not {RIG_FORMAT!r}, the rig format this ecsv-recon reads", source)
        rectified = data.get("rectified", True)
        if not isinstance(rectified, bool):
            raise InputError(f"'rectified' must be true or false, not {rectified!r}", source)
        size = data["image_size"]
        if not (isinstance(size, (list, tuple)) and len(size) == 2
                and all(isinstance(x, int) and not isinstance(x, bool) for x in size)):
            raise InputError(f"image_size must be [width, height] in whole pixels, not {size!r}", source)
        for side in ("left", "right"):
            dist = data[side].get("dist") if isinstance(data[side], dict) else None
            if dist is not None and not (isinstance(dist, (list, tuple))
                                         and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in dist)):
                raise InputError(f"{side}.dist must be a flat list of numbers (OpenCV's k1, k2, p1, p2[, k3...]), "
                                 f"not {dist!r}", source)
        try:
            w, h = size
            rig = StereoRig(
                np.asarray(data["left"]["K"], dtype=np.float64),
                np.asarray(data["right"]["K"], dtype=np.float64),
                w,
                h,
                np.asarray(data["T_right_left"], dtype=np.float64),
                np.asarray(data["left"].get("dist", []) or [], dtype=np.float64),
                np.asarray(data["right"].get("dist", []) or [], dtype=np.float64),
                rectified,
            )
        except (TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"malformed rig file ({type(exc).__name__}: {exc})", source) from None
        if rig.T_rl.shape != (4, 4):
            raise InputError("T_right_left must be a 4x4 matrix", source)
        rig.validate(source)
        stated = data.get("baseline_m")
        if stated is not None:
            if not isinstance(stated, (int, float)) or isinstance(stated, bool):
                raise InputError(f"baseline_m must be a number, not {stated!r}", source)
            if abs(float(stated) - rig.baseline) > 0.01 * rig.baseline:
                raise InputError(f"baseline_m {stated:g} contradicts T_right_left, whose translation is "
                                 f"{rig.baseline:g} m (the one used); fix or remove baseline_m", source)
        return rig

    def save(self, path: str | Path) -> None:
        """Write ``rig.yaml`` atomically."""
        from .io.atomic import atomic_write_text

        atomic_write_text(path, yaml.safe_dump(self.to_dict(), sort_keys=False))

    @staticmethod
    def load(path: str | Path) -> "StereoRig":
        """Read a ``rig.yaml`` written by :meth:`save` (or by hand)."""
        path = Path(path)
        if not path.is_file():
            raise InputError("rig file not found", path)
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise InputError(f"not valid YAML ({str(exc).splitlines()[0]})", path) from None
        if not isinstance(data, dict):
            raise InputError("rig file must be a YAML mapping", path)
        return StereoRig.from_dict(data, path)

    @staticmethod
    def rectified_pair(
        fx: float, fy: float, cx: float, cy: float, baseline: float, width: int, height: int
    ) -> "StereoRig":
        """A rectified rig: equal intrinsics, right camera ``baseline`` metres along +x."""
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
        T = np.eye(4)
        T[0, 3] = -baseline
        return StereoRig(K, K.copy(), int(width), int(height), T)


def _scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing by ``(sx, sy)`` under the pixel-centre convention."""
    K = K.copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K
