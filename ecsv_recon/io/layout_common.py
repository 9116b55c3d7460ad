"""Parts shared by the layout readers: frame lists, timestamps, GT poses, ``rig.yaml``."""

from __future__ import annotations

import re
from decimal import Decimal
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..rig import StereoRig
from ..sequence import ImagePairSource
from ..traj.io import read_kitti_poses, read_timestamps
from .images import IMAGE_SUFFIXES, read_image
from .text import read_text

DEFAULT_FPS = 10.0
#: larger numbers in a calibration are a typo or a corrupt file (fx of 1e4 px times a 10 m baseline is 1e5)
MAX_CALIB_VALUE = 1e9


def frame_order(path: Path) -> tuple[list[str | Decimal], str]:
    """Sort key of a frame file: its name with every number (digits, with a decimal fraction if
    one follows) compared by value, so ``2.png`` comes before ``10.png`` as ``000002.png`` before
    ``000010.png``, and ``1403636579.2.png`` before ``1403636579.15.png``."""
    parts = re.split(r"(\d+(?:\.\d+)?)", path.name)
    return [Decimal(t) if i % 2 else t for i, t in enumerate(parts)], path.name


def list_images(folder: Path) -> list[Path]:
    """The image files of ``folder`` in frame order (:func:`frame_order`; dot-files skipped);
    any other file is an error."""
    if not folder.is_dir():
        raise InputError("image folder not found", folder)
    files = sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")), key=frame_order)
    images = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
    others = [p for p in files if p.suffix.lower() not in IMAGE_SUFFIXES]
    if others:
        raise InputError("not an image file among the frames (remove it or move it away)", others[0])
    if not images:
        raise InputError("no image files", folder)
    seen: dict[tuple, Path] = {}
    for p in images:  # 3.jpg beside 3.png, or 3.png beside 003.png: one frame twice
        number = tuple(frame_order(Path(p.stem))[0])
        if number in seen:
            raise InputError(f"{seen[number].name} and {p.name} are the same frame (keep one of them)", folder)
        seen[number] = p
    return images


def image_pairs(left_dir: Path, right_dir: Path) -> ImagePairSource:
    """Left/right image pairs of two folders, matched by position; names must agree."""
    left, right = list_images(left_dir), list_images(right_dir)
    if len(left) != len(right):
        missing = sorted({p.stem for p in left} ^ {p.stem for p in right})
        which = f" (without a partner: {', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''})" if missing else ""
        raise InputError(
            f"{len(left)} left frames but {len(right)} right frames in {right_dir}{which}", left_dir
        )
    for a, b in zip(left, right):
        if a.stem != b.stem:
            raise InputError(f"left and right frame names differ ({a.name} vs {b.name})", b)
    return ImagePairSource(left, right)


def first_frame_size(source: ImagePairSource) -> tuple[int, int]:
    """``(width, height)`` in pixels of the first left image."""
    img = read_image(source.left_paths[0])
    return img.shape[1], img.shape[0]


def optional_poses(path: Path, n: int, times: np.ndarray) -> np.ndarray | None:
    """GT ``poses.txt`` of the sequence folder: ``(n, 4, 4)`` ``T_wc``, exactly one row per frame
    (a row of ``nan``: no GT pose for that frame, as an ingested EuRoC clip whose ground truth
    starts late has), or an error."""
    return read_kitti_poses(path, expected=n, timestamps=times, allow_missing=True) if path.is_file() else None


def timestamps(path: Path, n: int, fps: float = DEFAULT_FPS) -> tuple[np.ndarray, list[str]]:
    """``(n,)`` seconds from a times file, else ``i / fps`` with a note saying so."""
    if path.is_file():
        return read_timestamps(path, n), []
    return np.arange(n, dtype=np.float64) / fps, [f"no {path.name}: timestamps assume {fps:g} fps"]


def load_rig(path: Path) -> StereoRig:
    """A ``rig.yaml`` (text, values below :data:`MAX_CALIB_VALUE`), as a :class:`StereoRig`."""
    if path.is_file():
        read_text(path, "rig file")  # a binary file: one clear line, not a decoder traceback
    rig = StereoRig.load(path)
    for name, M in (("left K", rig.K_left), ("right K", rig.K_right), ("T_right_left", rig.T_rl)):
        if np.abs(M).max() > MAX_CALIB_VALUE:
            raise InputError(f"{name} has a value out of range ({np.abs(M).max():g} > {MAX_CALIB_VALUE:g})", path)
    return rig
