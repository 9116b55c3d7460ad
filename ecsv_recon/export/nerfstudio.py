"""A nerfstudio-style ``transforms.json`` of a run.

- ``transform_matrix`` is camera-to-world in the **OpenGL / Blender** camera convention
  nerfstudio uses (x right, y up, z backward): ``T_wc @ diag(1, -1, -1, 1)``, i.e. our
  OpenCV camera's y and z axes flipped. The world frame is unchanged (ours, metres).
- Intrinsics: ``fl_x, fl_y, cx, cy, w, h`` with ``camera_model: OPENCV`` and zero
  distortion (the frames are rectified). nerfstudio, like COLMAP, puts pixel centres at
  ``+0.5``: ``cx_ns = cx + 0.5``.
- ``file_path`` is relative to the folder holding ``transforms.json``; ``ply_file_path``
  points at the consistent cloud (nerfstudio uses it to initialise splats).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_text

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def write_transforms_json(
    path: str | Path,
    K: np.ndarray,
    width: int,
    height: int,
    T_wc: np.ndarray,
    file_paths: list[str],
    valid: np.ndarray | None = None,
    ply_file_path: str | None = None,
) -> Path:
    """Write ``transforms.json`` (frames with ``valid`` False are left out)."""
    valid = np.ones(len(T_wc), bool) if valid is None else np.asarray(valid, bool)
    frames = [
        {"file_path": fp, "transform_matrix": (T @ OPENCV_TO_OPENGL).tolist(), "colmap_im_id": k + 1}
        for k, (T, fp) in enumerate((T, fp) for T, fp, ok in zip(T_wc, file_paths, valid) if ok)
    ]
    data = {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2] + 0.5), "cy": float(K[1, 2] + 0.5),
        "w": int(width), "h": int(height),
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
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
