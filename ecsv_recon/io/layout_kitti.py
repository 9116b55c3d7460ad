"""The ``kitti`` and ``plain`` layouts: rectified pairs calibrated by KITTI projection rows.

- ``kitti``: KITTI odometry, ``image_0/ image_1/`` (or ``image_2/ image_3/``), ``calib.txt``
  with labelled ``P0: ...`` rows, ``times.txt``, GT in ``poses.txt`` or ``../../poses/<seq>.txt``.
- ``plain``: ``image_l/ image_r/``, ``calib.txt`` with two unlabelled 12-number rows
  (P0, P1), optional ``poses.txt`` and ``times.txt``.

Each projection row is ``P = K [I | t]`` (3x4, row-major) of a rectified camera; the rig's
``T_rl`` (right-from-left) is a pure translation ``K^-1 (p_right - p_left)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..rig import StereoRig
from ..sequence import ImagePairSource, StereoSequence
from ..traj.io import read_kitti_poses, read_timestamps
from .layout_common import (
    MAX_CALIB_VALUE,
    first_frame_size,
    image_pairs,
    optional_poses,
    timestamps,
)
from .text import read_text


def read_calib_rows(path: Path) -> dict[str, np.ndarray]:
    """Rows of a KITTI calib file: labelled (``P0: ...``) or unlabelled (``P0``, ``P1``...)."""
    if not path.is_file():
        raise InputError("calibration file not found", path)
    rows: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(read_text(path, "calibration file").splitlines(), 1):
        if not line.strip():
            continue
        label, _, rest = line.partition(":")
        if not rest:
            label, rest = f"P{len(rows)}", line
        try:
            vals = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"line {lineno}: calibration row is not numeric", path) from None
        rows[label.strip()] = vals
    return rows


def rig_from_projections(P_left: np.ndarray, P_right: np.ndarray, size: tuple[int, int], path: Path) -> StereoRig:
    """Rectified rig from two 12-number projection rows ``P = K [I | t]`` (KITTI); ``size`` = (w, h) px."""
    for name, P in (("left", P_left), ("right", P_right)):
        if P.size != 12:
            raise InputError(f"{name} projection row has {P.size} numbers, expected 12", path)
        if not np.all(np.isfinite(P)):
            raise InputError(f"{name} projection row contains NaN or inf", path)
        if np.abs(P).max() > MAX_CALIB_VALUE:
            raise InputError(f"{name} projection row has a value out of range ({np.abs(P).max():g}; a pixel focal "
                             f"length or f * baseline is below {MAX_CALIB_VALUE:g})", path)
    P_left, P_right = P_left.reshape(3, 4), P_right.reshape(3, 4)
    K = P_left[:, :3].copy()
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"focal length must be positive (fx={K[0, 0]:g})", path)
    if not np.allclose(P_right[:, :3], K, rtol=1e-6, atol=1e-6):
        raise InputError("left and right projections have different intrinsics: not rectified", path)
    Kinv = np.linalg.inv(K)
    t_rl = Kinv @ P_right[:, 3] - Kinv @ P_left[:, 3]
    T = np.eye(4)
    T[:3, 3] = t_rl
    return StereoRig(K, K.copy(), size[0], size[1], T).validate(path)


def frame_numbers(source: ImagePairSource) -> np.ndarray | None:
    """``(N,)`` the frame number of each left image (``000042.png`` is 42), or None when a name
    is not a number."""
    stems = [p.stem for p in source.left_paths]
    return np.array([int(s) for s in stems]) if all(s.isdigit() for s in stems) else None


def dataset_poses(path: Path, source: ImagePairSource, times: np.ndarray) -> tuple[np.ndarray | None, list[str]]:
    """GT of the KITTI odometry dataset (``poses/<seq>.txt``, one row per frame of the whole
    sequence): the ``(N, 4, 4)`` ``T_wc`` rows of the frames present, matched by frame number
    (``000042.png`` is row 42), so a folder holding part of a sequence gets the right poses."""
    if not path.is_file():
        return None, []
    idx = frame_numbers(source)
    if idx is None:
        return optional_poses(path, len(source), times), []
    T = read_kitti_poses(path)
    if idx.max() >= len(T):
        raise InputError(f"has {len(T)} pose rows but the sequence has frame {source.left_paths[int(idx.argmax())].stem} "
                         "(rows are matched to frames by frame number)", path)
    notes = [] if len(idx) == len(T) else [f"ground truth: {len(idx)} of the {len(T)} rows of {path.name}, "
                                           "matched by frame number"]
    return T[idx], notes


def kitti_times(path: Path, source: ImagePairSource) -> tuple[np.ndarray, list[str]]:
    """``(N,)`` seconds of the frames present: ``times.txt`` row by row when it has one row per
    frame, else (a folder holding part of a sequence beside the sequence's own ``times.txt``)
    its rows by frame number, as :func:`dataset_poses` matches the poses."""
    n = len(source)
    if not path.is_file():
        return timestamps(path, n)
    t = read_timestamps(path)
    if t.size == n:
        return t, []
    idx = frame_numbers(source)
    if idx is None or idx.max() >= t.size:
        raise InputError(f"has {t.size} timestamps but the sequence has {n} frames (and its frame numbers do "
                         f"not index the rows)", path)
    return t[idx], [f"timestamps: {n} of the {t.size} rows of {path.name}, matched by frame number"]


def open_kitti(root: Path) -> StereoSequence:
    """A KITTI odometry sequence folder (grey ``image_0/1`` or colour ``image_2/3``)."""
    pair = ("image_0", "image_1") if (root / "image_0").is_dir() else ("image_2", "image_3")
    source = image_pairs(root / pair[0], root / pair[1])
    calib_path = root / "calib.txt"
    rows = read_calib_rows(calib_path)
    keys = ("P0", "P1") if pair[0] == "image_0" else ("P2", "P3")
    missing = [k for k in keys if k not in rows]
    if missing:
        raise InputError(f"no {missing[0]} row", calib_path)
    rig = rig_from_projections(rows[keys[0]], rows[keys[1]], first_frame_size(source), calib_path)
    n = len(source)
    times, notes = kitti_times(root / "times.txt", source)
    gt_path = root / "poses.txt"
    if gt_path.is_file():
        gt = optional_poses(gt_path, n, times)
    else:
        gt, gt_notes = dataset_poses(root.parent.parent / "poses" / f"{root.name}.txt", source, times)
        notes += gt_notes
    if gt is not None and keys[0] != "P0" and "P0" in rows:
        # KITTI's GT is camera 0's; camera 2 sits at K^-1 P2[:, 3] in camera 0's (shared, rectified) frame
        offset = np.eye(4)
        P0, P2 = rows["P0"].reshape(3, 4), rows[keys[0]].reshape(3, 4)
        offset[:3, 3] = -(np.linalg.inv(P2[:, :3]) @ P2[:, 3] - np.linalg.inv(P0[:, :3]) @ P0[:, 3])
        gt = gt @ offset
        notes.append(f"GT poses moved from camera 0 to camera {keys[0][1]} ({np.linalg.norm(offset[:3, 3]):.3f} m)")
    return StereoSequence(root, "kitti", rig, source, times, gt, notes=notes)


def open_plain(root: Path) -> StereoSequence:
    """An ``image_l/ image_r/ calib.txt`` folder (first two calib rows: left, right)."""
    source = image_pairs(root / "image_l", root / "image_r")
    calib_path = root / "calib.txt"
    rows = list(read_calib_rows(calib_path).values())
    if len(rows) < 2:
        raise InputError(f"expected two 12-number rows (P0, P1), found {len(rows)}", calib_path)
    rig = rig_from_projections(rows[0], rows[1], first_frame_size(source), calib_path)
    n = len(source)
    times, notes = timestamps(root / "times.txt", n)
    return StereoSequence(root, "plain", rig, source, times, optional_poses(root / "poses.txt", n, times),
                          notes=notes)
