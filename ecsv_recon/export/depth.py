"""Depth and disparity files for other tools: EXR, 16-bit PNG, npy, PFM, previews, video.

Formats (``NNNNNN`` = the input frame index, 6 digits)
------------------------------------------------------
- ``NNNNNN.exr``: float32 z-depth in metres, one channel named ``Z`` (Nuke, Blender and the
  OpenEXR package read it), ZIP compressed; 0 = no depth. With a confidence map it holds a
  second float32 channel ``confidence`` in ``[0, 1]``.
- ``NNNNNN.png``: uint16 millimetres (0 = no depth; depths above 65.535 m clip to 65535).
- ``NNNNNN.npy``: float32 metres (optional).
- ``NNNNNN.pfm``: float32 disparity in pixels, PFM greyscale (``Pf``), little-endian
  (negative scale ``-1.0``), rows stored bottom to top as the format requires.
- previews: colourised inverse depth PNG (turbo colour map, near = warm); the video puts
  two depth series (before / after TTT) side by side, mp4 (``mp4v``).
Every file is written atomically (:mod:`ecsv_recon.io.atomic`).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, OutputError
from ..io.atomic import atomic_path, atomic_write_bytes


def frame_name(index: int) -> str:
    """``NNNNNN`` for frame ``index``."""
    return f"{int(index):06d}"


def _clean_depth(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)


# ----------------------------------------------------------------------------- EXR
def write_depth_exr(path: str | Path, depth: np.ndarray, confidence: np.ndarray | None = None) -> None:
    """Float32 EXR with channel ``Z`` (metres) and optionally ``confidence``."""
    import OpenEXR

    channels = {"Z": _clean_depth(depth)}
    if confidence is not None:
        c = np.asarray(confidence, dtype=np.float32)
        if c.shape != channels["Z"].shape:
            raise ValueError(f"confidence {c.shape} differs from depth {channels['Z'].shape}")
        channels["confidence"] = np.ascontiguousarray(np.clip(c, 0, 1))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))


def read_depth_exr(path: str | Path) -> dict[str, np.ndarray]:
    """Channels of an EXR as float32 arrays, e.g. ``{"Z": ..., "confidence": ...}``."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError("EXR file not found", path)
    try:
        with OpenEXR.File(str(path)) as f:
            return {k: np.asarray(v.pixels, dtype=np.float32) for k, v in f.channels().items()}
    except Exception as exc:  # OpenEXR raises plain exceptions for bad files
        raise InputError(f"cannot read EXR ({exc})", path) from None


# ----------------------------------------------------------------------------- PNG / npy
PNG_MAX_MM = 65535
PNG_MAX_DEPTH_M = PNG_MAX_MM / 1000.0
"""The farthest depth a 16-bit millimetre PNG holds (65.535 m); farther depth is written as this."""


def write_depth_png(path: str | Path, depth: np.ndarray) -> None:
    """uint16 PNG in millimetres (0 = none, clipped at :data:`PNG_MAX_DEPTH_M`)."""
    mm = np.clip(np.round(_clean_depth(depth).astype(np.float64) * 1000.0), 0, PNG_MAX_MM).astype(np.uint16)
    _imwrite(path, mm)


def read_depth_png(path: str | Path) -> np.ndarray:
    """Metres ``(H, W)`` float32 from a uint16 millimetre PNG."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16:
        raise InputError("not a 16-bit depth PNG", path)
    return img.astype(np.float32) / 1000.0


def write_npy(path: str | Path, array: np.ndarray) -> None:
    """``np.save`` atomically."""
    with atomic_path(path) as tmp:
        np.save(tmp, np.asarray(array, dtype=np.float32))


def _imwrite(path: str | Path, img: np.ndarray) -> None:
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix, img)
    if not ok:
        raise OutputError(f"could not encode image as {path.suffix}", path)
    atomic_write_bytes(path, buf.tobytes())


# ----------------------------------------------------------------------------- PFM
def write_pfm(path: str | Path, image: np.ndarray) -> None:
    """Greyscale float32 PFM: header ``Pf\\nW H\\n-1.0\\n``, little-endian, bottom row first."""
    a = np.asarray(image, dtype=np.float32)
    if a.ndim != 2:
        raise ValueError(f"PFM writer takes (H, W), got {a.shape}")
    h, w = a.shape
    data = np.ascontiguousarray(np.flipud(a)).astype("<f4").tobytes()
    atomic_write_bytes(path, f"Pf\n{w} {h}\n-1.0\n".encode("ascii") + data)


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM (``Pf`` or ``PF``) into ``(H, W)`` or ``(H, W, 3)`` float32, top row first."""
    path = Path(path)
    raw = path.read_bytes()
    parts = []
    pos = 0
    while len(parts) < 4:  # magic, width, height, scale (whitespace separated)
        while pos < len(raw) and raw[pos : pos + 1].isspace():
            pos += 1
        start = pos
        while pos < len(raw) and not raw[pos : pos + 1].isspace():
            pos += 1
        if start == pos:
            raise InputError("truncated PFM header", path)
        parts.append(raw[start:pos].decode("ascii", "replace"))
    pos += 1  # the single whitespace after the scale
    magic, w, h, scale = parts[0], int(parts[1]), int(parts[2]), float(parts[3])
    if magic not in ("Pf", "PF"):
        raise InputError(f"not a PFM file (magic {magic!r})", path)
    c = 3 if magic == "PF" else 1
    dt = "<f4" if scale < 0 else ">f4"
    n = w * h * c
    arr = np.frombuffer(raw, dtype=dt, count=n, offset=pos)
    arr = arr.reshape(h, w, c) if c == 3 else arr.reshape(h, w)
    return np.flipud(arr).astype(np.float32)


