"""The stereo sequence type: a rig, lazily read frames, timestamps and optional ground truth.

Frames are read on demand (never all in memory). Poses are camera-to-world ``T_wc`` of
the left camera (see :mod:`ecsv_recon.geometry`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np

from .errors import InputError
from .io.images import read_depth_npy, read_image, sensor_bits
from .rig import StereoRig

if TYPE_CHECKING:
    from .io.rectify import Rectification


@dataclass(frozen=True)
class StereoFrame:
    """One stereo pair: uint8 images ``(H, W)`` or ``(H, W, 3)`` RGB, same size."""

    index: int
    timestamp: float
    left: np.ndarray
    right: np.ndarray


class FrameSource(Protocol):
    """Random access to raw stereo pairs (before any rectification)."""

    def __len__(self) -> int: ...

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray]: ...

    def describe(self, index: int, side: str = "left") -> str:
        """Where frame ``index`` of the ``left`` or ``right`` view comes from (for error messages)."""
        ...


@dataclass
class ImagePairSource:
    """Stereo pairs from two lists of image files (16-bit files scaled by the clip's bit
    depth, :func:`ecsv_recon.io.images.sensor_bits` of both views, found on first read)."""

    left_paths: list[Path]
    right_paths: list[Path]
    bits: int | None = None

    def __len__(self) -> int:
        return len(self.left_paths)

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        if self.bits is None:
            self.bits = sensor_bits([self.left_paths, self.right_paths])
        return read_image(self.left_paths[index], self.bits), read_image(self.right_paths[index], self.bits)

    def describe(self, index: int, side: str = "left") -> str:
        return str((self.right_paths if side == "right" else self.left_paths)[index])


@dataclass
class StereoSequence:
    """A calibrated stereo video.

    Attributes:
        root: folder (or file) the sequence was read from.
        layout: reader name (``kitti``, ``plain``, ``euroc``, ``generic``, ``video``).
        rig: the (rectified, if the reader rectifies) stereo rig the rest of the tool sees.
        source: raw frame access.
        timestamps: ``(N,)`` seconds, strictly increasing.
        gt_poses: ``(N, 4, 4)`` ground-truth ``T_wc`` of the left camera, or None.
        gt_depth_paths: per-frame ``.npy`` float32 z-depth (metres, 0 = none), or None.
        transform: optional per-pair transform applied after reading (rectification).
        depth_transform: optional transform of the GT depth read from ``gt_depth_paths`` (the
            same rectification: depth of the raw left camera -> of the rectified one).
        rectification: the raw left camera of a rig rectified on the fly
            (:class:`ecsv_recon.io.rectify.Rectification`), or None.
    """

    root: Path
    layout: str
    rig: StereoRig
    source: FrameSource
    timestamps: np.ndarray
    gt_poses: np.ndarray | None = None
    gt_depth_paths: list[Path] | None = None
    transform: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
    notes: list[str] = field(default_factory=list)
    depth_transform: Callable[[np.ndarray], np.ndarray] | None = None
    rectification: Rectification | None = None

    def __len__(self) -> int:
        return len(self.source)

    def frame(self, index: int) -> StereoFrame:
        """Read frame ``index`` (checked against the rig's image size)."""
        return self.frame_and_raw_left(index)[0]

    def frame_and_raw_left(self, index: int) -> tuple[StereoFrame, np.ndarray]:
        """:meth:`frame` ``index`` and its left image as read, before any rectification (the
        plate itself), from one read."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range 0..{len(self) - 1}")
        left, right = self.source.read(index)
        if left.shape[:2] != right.shape[:2]:
            odd = "left" if left.shape[:2] != (self.rig.height, self.rig.width) else "right"
            raise InputError(
                f"left and right frames differ in size ({left.shape[1]}x{left.shape[0]} vs "
                f"{right.shape[1]}x{right.shape[0]}; the {odd} one is not the rig's "
                f"{self.rig.width}x{self.rig.height})",
                self.source.describe(index, odd),
            )
        raw_left = left
        if self.transform is not None:
            left, right = self.transform(left, right)
        h, w = left.shape[:2]
        if (w, h) != (self.rig.width, self.rig.height):
            raise InputError(
                f"frame size {w}x{h} differs from the sequence's {self.rig.width}x{self.rig.height}",
                self.source.describe(index),
            )
        return StereoFrame(index, float(self.timestamps[index]), left, right), raw_left

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)

    def gt_depth(self, index: int, rectified: bool = True) -> np.ndarray | None:
        """Ground-truth left z-depth ``(H, W)`` float32 in metres (0 = none) of the rectified
        left camera (``rectified=False``: of the raw one, as stored), or None; an
        :class:`InputError` naming the file when it is not a map of the frames' size."""
        if self.gt_depth_paths is None:
            return None
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range 0..{len(self) - 1}")
        depth = read_depth_npy(self.gt_depth_paths[index], (self.rig.height, self.rig.width))
        return self.depth_transform(depth) if self.depth_transform is not None and rectified else depth

    @property
    def has_gt_poses(self) -> bool:
        return self.gt_poses is not None

    def summary(self) -> dict:
        """Plain-data description for ``ecsv-recon info`` (for a rig rectified on the fly also
        the raw left camera, as the exports describe it, and the share of its plate outside the
        rectified frames, where no depth is computed)."""
        K = self.rig.K_left
        return {
            "root": str(self.root),
            "layout": self.layout,
            "frames": len(self),
            "image_size": [self.rig.width, self.rig.height],
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "baseline_m": round(self.rig.baseline, 6),
            "rectified": self.rig.rectified,
            "rectified_on_the_fly": self.rectification is not None,
            "duration_s": float(self.timestamps[-1] - self.timestamps[0]) if len(self) else 0.0,
            "gt_poses": self.gt_poses is not None,
            "gt_depth": self.gt_depth_paths is not None,
            "notes": list(self.notes),
            **(self._raw_summary() if self.rectification is not None else {}),
        }

    def _raw_summary(self) -> dict:
        """The raw left camera of a rig rectified on the fly, and the share of its plate outside
        the rectified frames."""
        raw = self.rectification.raw
        K = raw.K_left
        return {"raw_left": {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                             "dist": [float(x) for x in raw.dist_left]},
                "raw_plate_outside_rectified": round(1.0 - self.rectification.plate_kept_share(), 4)}
