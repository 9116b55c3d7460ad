"""Sequence readers for the supported folder layouts, and layout auto-detection.

Layouts:
- ``kitti``: KITTI odometry, ``image_0/ image_1/`` (or ``image_2/ image_3/``), ``calib.txt``
  with labelled ``P0: ...`` rows, ``times.txt``, GT in ``poses.txt`` or ``../../poses/<seq>.txt``.
- ``plain``: ``image_l/ image_r/``, ``calib.txt`` with two unlabelled 12-number rows
  (P0, P1), optional ``poses.txt`` and ``times.txt``.
- ``euroc``: EuRoC ASL ``mav0/cam0 mav0/cam1`` (``data.csv``, ``sensor.yaml``); unrectified,
  so rectified on the fly with OpenCV: the sequence's rig is the rectified one.
- ``generic``: what this tool writes: ``left/ right/ rig.yaml`` (+ ``poses.txt``,
  ``times.txt``, ``depth/NNNNNN.npy``).
- ``video``: ``rig.yaml`` plus ``left.<ext>`` and ``right.<ext>`` videos, or one
  side-by-side video (left half = left view).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from ..errors import InputError
from ..geometry import invert_pose
from ..rig import StereoRig
from ..sequence import ImagePairSource, StereoSequence
from ..traj.io import read_kitti_poses, read_timestamps
from .images import IMAGE_SUFFIXES, read_image
from .text import read_text

LAYOUTS = ("kitti", "plain", "euroc", "generic", "video")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm")
DEFAULT_FPS = 10.0
#: larger numbers in a calibration are a typo or a corrupt file (fx of 1e4 px times a 10 m baseline is 1e5)
MAX_CALIB_VALUE = 1e9


def open_sequence(root: str | Path, layout: str | None = None) -> StereoSequence:
    """Open a stereo sequence, detecting its layout unless ``layout`` is given.

    Raises:
        InputError: missing folder, unknown layout or any malformed file, named in the message.
    """
    root = Path(root)
    if not root.exists():
        raise InputError("sequence folder not found", root)
    if not root.is_dir():
        raise InputError("not a folder (a sequence is a folder; see `ecsv-recon info --help`)", root)
    if layout is None:
        layout = detect_layout(root)
    if layout not in LAYOUTS:
        raise InputError(f"unknown layout '{layout}' (choose from {', '.join(LAYOUTS)})", root)
    reader = {
        "kitti": _open_kitti,
        "plain": _open_plain,
        "euroc": _open_euroc,
        "generic": _open_generic,
        "video": _open_video,
    }[layout]
    return reader(root)


def detect_layout(root: Path) -> str:
    """Guess the layout of ``root`` from the files it holds."""
    names = {p.name for p in root.iterdir()}
    if not names:
        raise InputError("sequence folder is empty", root)
    if "rig.yaml" in names and {"left", "right"} <= names:
        return "generic"
    if "rig.yaml" in names and any(Path(n).suffix.lower() in VIDEO_SUFFIXES for n in names):
        return "video"
    if "mav0" in names or {"cam0", "cam1"} <= names and (root / "cam0" / "data.csv").exists():
        return "euroc"
    if ({"image_0", "image_1"} <= names or {"image_2", "image_3"} <= names) and "calib.txt" in names:
        return "kitti"
    if {"image_l", "image_r"} <= names:
        return "plain"
    raise InputError(
        "unknown layout: expected left/ right/ rig.yaml, image_0/ image_1/ calib.txt, "
        "image_l/ image_r/ calib.txt, mav0/ (EuRoC) or videos with rig.yaml",
        root,
    )


# ----------------------------------------------------------------------------- helpers


def _list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError("image folder not found", folder)
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    images = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
    others = [p for p in files if p.suffix.lower() not in IMAGE_SUFFIXES]
    if others:
        raise InputError("not an image file among the frames (remove it or move it away)", others[0])
    if not images:
        raise InputError("no image files", folder)
    return images


def _image_pairs(left_dir: Path, right_dir: Path) -> ImagePairSource:
    left, right = _list_images(left_dir), _list_images(right_dir)
    if len(left) != len(right):
        raise InputError(
            f"{len(left)} left frames but {len(right)} right frames in {right_dir}", left_dir
        )
    for a, b in zip(left, right):
        if a.stem != b.stem:
            raise InputError(f"left and right frame names differ ({a.name} vs {b.name})", b)
    return ImagePairSource(left, right)


def _first_frame_size(source: ImagePairSource) -> tuple[int, int]:
    img = read_image(source.left_paths[0])
    return img.shape[1], img.shape[0]


def _read_calib_rows(path: Path) -> dict[str, np.ndarray]:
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


def _rig_from_projections(P_left: np.ndarray, P_right: np.ndarray, size: tuple[int, int], path: Path) -> StereoRig:
    """Rectified rig from two 3x4 projection matrices ``P = K [I | t]`` (KITTI)."""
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


def _optional_poses(path: Path, n: int, times: np.ndarray) -> np.ndarray | None:
    """GT ``poses.txt`` of the sequence folder: exactly one row per frame, or an error."""
    return read_kitti_poses(path, expected=n, timestamps=times) if path.is_file() else None


def _dataset_poses(path: Path, source: ImagePairSource, times: np.ndarray) -> tuple[np.ndarray | None, list[str]]:
    """GT of the KITTI odometry dataset (``poses/<seq>.txt``, one row per frame of the whole
    sequence): the rows of the frames present, matched by frame number (``000042.png`` is
    row 42), so a folder holding part of a sequence gets the right poses."""
    if not path.is_file():
        return None, []
    stems = [p.stem for p in source.left_paths]
    if not all(s.isdigit() for s in stems):
        return _optional_poses(path, len(stems), times), []
    T = read_kitti_poses(path)
    idx = np.array([int(s) for s in stems])
    if idx.max() >= len(T):
        raise InputError(f"has {len(T)} pose rows but the sequence has frame {stems[int(idx.argmax())]} "
                         "(rows are matched to frames by frame number)", path)
    notes = [] if len(idx) == len(T) else [f"ground truth: {len(idx)} of the {len(T)} rows of {path.name}, "
                                           "matched by frame number"]
    return T[idx], notes


def _timestamps(path: Path, n: int, fps: float = DEFAULT_FPS) -> tuple[np.ndarray, list[str]]:
    if path.is_file():
        return read_timestamps(path, n), []
    return np.arange(n, dtype=np.float64) / fps, [f"no {path.name}: timestamps assume {fps:g} fps"]


# ----------------------------------------------------------------------------- readers


def _open_kitti(root: Path) -> StereoSequence:
    pair = ("image_0", "image_1") if (root / "image_0").is_dir() else ("image_2", "image_3")
    source = _image_pairs(root / pair[0], root / pair[1])
    calib_path = root / "calib.txt"
    rows = _read_calib_rows(calib_path)
    keys = ("P0", "P1") if pair[0] == "image_0" else ("P2", "P3")
    missing = [k for k in keys if k not in rows]
    if missing:
        raise InputError(f"no {missing[0]} row", calib_path)
    rig = _rig_from_projections(rows[keys[0]], rows[keys[1]], _first_frame_size(source), calib_path)
    n = len(source)
    times, notes = _timestamps(root / "times.txt", n)
    gt_path = root / "poses.txt"
    if gt_path.is_file():
        gt = _optional_poses(gt_path, n, times)
    else:
        gt, gt_notes = _dataset_poses(root.parent.parent / "poses" / f"{root.name}.txt", source, times)
        notes += gt_notes
    return StereoSequence(root, "kitti", rig, source, times, gt, notes=notes)


def _open_plain(root: Path) -> StereoSequence:
    source = _image_pairs(root / "image_l", root / "image_r")
    calib_path = root / "calib.txt"
    rows = list(_read_calib_rows(calib_path).values())
    if len(rows) < 2:
        raise InputError(f"expected two 12-number rows (P0, P1), found {len(rows)}", calib_path)
    rig = _rig_from_projections(rows[0], rows[1], _first_frame_size(source), calib_path)
    n = len(source)
    times, notes = _timestamps(root / "times.txt", n)
    return StereoSequence(root, "plain", rig, source, times, _optional_poses(root / "poses.txt", n, times),
                          notes=notes)


def _load_rig(path: Path) -> StereoRig:
    if path.is_file():
        read_text(path, "rig file")  # a binary file: one clear line, not a decoder traceback
    rig = StereoRig.load(path)
    for name, M in (("left K", rig.K_left), ("right K", rig.K_right), ("T_right_left", rig.T_rl)):
        if np.abs(M).max() > MAX_CALIB_VALUE:
            raise InputError(f"{name} has a value out of range ({np.abs(M).max():g} > {MAX_CALIB_VALUE:g})", path)
    return rig


def _open_generic(root: Path) -> StereoSequence:
    rig = _load_rig(root / "rig.yaml")
    source = _image_pairs(root / "left", root / "right")
    size = _first_frame_size(source)
    if size != (rig.width, rig.height):
        raise InputError(f"image_size {rig.width}x{rig.height} differs from the frames' {size[0]}x{size[1]} "
                         f"({source.left_paths[0].name})", root / "rig.yaml")
    n = len(source)
    times, notes = _timestamps(root / "times.txt", n)
    depth_dir = root / "depth"
    depth_paths = None
    if depth_dir.is_dir():
        depth_paths = [depth_dir / f"{p.stem}.npy" for p in source.left_paths]
        missing = [p for p in depth_paths if not p.is_file()]
        if missing:
            raise InputError("ground-truth depth missing for this frame", missing[0])
    seq = StereoSequence(root, "generic", rig, source, times, _optional_poses(root / "poses.txt", n, times),
                         depth_paths, notes=notes)
    if not rig.rectified:
        _attach_rectification(seq, root / "rig.yaml")
    return seq


# -- EuRoC ---------------------------------------------------------------------------


def _load_euroc_yaml(path: Path) -> dict:
    if not path.is_file():
        raise InputError("sensor file not found", path)
    text = "\n".join(l for l in read_text(path, "sensor file").splitlines() if not l.startswith("%"))
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML ({str(exc).splitlines()[0]})", path) from None
    if not isinstance(data, dict):
        raise InputError("sensor file must be a YAML mapping", path)
    return data


def _euroc_camera(cam_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int], list[Path], np.ndarray]:
    """K, dist, T_BS, size, image paths, timestamps (s) of one EuRoC camera folder."""
    sensor = cam_dir / "sensor.yaml"
    data = _load_euroc_yaml(sensor)
    try:
        fu, fv, cu, cv = (float(x) for x in data["intrinsics"])
        dist = np.asarray(data.get("distortion_coefficients", []), dtype=np.float64)
        T_bs = np.asarray(data["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
        size = tuple(int(x) for x in data["resolution"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"malformed sensor file ({type(exc).__name__}: {exc})", sensor) from None
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]])
    csv = cam_dir / "data.csv"
    if not csv.is_file():
        raise InputError("frame list not found", csv)
    stamps, paths = [], []
    for lineno, line in enumerate(read_text(csv, "frame list").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        try:
            stamps.append(int(parts[0]) * 1e-9)
            paths.append(cam_dir / "data" / parts[1])
        except (ValueError, IndexError):
            raise InputError(f"line {lineno}: expected 'timestamp_ns,filename'", csv) from None
    if not paths:
        raise InputError("no frames listed", csv)
    return K, dist, T_bs, size, paths, np.asarray(stamps)


def _open_euroc(root: Path) -> StereoSequence:
    base = root / "mav0" if (root / "mav0").is_dir() else root
    K0, d0, T_b0, size0, p0, t0 = _euroc_camera(base / "cam0")
    K1, d1, T_b1, size1, p1, t1 = _euroc_camera(base / "cam1")
    if len(p0) != len(p1):
        raise InputError(f"{len(p0)} cam0 frames but {len(p1)} cam1 frames", base / "cam1" / "data.csv")
    if size0 != size1:
        raise InputError("cam0 and cam1 resolutions differ", base / "cam1" / "sensor.yaml")
    T_rl = invert_pose(T_b1) @ T_b0  # cam1-from-cam0
    raw = StereoRig(K0, K1, size0[0], size0[1], T_rl, d0, d1, rectified=False)
    raw.validate(base / "cam1" / "sensor.yaml")
    seq = StereoSequence(root, "euroc", raw, ImagePairSource(p0, p1), t0)
    R1 = _attach_rectification(seq, base / "cam1" / "sensor.yaml")
    gt_csv = base / "state_groundtruth_estimate0" / "data.csv"
    if gt_csv.is_file():
        T_wb = _interpolate_euroc_gt(gt_csv, t0)
        R1_4 = np.eye(4)
        R1_4[:3, :3] = R1
        seq.gt_poses = T_wb @ T_b0 @ invert_pose(R1_4)  # world-from-rectified-left
        if np.isnan(seq.gt_poses).any():
            seq.notes.append("ground truth does not cover every frame: those poses are NaN")
    return seq


def _interpolate_euroc_gt(path: Path, times: np.ndarray) -> np.ndarray:
    """World-from-body poses at ``times`` (s), linear/slerp interpolated; NaN outside."""
    from scipy.spatial.transform import Rotation, Slerp

    try:
        data = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    except ValueError:
        raise InputError("ground-truth rows are not numeric", path) from None
    if data.shape[1] < 8 or len(data) < 2:
        raise InputError("expected rows 'timestamp, px, py, pz, qw, qx, qy, qz, ...'", path)
    tg = data[:, 0] * 1e-9
    rot = Rotation.from_quat(data[:, [5, 6, 7, 4]])  # scipy wants x, y, z, w
    inside = (times >= tg[0]) & (times <= tg[-1])
    out = np.full((len(times), 4, 4), np.nan)
    if inside.any():
        slerp = Slerp(tg, rot)
        ti = times[inside]
        T = np.tile(np.eye(4), (len(ti), 1, 1))
        T[:, :3, :3] = slerp(ti).as_matrix()
        for k in range(3):
            T[:, k, 3] = np.interp(ti, tg, data[:, 1 + k])
        out[inside] = T
    return out


def _attach_rectification(seq: StereoSequence, source: Path) -> np.ndarray:
    """Make ``seq`` yield rectified frames; its rig becomes the rectified rig. Returns R1.

    ``R1`` rotates raw left-camera coordinates into the rectified left camera's.
    """
    raw = seq.rig
    size = (raw.width, raw.height)
    R = raw.T_rl[:3, :3]
    t = raw.T_rl[:3, 3].reshape(3, 1).copy()
    d_l = raw.dist_left if raw.dist_left.size else np.zeros(5)
    d_r = raw.dist_right if raw.dist_right.size else np.zeros(5)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
        raw.K_left, d_l, raw.K_right, d_r, size, R, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
    )
    maps_l = cv2.initUndistortRectifyMap(raw.K_left, d_l, R1, P1, size, cv2.CV_32FC1)
    maps_r = cv2.initUndistortRectifyMap(raw.K_right, d_r, R2, P2, size, cv2.CV_32FC1)
    baseline = -P2[0, 3] / P2[0, 0]
    seq.rig = StereoRig.rectified_pair(P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], baseline, *size).validate(source)

    def rectify(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (
            cv2.remap(left, maps_l[0], maps_l[1], cv2.INTER_LINEAR),
            cv2.remap(right, maps_r[0], maps_r[1], cv2.INTER_LINEAR),
        )

    seq.transform = rectify
    seq.notes.append("rectified on the fly (OpenCV stereoRectify)")
    return R1


# -- video -----------------------------------------------------------------------------


@dataclass
class VideoPairSource:
    """Stereo pairs from two videos or one side-by-side video, read sequentially when possible."""

    left_path: Path
    right_path: Path | None  # None: side-by-side in left_path
    count: int

    def __post_init__(self) -> None:
        self._caps: dict[Path, tuple[cv2.VideoCapture, int]] = {}

    def __len__(self) -> int:
        return self.count

    def _read(self, path: Path, index: int) -> np.ndarray:
        cap, nxt = self._caps.get(path, (None, -1))
        if cap is None:
            cap = cv2.VideoCapture(str(path))
            nxt = 0
        if index != nxt:
            cap.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, frame = cap.read()
        if not ok:
            raise InputError(f"cannot decode frame {index}", path)
        self._caps[path] = (cap, index + 1)
        return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        if self.right_path is None:
            frame = self._read(self.left_path, index)
            w = frame.shape[1] // 2
            return np.ascontiguousarray(frame[:, :w]), np.ascontiguousarray(frame[:, w : 2 * w])
        return self._read(self.left_path, index), self._read(self.right_path, index)

    def describe(self, index: int) -> str:
        return f"{self.left_path} (frame {index})"


def _count_frames(path: Path) -> tuple[int, float]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError("cannot open video", path)
    fps = cap.get(cv2.CAP_PROP_FPS) or DEFAULT_FPS
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    if n == 0:
        raise InputError("video has no decodable frames", path)
    return n, float(fps)


def _open_video(root: Path) -> StereoSequence:
    rig = _load_rig(root / "rig.yaml")
    videos = sorted(p for p in root.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    by_stem = {p.stem.lower(): p for p in videos}
    if "left" in by_stem and "right" in by_stem:
        left, right = by_stem["left"], by_stem["right"]
        n_l, fps = _count_frames(left)
        n_r, _ = _count_frames(right)
        if n_l != n_r:
            raise InputError(f"{n_l} left frames but {n_r} right frames", right)
    elif len(videos) == 1:
        left, right = videos[0], None
        n_l, fps = _count_frames(left)
    else:
        raise InputError(
            "expected left.<ext> and right.<ext>, or a single side-by-side video", root
        )
    times, notes = _timestamps(root / "times.txt", n_l, fps)
    if right is None:
        notes.append("side-by-side video: left half is the left view")
    seq = StereoSequence(root, "video", rig, VideoPairSource(left, right, n_l), times,
                         _optional_poses(root / "poses.txt", n_l, times), notes=notes)
    if not rig.rectified:
        _attach_rectification(seq, root / "rig.yaml")
    return seq

