"""A nerfstudio-style ``transforms.json`` of a run.

- ``transform_matrix`` is camera-to-world in the **OpenGL / Blender** camera convention
  nerfstudio uses (x right, y up, z backward): ``T_wc @ diag(1, -1, -1, 1)``, i.e. our
  OpenCV camera's y and z axes flipped. The world frame is unchanged (ours, metres).
- Intrinsics: ``fl_x, fl_y, cx, cy, w, h`` with ``camera_model: OPENCV`` and the lens's
  ``k1, k2, k3, k4, p1, p2`` (nerfstudio's Brown model, ``k4`` its r^8 term): zero for rectified
  frames, OpenCV's ``k1, k2, p1, p2, k3`` for the raw plate of a rig rectified on the fly.
  nerfstudio, like COLMAP, puts pixel centres at ``+0.5``: ``cx_ns = cx + 0.5``.
- ``file_path`` (and ``depth_file_path``, millimetres in a 16-bit PNG) are relative to the
  folder holding ``transforms.json``; ``ply_file_path`` points at the consistent cloud
  (nerfstudio uses it to initialise splats).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_text

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def nerfstudio_distortion(dist: np.ndarray | None) -> list[float]:
    """OpenCV distortion -> nerfstudio's ``k1, k2, p1, p2, k3`` (its ``k4`` is 0). ValueError
    for terms beyond ``k3`` (OpenCV's rational ``k4..k6`` are not nerfstudio's ``k4``)."""
    d = np.zeros(5) if dist is None else np.asarray(dist, float)
    if np.any(d[5:]):
        raise ValueError("nerfstudio's camera model has no OpenCV rational, thin-prism or tilt distortion terms")
    return [float(x) for x in np.concatenate([d[:5], np.zeros(5 - min(d.size, 5))])]


def write_transforms_json(
    path: str | Path,
    K: np.ndarray,
    width: int,
    height: int,
    T_wc: np.ndarray,
    file_paths: list[str],
    valid: np.ndarray | None = None,
    ply_file_path: str | None = None,
    depth_file_paths: list[str] | None = None,
    dist: np.ndarray | None = None,
) -> Path:
    """Write ``transforms.json`` (frames with ``valid`` False are left out). ``depth_file_paths``:
    per frame a 16-bit PNG of depth in millimetres (nerfstudio's default
    ``depth_unit_scale_factor`` 1e-3), 0 = no depth. ``dist``: OpenCV distortion
    (:func:`nerfstudio_distortion`)."""
    k1, k2, p1, p2, k3 = nerfstudio_distortion(dist)
    valid = np.ones(len(T_wc), bool) if valid is None else np.asarray(valid, bool)
    depths = depth_file_paths if depth_file_paths is not None else [None] * len(T_wc)
    frames = []
    for T, fp, dp, ok in zip(T_wc, file_paths, depths, valid):
        if ok:
            frames.append({"file_path": fp, "transform_matrix": (T @ OPENCV_TO_OPENGL).tolist(),
                           "colmap_im_id": len(frames) + 1, **({"depth_file_path": dp} if dp else {})})
    data = {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2] + 0.5), "cy": float(K[1, 2] + 0.5),
        "w": int(width), "h": int(height),
        "k1": float(k1), "k2": float(k2), "k3": float(k3), "k4": 0.0, "p1": float(p1), "p2": float(p2),
        "frames": frames,
    }
    if ply_file_path:
        data["ply_file_path"] = ply_file_path
    path = Path(path)
    atomic_write_text(path, json.dumps(data, indent=1))
    return path


def read_transforms_json(path: str | Path) -> tuple[dict, np.ndarray]:
    """The JSON and ``(M, 4, 4)`` OpenCV-convention ``T_wc`` of its frames."""
    data = json.loads(Path(path).read_text())
    T = np.array([np.asarray(f["transform_matrix"]) @ OPENCV_TO_OPENGL for f in data["frames"]])
    return data, T
