"""A COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) of a run.

Conventions COLMAP differs from ours on:
- ``images.txt`` stores the **world-to-camera** pose: ``QW QX QY QZ TX TY TZ`` with
  ``R_cw = R_wc^T`` and ``t_cw = -R_wc^T C`` (Hamilton quaternion, scalar first).
- COLMAP puts the *corner* of the top-left pixel at ``(0, 0)`` (pixel centres at ``+0.5``),
  we put its centre there: ``cx_colmap = cx + 0.5``, ``cy_colmap = cy + 0.5``.
- One camera, that of the exported images (:func:`colmap_camera`): ``PINHOLE`` for a rectified
  grid, ``OPENCV`` / ``FULL_OPENCV`` for the raw plate of a rig rectified on the fly (COLMAP's
  parameters are OpenCV's, in OpenCV's order). Image names are the frames' file names.
- ``points3D.txt`` holds the consistent cloud (subsampled), colour, error 0 and an empty
  track (no 2D observations are stored); ``images.txt`` has an empty points line.

``pycolmap.Reconstruction(dir)`` reads it (tests check that the camera centres equal our
``T_wc`` translations).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import invert_pose, orthonormalize
from ..io.atomic import atomic_write_text


def colmap_camera(K: np.ndarray, dist: np.ndarray | None = None) -> tuple[str, list[float]]:
    """COLMAP model name and parameters of intrinsics ``K`` (our pixel-centre convention) and
    OpenCV distortion ``dist``. ValueError for thin-prism or tilt terms, which COLMAP lacks."""
    params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    d = np.zeros(8) if dist is None else np.asarray(dist, float)
    if d.size > 8 and np.any(d[8:]):
        raise ValueError("COLMAP has no camera model for OpenCV's thin-prism or tilt distortion terms")
    d = np.concatenate([d[:8], np.zeros(8 - min(d.size, 8))])
    if not np.any(d):
        return "PINHOLE", [float(p) for p in params]
    if not np.any(d[4:]):
        return "OPENCV", [float(p) for p in params + list(d[:4])]
    return "FULL_OPENCV", [float(p) for p in params + list(d)]


def write_colmap_text(
    out_dir: str | Path,
    K: np.ndarray,
    width: int,
    height: int,
    T_wc: np.ndarray,
    names: list[str],
    valid: np.ndarray | None = None,
    points: np.ndarray | None = None,
    colours: np.ndarray | None = None,
    max_points: int = 200_000,
    seed: int = 0,
    dist: np.ndarray | None = None,
) -> list[Path]:
    """Write the three text files into ``out_dir``; returns their paths.

    Args:
        K: ``(3, 3)`` intrinsics (our pixel-centre convention); ``dist``: OpenCV distortion.
        T_wc: ``(N, 4, 4)`` camera-to-world; frames with ``valid`` False are left out.
        names: ``N`` image names.
        points, colours: ``(M, 3)`` world points and uint8 colours for ``points3D.txt``.
    """
    out = Path(out_dir)
    valid = np.ones(len(T_wc), bool) if valid is None else np.asarray(valid, bool)
    model, params = colmap_camera(K, dist)
    cams = ("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            f"# Number of cameras: 1\n1 {model} {int(width)} {int(height)} {' '.join(f'{p:.10g}' for p in params)}\n")
    lines = ["# Image list with two lines of data per image:\n",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
             f"# Number of images: {int(valid.sum())}\n"]
    image_id = 0
    for T, name, ok in zip(T_wc, names, valid):
        if not ok:
            continue
        image_id += 1
        T_cw = invert_pose(T)
        qx, qy, qz, qw = Rotation.from_matrix(orthonormalize(T_cw[:3, :3])).as_quat()
        t = T_cw[:3, 3]
        lines.append(f"{image_id} {qw:.12g} {qx:.12g} {qy:.12g} {qz:.12g} {t[0]:.12g} {t[1]:.12g} {t[2]:.12g} 1 {name}\n\n")
    pts_lines = ["# 3D point list with one line of data per point:\n",
                 "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"]
    if points is not None and len(points):
        sel = np.arange(len(points))
        if len(points) > max_points:
            sel = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
        p = points[sel]
        c = colours[sel] if colours is not None else np.full((len(p), 3), 200, np.uint8)
        pts_lines.append(f"# Number of points: {len(p)}\n")
        pts_lines += [f"{k + 1} {x:.6f} {y:.6f} {z:.6f} {r} {g} {b} 0\n"
                      for k, ((x, y, z), (r, g, b)) in enumerate(zip(p.tolist(), c.tolist()))]
    paths = [out / "cameras.txt", out / "images.txt", out / "points3D.txt"]
    atomic_write_text(paths[0], cams)
    atomic_write_text(paths[1], "".join(lines))
    atomic_write_text(paths[2], "".join(pts_lines))
    return paths
