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
        if cap is None or index < nxt:  # back: open again (a seek after the end fails on a 1-frame file)
            if cap is not None:
                cap.release()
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


MAX_FPS = 1000.0
"""A container rate above this (some webm / mkv headers say 1000) is taken as unknown."""


@dataclass
class VideoInfo:
    """What :func:`count_frames` found: ``frames`` usable, ``fps`` (None if the header has no
    plausible rate), frame ``size`` ``(W, H)``, and notes for the user."""

    frames: int
    fps: float | None
    size: tuple[int, int]
    notes: list[str]


def count_frames(path: Path) -> VideoInfo:
    """Decodable frames of a video (counted by grabbing each), its fps and frame size. A file
    that decodes more than one frame short of its header's count was cut off (a copy or a
    recording interrupted): its last decodable frame is left out as likely damaged, with a note."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError("cannot open video", path)
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    header = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    if n == 0:
        raise InputError("video has no decodable frames", path)
    notes = []
    if not 0 < fps <= MAX_FPS:
        if fps:
            notes.append(f"{path.name}: its header's {fps:g} fps is not plausible, taken as unknown")
        fps = None
    if header > n + 1 and n > 1:  # a header off by one is rounding (mkv, webm estimate it)
        notes.append(f"{path.name}: only {n} of the header's {header} frames decode (the file is cut off?); "
                     f"its last decodable frame is left out as likely damaged")
        n -= 1
    return VideoInfo(n, fps, size, notes)


def open_video(root: Path) -> StereoSequence:
    """A ``rig.yaml`` + video(s) folder; an unrectified rig is rectified on the fly."""
    rig = load_rig(root / "rig.yaml")
    videos = sorted(p for p in root.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    by_stem = {p.stem.lower(): p for p in videos}
    if "left" in by_stem and "right" in by_stem:
        left, right = by_stem["left"], by_stem["right"]
        info, info_r = count_frames(left), count_frames(right)
        if info.frames != info_r.frames:
            raise InputError(f"{info.frames} left frames but {info_r.frames} right frames", right)
        if info.fps and info_r.fps and abs(info.fps - info_r.fps) > 0.01 * info.fps:
            raise InputError(f"{info_r.fps:g} fps but {left.name} is {info.fps:g} fps: the views' frames are not "
                             "taken together", right)
        info.notes += info_r.notes
    elif len(videos) == 1:
        left, right = videos[0], None
        info = count_frames(left)
        if info.size == (rig.width, rig.height):
            raise InputError(f"image_size {rig.width}x{rig.height} is the whole side-by-side frame of {left.name}; "
                             f"image_size and K are those of one view ({rig.width // 2}x{rig.height}, the left "
                             "half)", root / "rig.yaml")
        if info.size[0] % 2:
            raise InputError(f"side-by-side frames {info.size[0]} px wide: an odd width has no middle between "
                             "the two views", left)
    else:
        raise InputError(
            "expected left.<ext> and right.<ext>, or a single side-by-side video", root
        )
    n_l = info.frames
    times, notes = timestamps(root / "times.txt", n_l, info.fps or DEFAULT_FPS)
    notes = info.notes + notes
    if right is None:
        notes.append("side-by-side video: left half is the left view")
    seq = StereoSequence(root, "video", rig, VideoPairSource(left, right, n_l), times,
                         optional_poses(root / "poses.txt", n_l, times), notes=notes)
    if not rig.rectified:
        attach_rectification(seq, root / "rig.yaml")
    return seq
