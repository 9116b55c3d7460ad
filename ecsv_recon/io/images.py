"""Image reading and writing with clear errors.

Images come back as uint8 ``(H, W)`` grey or ``(H, W, 3)`` RGB. 16-bit frames are scaled
to 8 bits (not truncated) from their bit depth: 16 unless the caller knows better (a 12-bit
camera stores 0-4095 in a 16-bit PNG; :func:`sensor_bits` tells); an alpha channel is dropped.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, OutputError
from .atomic import atomic_path

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp")


SENSOR_BITS = (10, 12, 14, 16)
"""Bit depths a 16-bit image file may hold (the values right-aligned: 0 .. 2**bits - 1)."""


def read_image(path: str | Path, bits: int = 16) -> np.ndarray:
    """Read one frame as uint8 grey ``(H, W)`` or RGB ``(H, W, 3)``; a 16-bit file is scaled
    by ``255 / (2**bits - 1)`` (and clipped).

    Raises:
        InputError: the file is missing, not an image, or truncated.
    """
    img = _decode(Path(path))
    if img.dtype == np.uint16:
        img = np.minimum(img.astype(np.float32) * (255.0 / (2**bits - 1)) + 0.5, 255.0).astype(np.uint8)
    elif img.dtype in (np.float32, np.float64):
        img = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(f"unsupported pixel type {img.dtype}", path)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        else:
            raise InputError(f"unsupported channel count {img.shape[2]}", path)
    return np.ascontiguousarray(img)


def read_depth_npy(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A ``.npy`` depth map (metres) as ``(H, W)`` float32; ``shape``: the ``(H, W)`` it must have.

    Raises:
        InputError: naming ``path``, for a file numpy cannot read as one plain array, a
            non-real dtype, not two dimensions, or another shape than ``shape``.
    """
    path = Path(path)
    try:
        depth = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError):
        raise InputError("not a readable .npy depth map (corrupt, truncated or not a numpy file)", path) from None
    if not isinstance(depth, np.ndarray):  # an .npz archive under an .npy name
        depth.close()
        raise InputError("not a .npy depth map (a zip of arrays, .npz)", path)
    real = np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)
    if not real or depth.ndim != 2 or (shape is not None and depth.shape != tuple(shape)):
        need = f"{shape[0]}x{shape[1]} (rows x columns)" if shape is not None else "two dimensions"
        raise InputError(f"depth map is {depth.dtype} {depth.shape}, it must be real numbers of {need}", path)
    return depth.astype(np.float32)


def _decode(path: Path) -> np.ndarray:
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise InputError("image file not found", path)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputError("not a readable image (corrupt, truncated or not an image)", path)
    return img


SENSOR_BITS_SAMPLES = 64
"""Frames per view :func:`sensor_bits` decodes at most (evenly spaced, first and last among them)."""


def sensor_bits(views: list[list[Path]]) -> int:
    """The bit depth of a clip's 16-bit frames: the smallest of :data:`SENSOR_BITS` that holds
    the largest value of up to :data:`SENSOR_BITS_SAMPLES` evenly spaced frames of each view
    (one decision for the whole clip, so brightness does not jump between frames, and one
    that a clip starting and ending in dim light does not get from its dim frames). A view
    whose first file is 8-bit is not 16-bit (it is not read further); 16 if no view is."""
    peak, any16 = 0, False
    for paths in views:
        first = _decode(Path(paths[0])) if paths else None
        if first is None or first.dtype != np.uint16:
            continue
        any16, peak = True, max(peak, int(first.max()))
        for k in np.unique(np.linspace(0, len(paths) - 1, min(len(paths), SENSOR_BITS_SAMPLES)).round().astype(int))[1:]:
            img = _decode(Path(paths[k]))  # the samples after the first
            if img.dtype == np.uint16:
                peak = max(peak, int(img.max()))
    return next(b for b in SENSOR_BITS if peak < 2**b) if any16 else 16


def to_gray(img: np.ndarray) -> np.ndarray:
    """uint8 ``(H, W)`` grey view of an ``(H, W)`` or ``(H, W, 3)`` RGB image."""
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def to_rgb(img: np.ndarray) -> np.ndarray:
    """uint8 ``(H, W, 3)`` RGB of a grey or RGB image (grey replicated)."""
    return np.repeat(img[:, :, None], 3, axis=2) if img.ndim == 2 else img


def write_image(path: str | Path, img: np.ndarray) -> None:
    """Write a grey/RGB uint8 or uint16 image atomically (format from the suffix)."""
    path = Path(path)
    out = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(path.suffix, out)
        if not ok:
            raise OutputError("could not encode the image in this format", path)
        buf.tofile(tmp)