# ----------------------------------------------------------------------------- previews
def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Inverse depth mapped through the turbo colour map, ``(H, W, 3)`` uint8 **BGR** (for cv2).

    ``lo``/``hi``: inverse-depth range (1/m); default the 2nd/98th percentiles. No depth = black.
    """
    d = _clean_depth(depth)
    ok = d > 0
    inv = np.zeros_like(d)
    inv[ok] = 1.0 / d[ok]
    if lo is None or hi is None:
        vals = inv[ok]
        lo_, hi_ = (np.percentile(vals, [2, 98]) if vals.size else (0.0, 1.0))
        lo = lo if lo is not None else float(lo_)
        hi = hi if hi is not None else float(hi_)
    x = np.clip((inv - lo) / max(hi - lo, 1e-9), 0, 1)
    out = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[~ok] = 0
    return out


def write_preview(path: str | Path, depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> None:
    """Colourised depth PNG."""
    _imwrite(path, colorize_depth(depth, lo, hi))


def inverse_depth_range(depths: list[np.ndarray]) -> tuple[float, float]:
    """Common 2nd/98th-percentile inverse-depth range of several maps (for comparable colours)."""
    vals = np.concatenate([1.0 / d[np.isfinite(d) & (d > 0)] for d in depths] or [np.array([1.0])])
    if vals.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(vals, [2, 98])
    return float(lo), float(hi)


class PreviewVideoWriter:
    """Side-by-side preview video (mp4, ``mp4v``) written one frame at a time, e.g. input |
    before TTT | after TTT; memory does not grow with the clip. Use as a context manager;
    the file appears (atomically) when the block ends without an error.

    Args:
        labels: text drawn on each depth panel.
        depth_range: the inverse-depth colour range (:func:`inverse_depth_range`).
    """

    def __init__(self, path: str | Path, labels: list[str] | None, depth_range: tuple[float, float],
                 fps: float = 10.0) -> None:
        self.path, self.labels, self.range, self.fps = Path(path), labels, depth_range, fps
        self._ctx = None
        self._vw = None
        self._size: tuple[int, int] | None = None

    def __enter__(self) -> "PreviewVideoWriter":
        self._ctx = atomic_path(self.path)
        self._tmp = self._ctx.__enter__()
        return self

    def write(self, depths: list[np.ndarray], image: np.ndarray | None = None) -> None:
        """One video frame: the (optional) input ``image`` (uint8 grey/RGB) and the ``(H, W)``
        depth maps of this frame, left to right."""
        h, w = depths[0].shape
        tiles = []
        if image is not None:
            im = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            tiles.append(cv2.resize(im, (w, h)))
        for k, d in enumerate(depths):
            t = colorize_depth(d, *self.range)
            if self.labels:
                cv2.putText(t, self.labels[k], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(t)
        frame = np.ascontiguousarray(np.concatenate(tiles, axis=1))
        if self._vw is None:
            self._size = (frame.shape[1], frame.shape[0])
            self._vw = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self._size)
            if not self._vw.isOpened():
                raise OutputError("OpenCV cannot write mp4 video here", self.path)
        elif (frame.shape[1], frame.shape[0]) != self._size:
            raise ValueError(f"preview frame of size {frame.shape[1]}x{frame.shape[0]}, the video is {self._size}")
        self._vw.write(frame)

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._vw is not None:
            self._vw.release()
        elif exc_type is None:  # nothing written: no file, and say so
            err = ValueError("no frames for the preview video")
            self._ctx.__exit__(ValueError, err, None)
            raise err
        return bool(self._ctx.__exit__(exc_type, exc, tb))


def write_preview_video(
    path: str | Path,
    series: list[list[np.ndarray]],
    labels: list[str] | None = None,
    fps: float = 10.0,
    images: list[np.ndarray] | None = None,
) -> None:
    """Side-by-side video (mp4, ``mp4v``) of depth series held in memory, e.g. ``[before, after]``.

    Args:
        series: each a list of ``(H, W)`` depth maps (same length and size).
        labels: text drawn on each panel.
        images: optional input frames (uint8 grey/RGB) shown as the first panel.
    """
    if not series or not series[0]:
        raise ValueError("no frames for the preview video")
    with PreviewVideoWriter(path, labels, inverse_depth_range([d for s in series for d in s]), fps) as video:
        for k in range(len(series[0])):
            video.write([s[k] for s in series], images[k] if images is not None else None)


def export_depth_frame(
    out_dir: str | Path,
    index: int,
    depth: np.ndarray,
    disparity: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    npy: bool = False,
    preview: bool = True,
    preview_range: tuple[float, float] | None = None,
) -> list[Path]:
    """Write one frame's files into ``out_dir``; returns the paths written."""
    out_dir = Path(out_dir)
    name = frame_name(index)
    written = [out_dir / f"{name}.exr", out_dir / f"{name}.png"]
    write_depth_exr(written[0], depth, confidence)
    write_depth_png(written[1], depth)
    if npy:
        written.append(out_dir / f"{name}.npy")
        write_npy(written[-1], _clean_depth(depth))
    if disparity is not None:
        written.append(out_dir / f"{name}.pfm")
        write_pfm(written[-1], disparity)
    if preview:
        written.append(out_dir / "preview" / f"{name}.png")
        lo, hi = preview_range if preview_range else (None, None)
        write_preview(written[-1], depth, lo, hi)
    return written
