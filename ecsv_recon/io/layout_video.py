"""The ``video`` layout: ``rig.yaml`` plus ``left.<ext>`` and ``right.<ext>`` videos, or one
side-by-side video (left half = left view). Frames are decoded as RGB ``(H, W, 3)`` uint8."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..sequence import StereoSequence
from .layout_common import DEFAULT_FPS, load_rig, optional_poses, timestamps
from .rectify import attach_rectification

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm")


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

    def describe(self, index: int, side: str = "left") -> str:
        path = self.right_path if side == "right" and self.right_path is not None else self.left_path
        return f"{path} (frame {index})"


def count_frames(path: Path) -> tuple[int, float, tuple[int, int]]:
    """Decodable frames of a video (counted by grabbing each), its fps (default if unknown) and
    its frame size ``(W, H)``."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError("cannot open video", path)
    fps = cap.get(cv2.CAP_PROP_FPS) or DEFAULT_FPS
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    if n == 0:
        raise InputError("video has no decodable frames", path)
    return n, float(fps), size


def open_video(root: Path) -> StereoSequence:
    """A ``rig.yaml`` + video(s) folder; an unrectified rig is rectified on the fly."""
    rig = load_rig(root / "rig.yaml")
    videos = sorted(p for p in root.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    by_stem = {p.stem.lower(): p for p in videos}
    if "left" in by_stem and "right" in by_stem:
        left, right = by_stem["left"], by_stem["right"]
        n_l, fps, _ = count_frames(left)
        n_r, _, _ = count_frames(right)
        if n_l != n_r:
            raise InputError(f"{n_l} left frames but {n_r} right frames", right)
    elif len(videos) == 1:
        left, right = videos[0], None
        n_l, fps, full = count_frames(left)
        if full == (rig.width, rig.height):
            raise InputError(f"image_size {rig.width}x{rig.height} is the whole side-by-side frame of {left.name}; "
                             f"image_size and K are those of one view ({rig.width // 2}x{rig.height}, the left "
                             "half)", root / "rig.yaml")
    else:
        raise InputError(
            "expected left.<ext> and right.<ext>, or a single side-by-side video", root
        )
    times, notes = timestamps(root / "times.txt", n_l, fps)
    if right is None:
        notes.append("side-by-side video: left half is the left view")
    seq = StereoSequence(root, "video", rig, VideoPairSource(left, right, n_l), times,
                         optional_poses(root / "poses.txt", n_l, times), notes=notes)
    if not rig.rectified:
        attach_rectification(seq, root / "rig.yaml")
    return seq
