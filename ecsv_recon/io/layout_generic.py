"""The ``generic`` layout, what this tool writes: ``left/ right/ rig.yaml`` (+ ``poses.txt``,
``times.txt``, ``depth/NNNNNN.npy`` ground-truth depth in metres of the left view)."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..sequence import StereoSequence
from .layout_common import (
    first_frame_size,
    image_pairs,
    load_rig,
    optional_poses,
    timestamps,
)
from .rectify import attach_rectification


def open_generic(root: Path) -> StereoSequence:
    """A ``left/ right/ rig.yaml`` folder; an unrectified rig is rectified on the fly."""
    rig = load_rig(root / "rig.yaml")
    source = image_pairs(root / "left", root / "right")
    size = first_frame_size(source)
    if size != (rig.width, rig.height):
        raise InputError(f"image_size {rig.width}x{rig.height} differs from the frames' {size[0]}x{size[1]} "
                         f"({source.left_paths[0].name})", root / "rig.yaml")
    n = len(source)
    times, notes = timestamps(root / "times.txt", n)
    depth_dir = root / "depth"
    depth_paths = None
    if depth_dir.is_dir():
        depth_paths = [depth_dir / f"{p.stem}.npy" for p in source.left_paths]
        missing = [p for p in depth_paths if not p.is_file()]
        if missing:
            raise InputError("ground-truth depth missing for this frame", missing[0])
    seq = StereoSequence(root, "generic", rig, source, times, optional_poses(root / "poses.txt", n, times),
                         depth_paths, notes=notes)
    if not rig.rectified:
        attach_rectification(seq, root / "rig.yaml")
    return seq
