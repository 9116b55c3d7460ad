"""What the stages leave in a run directory, and how to read it back: the ingested
sequence, its source-resolution view, poses, per-frame depth and consistency masks.

Stages (:mod:`ecsv_recon.pipeline.stages`) write these files; the report builder and
other readers use the accessors here, so neither imports the other.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..io.atomic import atomic_path
from ..sequence import StereoSequence
from .rundir import RunDir

if TYPE_CHECKING:
    from ..io.rectify import Rectification

STAGES = (
    "ingest", "poses", "flow", "depth", "ttt", "depth_export", "consistency", "fusion", "export",
)
DEPTH_STAGES = STAGES[: STAGES.index("depth_export") + 1]
"""What ``ecsv-recon depth`` runs: the same stages as ``fuse``, up to the depth export."""


@dataclass
class _SubsetSource:
    base: object
    indices: list[int]

    def __len__(self) -> int:
        return len(self.indices)

    def read(self, index: int):
        return self.base.read(self.indices[index])

    def describe(self, index: int, side: str = "left") -> str:
        return self.base.describe(self.indices[index], side)


def subset_sequence(seq: StereoSequence, indices: list[int]) -> StereoSequence:
    """A lazy view of ``seq`` with only frames ``indices`` (renumbered 0..M-1)."""
    idx = np.asarray(indices, dtype=np.int64)
    return dataclasses.replace(
        seq,
        source=_SubsetSource(seq.source, list(map(int, idx))),
        timestamps=np.asarray(seq.timestamps)[idx],
        gt_poses=None if seq.gt_poses is None else seq.gt_poses[idx],
        gt_depth_paths=None if seq.gt_depth_paths is None else [seq.gt_depth_paths[i] for i in idx],
        notes=list(seq.notes),
    )


def load_input(run: RunDir) -> StereoSequence:
    """The ingested sequence (processing size, generic layout) of a run."""
    from ..io.readers import open_sequence

    return open_sequence(run.path("input"), "generic")


def depth_path(run: RunDir, kind: str, i: int) -> Path:
    """``RUN/depth/<kind>/NNNNNN.npy`` (kind: ``initial`` or ``ttt``)."""
    return run.path("depth", kind, f"{i:06d}.npy")


def load_depth(run: RunDir, kind: str, i: int, min_depth: float = 0.0) -> np.ndarray:
    """Depth ``(H, W)`` float32 metres of frame ``i`` (kind ``initial`` or ``ttt``), 0 where
    below ``min_depth`` or not finite (no depth)."""
    d = np.load(depth_path(run, kind, i))
    return np.where(np.isfinite(d) & (d >= min_depth), d, 0).astype(np.float32)


def save_npy(path: Path, arr: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, arr)


@dataclass
class IngestInfo:
    """What :func:`ingest` wrote: ``RUN/input/`` (generic layout) and ``source.json``."""

    source: str
    layout: str
    indices: list[int]
    source_size: tuple[int, int]
    size: tuple[int, int]
    gt_poses: bool
    gt_depth: bool
    gt_mesh: str | None
    rectified_on_the_fly: bool | None = None
    """The source's rig was raw and is rectified when read (None: a run from before this was
    recorded; open the source to know)."""
    bits: int | None = None
    """The bit depth ingest found for the source's image files (16 for 8-bit files, where it is
    not used; None for a video or a run from before this was recorded), given to the source
    when a stage opens it again, so that it is not searched for again."""


def ingest_info(run: RunDir) -> IngestInfo:
    """Read ``RUN/input/source.json``."""
    d = json.loads(run.path("input", "source.json").read_text())
    d["source_size"] = tuple(d["source_size"])
    d["size"] = tuple(d["size"])
    return IngestInfo(**d)


@dataclass
class Poses:
    """Poses of the run: ``T_wc (N, 4, 4)`` (NaN where invalid), ``valid (N,)``, used-for-
    fusion mask ``use (N,)`` (the main tracked segment), backend name, segments, notes."""

    T_wc: np.ndarray
    valid: np.ndarray
    use: np.ndarray
    backend: str
    segments: list[tuple[int, int]]
    notes: list[str]


def source_sequence(run: RunDir) -> StereoSequence:
    """The ingested frames at the source resolution (the source sequence, same frame
    selection); the ingested sequence itself when ingest did not resize or the source is
    no longer there."""
    info = ingest_info(run)
    if tuple(info.size) == tuple(info.source_size) or not Path(info.source).exists():
        return load_input(run)
    return plate_sequence(run)


def plate_sequence(run: RunDir) -> StereoSequence | None:
    """The source clip itself (same frame selection), opened again even when ingest did not
    resize, so that a rig rectified on the fly keeps its raw camera (``rectification``); None
    when the source is no longer there."""
    info = ingest_info(run)
    if not Path(info.source).exists():
        return None
    from ..io.readers import open_sequence

    plate = open_sequence(info.source, info.layout)
    if info.bits is not None and hasattr(plate.source, "bits"):
        plate.source.bits = info.bits
    return subset_sequence(plate, info.indices)


def plate_rectification(run: RunDir) -> Rectification | None:
    """The :class:`ecsv_recon.io.rectify.Rectification` of a source whose rig is rectified on
    the fly (``RUN/input/rectification.json``, written by ingest), else None. A run from before
    that record opens its source to know (None if the source is gone)."""
    record = run.path("input", "rectification.json")
    if record.is_file():
        from ..io.rectify import Rectification

        return Rectification.from_dict(json.loads(record.read_text()), record)
    if ingest_info(run).rectified_on_the_fly is not None:
        return None
    plate = plate_sequence(run)
    return None if plate is None else plate.rectification


def exported_camera(run: RunDir) -> dict | None:
    """``RUN/export/depth/camera.json`` (the camera of the exported depth's grid, written
    last by the depth export), or None when the run has no depth export."""
    path = run.path("export", "depth", "camera.json")
    return json.loads(path.read_text()) if path.is_file() else None


def format_frame_ranges(ranges: list[list[int]] | None) -> str:
    """Inclusive ranges as text: ``[[0, 11], [14, 14]]`` -> ``0-11, 14``."""
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in ranges or [])


def lost_ranges(valid: np.ndarray) -> list[list[int]]:
    """Inclusive ``[first, last]`` frame ranges where ``valid (N,)`` is False."""
    out, start = [], None
    for i, v in enumerate(list(valid) + [True]):
        if not v and start is None:
            start = i
        elif v and start is not None:
            out.append([start, i - 1])
            start = None
    return out


def load_poses(run: RunDir) -> Poses:
    """Read ``RUN/poses/poses.npz`` and ``poses.json``."""
    with np.load(run.path("poses", "poses.npz")) as z:
        T, valid, use, segs = z["T_wc"], z["valid"], z["use"], z["segments"]
    meta = json.loads(run.path("poses", "poses.json").read_text())
    return Poses(T, valid.astype(bool), use.astype(bool), meta["backend"], [tuple(map(int, s)) for s in segs],
                 meta["notes"])


def final_depth_kind(run: RunDir, ttt_enabled: bool) -> str:
    """``ttt`` when TTT ran for this run, else ``initial``."""
    return "ttt" if ttt_enabled and run.read_record("ttt") is not None else "initial"


def load_mask(run: RunDir, i: int) -> np.ndarray:
    """Consistency mask of frame ``i`` as ``(H, W)`` bool."""
    import cv2

    m = cv2.imread(str(run.path("consistency", "masks", f"{i:06d}.png")), cv2.IMREAD_GRAYSCALE)
    return m > 127

