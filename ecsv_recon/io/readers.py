"""Sequence readers for the supported folder layouts, and layout auto-detection.

Layouts (one reader module each: :mod:`.layout_kitti` for ``kitti`` and ``plain``,
:mod:`.layout_euroc`, :mod:`.layout_generic`, :mod:`.layout_video`; shared parts in
:mod:`.layout_common` and :mod:`.rectify`):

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

Every reader takes the sequence folder and returns a :class:`~ecsv_recon.sequence.StereoSequence`
whose rig is rectified and whose GT poses (if any) are ``(N, 4, 4)`` ``T_wc`` of the
rectified left camera, one per frame; a malformed file is an :class:`InputError` naming it.

This module is the entry point (:func:`open_sequence`, :func:`detect_layout`) and keeps
the names it always had (:data:`VIDEO_SUFFIXES`, :data:`DEFAULT_FPS`,
:data:`MAX_CALIB_VALUE`, :class:`VideoPairSource`), re-exported from the layout modules.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..sequence import StereoSequence
from .layout_common import DEFAULT_FPS, MAX_CALIB_VALUE
from .layout_euroc import open_euroc
from .layout_generic import open_generic
from .layout_kitti import open_kitti, open_plain
from .layout_video import VIDEO_SUFFIXES, VideoPairSource, open_video

LAYOUTS = ("kitti", "plain", "euroc", "generic", "video")

__all__ = ["DEFAULT_FPS", "LAYOUTS", "MAX_CALIB_VALUE", "VIDEO_SUFFIXES", "VideoPairSource", "detect_layout",
           "open_sequence"]


def open_sequence(root: str | Path, layout: str | None = None) -> StereoSequence:
    """Open a stereo sequence, detecting its layout unless ``layout`` is given.

    Raises:
        InputError: missing folder, unknown layout or any malformed file, named in the message.
    """
    root = Path(root)
    if not root.exists():
        raise InputError("sequence folder not found", root)
    if not root.is_dir():
        raise InputError(f"not a folder (a sequence is a folder in one of the layouts {', '.join(LAYOUTS)})", root)
    if layout is None:
        layout = detect_layout(root)
    if layout not in LAYOUTS:
        raise InputError(f"unknown layout '{layout}' (choose from {', '.join(LAYOUTS)})", root)
    reader = {
        "kitti": open_kitti,
        "plain": open_plain,
        "euroc": open_euroc,
        "generic": open_generic,
        "video": open_video,
    }[layout]
    return reader(root)


def detect_layout(root: Path) -> str:
    """Guess the layout of ``root`` from the files it holds."""
    names = {p.name for p in root.iterdir()}
    if not names:
        raise InputError("sequence folder is empty", root)
    videos = sorted(n for n in names if Path(n).suffix.lower() in VIDEO_SUFFIXES)
    if "rig.yaml" in names and {"left", "right"} <= names:
        if videos:
            raise InputError(f"both video ({', '.join(videos)}) and left/ right/ image folders: say which with "
                             "--layout video or --layout generic", root)
        return "generic"
    if "rig.yaml" in names and videos:
        return "video"
    if "mav0" in names or {"cam0", "cam1"} <= names and (root / "cam0" / "data.csv").exists():
        return "euroc"
    if ({"image_0", "image_1"} <= names or {"image_2", "image_3"} <= names) and "calib.txt" in names:
        return "kitti"
    if {"image_l", "image_r"} <= names:
        return "plain"
    for pair, other in ((("left", "right"), "rig.yaml"), (("image_0", "image_1"), "calib.txt"),
                        (("image_2", "image_3"), "calib.txt"), (("image_l", "image_r"), "calib.txt")):
        present = [n for n in (*pair, other) if n in names]
        if len(present) == 2:  # one part of a layout missing: name it
            missing = next(n for n in (*pair, other) if n not in names)
            raise InputError(f"{missing} not found (the folder has {' and '.join(present)})", root)
    raise InputError(
        "unknown layout: expected left/ right/ rig.yaml, image_0/ image_1/ calib.txt, "
        "image_l/ image_r/ calib.txt, mav0/ (EuRoC) or videos with rig.yaml",
        root,
    )
