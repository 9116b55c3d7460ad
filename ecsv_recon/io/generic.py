"""Writer for the generic layout (``left/ right/ rig.yaml`` + optional GT), which
:func:`ecsv_recon.io.readers.open_sequence` reads back as layout ``generic``."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..rig import StereoRig
from .atomic import atomic_path, atomic_write_text
from .images import write_image
from ..traj.io import format_times, write_kitti_poses


def frame_name(index: int) -> str:
    """File stem of frame ``index``: six digits, e.g. ``000042``."""
    return f"{index:06d}"


def write_generic_sequence(
    out: str | Path,
    rig: StereoRig,
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    timestamps: np.ndarray,
    poses: np.ndarray | None = None,
    depths: Iterable[np.ndarray] | None = None,
) -> Path:
    """Write a stereo sequence in the generic layout and return its folder.

    Args:
        frames: ``(left, right)`` uint8 images, one pair per frame.
        timestamps: ``(N,)`` seconds.
        poses: ``(N, 4, 4)`` ``T_wc`` of the left camera, written to ``poses.txt``.
        depths: per-frame left z-depth ``(H, W)`` float32 metres, written to ``depth/``.
    """
    out = Path(out)
    (out / "left").mkdir(parents=True, exist_ok=True)
    (out / "right").mkdir(parents=True, exist_ok=True)
    for i, (left, right) in enumerate(frames):
        write_image(out / "left" / f"{frame_name(i)}.png", left)
        write_image(out / "right" / f"{frame_name(i)}.png", right)
    if depths is not None:
        (out / "depth").mkdir(exist_ok=True)
        for i, depth in enumerate(depths):
            with atomic_path(out / "depth" / f"{frame_name(i)}.npy") as tmp:
                np.save(tmp, depth.astype(np.float32))
    atomic_write_text(out / "times.txt", format_times(timestamps))
    if poses is not None:
        write_kitti_poses(out / "poses.txt", poses)
    rig.save(out / "rig.yaml")  # last: its presence marks the folder as a sequence
    return out
