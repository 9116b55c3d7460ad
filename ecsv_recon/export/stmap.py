"""Lens-distortion ST maps of the raw left camera, for compositing (Nuke's ``STMap`` node).

An ST map is a float image whose pixel holds where to sample the input image, normalised:
``R = s = (x + 0.5) / W`` and ``G = t = 1 - (y + 0.5) / H``, with ``x, y`` our pixel
coordinates (centres at integers, y down), so ``s, t`` run from the image's bottom-left
corner as in Nuke; ``B`` is 0. Values outside ``[0, 1]`` sample outside the input.

- ``stmap_undistort.exr``: on the grid of the undistorted plate (the pinhole camera with the
  raw camera's ``K``, the plate's size), where to read the raw plate.
- ``stmap_redistort.exr``: on the raw plate's grid, where to read an undistorted image (a CG
  render through the exported camera's ``K`` and pose, no distortion) so it lines up with
  the plate and with the exported depth.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..io.atomic import atomic_path
from ..io.rectify import opencv_dist, pixel_bands, undistort_to_normalised


def undistort_positions(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel ``(H, W)`` of the undistorted image (``K``, ``size = (W, H)``): its position
    ``x, y`` in the raw, distorted plate (float32 pixels)."""
    x, y = cv2.initUndistortRectifyMap(K, opencv_dist(dist), None, K, size, cv2.CV_32FC1)
    return x, y


def redistort_positions(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel ``(H, W)`` of the raw plate: its position ``x, y`` in the undistorted image
    (float32 pixels; the lens model inverted by iteration)."""
    w, h = size
    xs, ys = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    for r, u, v in pixel_bands(w, h):
        xn = undistort_to_normalised(np.stack([u, v], -1).reshape(-1, 1, 2), K, dist).reshape(*u.shape, 2)
        xs[r:r + len(u)] = K[0, 0] * xn[..., 0] + K[0, 1] * xn[..., 1] + K[0, 2]
        ys[r:r + len(u)] = K[1, 1] * xn[..., 1] + K[1, 2]
    return xs, ys


def write_stmap(path: str | Path, x: np.ndarray, y: np.ndarray, input_size: tuple[int, int]) -> None:
    """Write positions ``x, y`` ``(H, W)`` (pixels of an input of ``input_size = (W, H)``) as
    an ST map EXR (float32 ``R, G, B``)."""
    import OpenEXR

    w, h = input_size
    s = ((np.asarray(x, np.float64) + 0.5) / w).astype(np.float32)
    t = (1.0 - (np.asarray(y, np.float64) + 0.5) / h).astype(np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, {"R": s, "G": t, "B": np.zeros_like(s)}) as f:
            f.write(str(tmp))


def read_stmap(path: str | Path, input_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """An ST map EXR back as pixel positions ``x, y`` ``(H, W)`` in an input of ``input_size``."""
    from .depth import read_depth_exr

    ch = read_depth_exr(path)
    s, t = (ch["RGB"][..., 0], ch["RGB"][..., 1]) if "RGB" in ch else (ch["R"], ch["G"])  # OpenEXR groups R, G, B
    w, h = input_size
    return s * w - 0.5, (1.0 - t) * h - 0.5


def write_lens_stmaps(folder: str | Path, K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> list[Path]:
    """``folder/stmap_undistort.exr`` and ``folder/stmap_redistort.exr`` of a camera with
    intrinsics ``K`` (3, 3) and OpenCV distortion ``dist``, images of ``size = (W, H)``."""
    folder = Path(folder)
    paths = [folder / "stmap_undistort.exr", folder / "stmap_redistort.exr"]
    write_stmap(paths[0], *undistort_positions(K, dist, size), size)
    write_stmap(paths[1], *redistort_positions(K, dist, size), size)
    return paths
