"""Multi-view geometric consistency of per-frame depth maps.

For frame ``i`` with depth ``D_i`` and pose ``T_wc_i``, each pixel is back-projected to 3D
(:func:`ecsv_recon.geometry.backproject`), moved into each of the ``K`` nearest frames
``j`` (by frame index, among frames with a valid pose) with ``inv(T_wc_j) @ T_wc_i``, and
projected with the same intrinsics. The neighbour *agrees* when the projected pixel lands
inside image ``j`` (nearest pixel centre), ``D_j`` there is valid, and
``|z_ij - D_j| <= rel_tol * D_j`` (``z_ij`` the z of the moved point in camera ``j``).
A pixel is kept when at least ``min(min_views, number of neighbours)`` neighbours agree.

Outputs per frame (run dir, :func:`run_consistency`): ``masks/NNNNNN.png`` (uint8 255 =
kept), ``scores/NNNNNN.npy`` (float32: agreeing / neighbours it projected into, NaN
where it projected into none), and a coloured, filtered point cloud ``cloud.ply`` in
world coordinates (binary PLY, float xyz + uchar rgb), written in chunks so memory does
not grow with the number of frames.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import backproject, invert_pose
from ..io.atomic import as_output_error, atomic_path, atomic_write_text
from ..progress import NullProgress, Progress

CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def neighbour_indices(i: int, candidates: np.ndarray, k: int) -> list[int]:
    """The ``k`` entries of ``candidates`` (sorted frame indices) nearest to ``i``, not ``i``."""
    others = candidates[candidates != i]
    if others.size == 0 or k <= 0:
        return []
    order = np.argsort(np.abs(others - i) + 1e-3 * (others > i), kind="stable")  # ties: earlier first
    return sorted(int(x) for x in others[order[:k]])


def check_frame(
    depth: np.ndarray,
    T_wc: np.ndarray,
    neighbours: list[tuple[np.ndarray, np.ndarray]],
    K: np.ndarray,
    rel_tol: float,
    min_views: int,
    max_depth: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Consistency of one depth map against its neighbours.

    Args:
        depth: ``(H, W)`` float32 z-depth (m), 0 / non-finite = none.
        T_wc: ``(4, 4)`` pose of this frame.
        neighbours: ``(depth_j, T_wc_j)`` of the neighbour frames (same size and ``K``).
        K: ``(3, 3)`` intrinsics.
        rel_tol: relative depth tolerance.
        min_views: agreeing neighbours needed (capped at ``len(neighbours)``).
        max_depth: pixels deeper than this are never kept.
    Returns:
        ``mask (H, W) bool``, ``agree (H, W) uint8`` count, ``score (H, W) float32``
        (agree / neighbours seen, NaN where none was seen).
    """
    h, w = depth.shape
    valid = _valid_depth(depth, max_depth)
    agree = np.zeros((h, w), np.uint8)
    seen = np.zeros((h, w), np.uint8)
    idx = np.flatnonzero(valid)
    if idx.size and neighbours:
        pts = backproject(np.where(valid, depth, 0).astype(np.float64), K).reshape(-1, 3)[idx]
        for d_j, T_j in neighbours:
            T_ji = invert_pose(T_j) @ T_wc
            q = pts @ T_ji[:3, :3].T + T_ji[:3, 3]
            z = q[:, 2]
            front = z > 1e-6
            with np.errstate(divide="ignore", invalid="ignore"):
                u = K[0, 0] * q[:, 0] / z + K[0, 1] * q[:, 1] / z + K[0, 2]
                v = K[1, 1] * q[:, 1] / z + K[1, 2]
            ui = np.rint(u)
            vi = np.rint(v)
            inside = front & (ui >= 0) & (ui <= w - 1) & (vi >= 0) & (vi <= h - 1)
            sel = np.flatnonzero(inside)
            dj = d_j[vi[sel].astype(np.intp), ui[sel].astype(np.intp)]
            ok_j = np.isfinite(dj) & (dj > 0)
            sel, dj = sel[ok_j], dj[ok_j]
            seen.reshape(-1)[idx[sel]] += 1
            good = np.abs(z[sel] - dj) <= rel_tol * dj
            agree.reshape(-1)[idx[sel[good]]] += 1
    need = max(1, min(min_views, len(neighbours)))
    mask = valid & (agree >= need) if neighbours else valid.copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.where(seen > 0, agree / np.maximum(seen, 1), np.nan).astype(np.float32)
    return mask, agree, score


@dataclass
class ConsistencySummary:
    """Totals of :func:`run_consistency`."""

    frames: int
    valid_pixels: int
    kept_pixels: int
    cloud_points: int
    neighbours: int
    min_views: int
    rel_tol: float
    max_depth: float | None
    kept_depth_percentiles: list[float | None]
    """2nd, 50th and 98th percentile of the kept depths (m)."""
    beyond_max_pixels: int = 0
    """Pixels with a depth beyond ``max_depth`` (not valid, so not in ``kept_share``)."""

    @property
    def kept_share(self) -> float:
        """Kept / valid-depth pixels (depth in ``(0, max_depth]``)."""
        return self.kept_pixels / self.valid_pixels if self.valid_pixels else 0.0

    @property
    def beyond_max_share(self) -> float:
        """Share of the pixels with a depth that lie beyond ``max_depth``."""
        n = self.valid_pixels + self.beyond_max_pixels
        return self.beyond_max_pixels / n if n else 0.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["kept_share"] = self.kept_share
        d["beyond_max_share"] = self.beyond_max_share
        return d


def run_consistency(
    frame_ids: list[int],
    read_depth: Callable[[int], np.ndarray],
    read_colour: Callable[[int], np.ndarray],
    poses: np.ndarray,
    K: np.ndarray,
    out_dir: str | Path,
    neighbours: int = 4,
    min_views: int = 2,
    rel_tol: float = 0.03,
    max_depth: float | None = None,
    cloud_stride: int = 1,
    progress: Progress | None = None,
    cloud_path: str | Path | None = None,
) -> ConsistencySummary:
    """Check every frame in ``frame_ids`` against its neighbours; write masks, scores, cloud.

    Args:
        frame_ids: frames with a valid pose (sorted); others get no outputs.
        read_depth: ``i -> (H, W)`` float32 metres.
        read_colour: ``i -> (H, W, 3)`` or ``(H, W)`` uint8.
        poses: ``(N, 4, 4)`` ``T_wc`` indexed by frame id.
        out_dir: gets ``masks/``, ``scores/``, ``summary.json`` (and ``cloud.ply`` unless
            ``cloud_path`` names another place).
    Returns:
        The totals (also in ``summary.json``).
    """
    progress = progress or NullProgress()
    out = Path(out_dir)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    (out / "scores").mkdir(parents=True, exist_ok=True)
    ids = np.array(sorted(frame_ids), dtype=np.int64)
    depth_of = _cached_depth_reader(read_depth, 2 * neighbours + 2)
    totals = _Totals()
    raw_path = out / ".cloud.raw"
    progress.start("consistency", len(ids))
    try:
        with open(raw_path, "wb") as raw:
            for i in ids:
                i = int(i)
                d = depth_of(i)
                nbs = [(depth_of(j), poses[j]) for j in neighbour_indices(i, ids, neighbours)]
                mask, _, score = check_frame(d, poses[i], nbs, K, rel_tol, min_views, max_depth)
                totals.add_frame(d, mask, max_depth)
                _write_frame_maps(out, i, mask, score)
                sel = _cloud_pixels(mask, cloud_stride)
                if sel.any():
                    rec = _cloud_records(d, sel, poses[i], K, read_colour(i))
                    raw.write(rec.tobytes())
                    totals.points += len(rec)
                progress.advance(1, kept=totals.kept / max(1, totals.valid))  # the running share, as the summary gives it
        write_ply_from_raw(Path(cloud_path) if cloud_path else out / "cloud.ply", raw_path, totals.points)
    except OSError as exc:  # a full disk: one line, not a traceback
        raise as_output_error(exc, raw_path) from None
    finally:  # interrupted or failed: no half-written staging file is left
        raw_path.unlink(missing_ok=True)
    progress.end()
    summary = ConsistencySummary(len(ids), totals.valid, totals.kept, totals.points, neighbours, min_views,
                                 rel_tol, max_depth, totals.kept_percentiles(), totals.beyond)
    atomic_write_text(out / "summary.json", json.dumps(summary.to_dict(), indent=2))
    return summary


def _cached_depth_reader(read_depth: Callable[[int], np.ndarray], size: int) -> Callable[[int], np.ndarray]:
    """``read_depth`` as float32 ``(H, W)``, keeping the ``size`` most recently used maps."""
    cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def depth_of(i: int) -> np.ndarray:
        if i in cache:
            cache.move_to_end(i)
            return cache[i]
        d = read_depth(i).astype(np.float32)
        cache[i] = d
        while len(cache) > size:
            cache.popitem(last=False)
        return d

    return depth_of


def _valid_depth(depth: np.ndarray, max_depth: float | None) -> np.ndarray:
    """``(H, W)`` bool: finite depth in ``(0, max_depth]`` (no upper bound when None)."""
    valid = np.isfinite(depth) & (depth > 0)
    if max_depth is not None:
        valid &= depth <= max_depth
    return valid


@dataclass
class _Totals:
    """Running totals of :func:`run_consistency` over the frames checked so far."""

    valid: int = 0
    kept: int = 0
    points: int = 0
    beyond: int = 0
    kept_sample: list[np.ndarray] = field(default_factory=list)
    """Up to ~2000 kept depths (m) per frame, for the percentiles."""

    def add_frame(self, depth: np.ndarray, mask: np.ndarray, max_depth: float | None) -> int:
        """Count one frame's valid and kept (``mask``, ``(H, W)`` bool) pixels; returns its valid count."""
        n_valid = int(_valid_depth(depth, max_depth).sum())
        self.valid += n_valid
        self.beyond += int(_valid_depth(depth, None).sum()) - n_valid
        self.kept += int(mask.sum())
        kd = depth[mask]
        self.kept_sample.append(kd[:: max(1, kd.size // 2000)])
        return n_valid

    def kept_percentiles(self) -> list[float | None]:
        """2nd, 50th and 98th percentile of the sampled kept depths (m); Nones when nothing was kept."""
        ks = np.concatenate(self.kept_sample) if self.kept_sample else np.zeros(0)
        return [float(x) for x in np.percentile(ks, [2, 50, 98])] if ks.size else [None, None, None]


def _write_frame_maps(out: Path, i: int, mask: np.ndarray, score: np.ndarray) -> None:
    """``out/masks/NNNNNN.png`` (uint8, 255 = kept) and ``out/scores/NNNNNN.npy`` (float32) of frame ``i``."""
    import cv2

    with atomic_path(out / "masks" / f"{i:06d}.png") as tmp:
        cv2.imwrite(str(tmp), mask.astype(np.uint8) * 255)
    with atomic_path(out / "scores" / f"{i:06d}.npy") as tmp:
        np.save(tmp, score)


def _cloud_pixels(mask: np.ndarray, stride: int) -> np.ndarray:
    """``(H, W)`` bool: kept pixels on the ``stride`` grid (rows and columns ``0, stride, ...``)."""
    sub = np.zeros_like(mask)
    sub[::stride, ::stride] = True
    return mask & sub


def _cloud_records(depth: np.ndarray, sel: np.ndarray, T_wc: np.ndarray, K: np.ndarray,
                   colour: np.ndarray) -> np.ndarray:
    """:data:`CLOUD_DTYPE` records of the ``sel`` pixels: world-frame points (``T_wc`` applied
    to the back-projected camera points) with their colour (``(H, W, 3)`` or grey ``(H, W)`` uint8)."""
    pts_c = backproject(np.where(sel, depth, 0).astype(np.float64), K)[sel]
    pts_w = pts_c @ T_wc[:3, :3].T + T_wc[:3, 3]
    col = colour[sel] if colour.ndim == 3 else np.repeat(colour[sel][:, None], 3, axis=1)
    rec = np.empty(len(pts_w), CLOUD_DTYPE)
    rec["x"], rec["y"], rec["z"] = pts_w[:, 0], pts_w[:, 1], pts_w[:, 2]
    rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    return rec


def write_ply_from_raw(path: Path, raw_path: Path, count: int) -> None:
    """Binary little-endian PLY of ``count`` :data:`CLOUD_DTYPE` records stored in ``raw_path``."""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment ecsv-recon consistent cloud (world frame, metres)\n"
        f"element vertex {count}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    ).encode("ascii")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh, open(raw_path, "rb") as src:
        fh.write(header)
        while chunk := src.read(1 << 22):
            fh.write(chunk)


def write_cloud_ply(path: str | Path, points: np.ndarray, colours: np.ndarray | None = None) -> None:
    """Write ``(M, 3)`` points (+ ``(M, 3)`` uint8 colours) as a binary PLY, atomically."""
    rec = np.empty(len(points), CLOUD_DTYPE)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    c = colours if colours is not None else np.full((len(points), 3), 200, np.uint8)
    rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    path = Path(path)
    raw = path.parent / f".{path.stem}.raw"
    raw.write_bytes(rec.tobytes())
    try:
        write_ply_from_raw(path, raw, len(rec))
    finally:
        raw.unlink(missing_ok=True)


def read_cloud_ply(path: str | Path, max_points: int | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY written by this module: ``(M, 3)`` float32 points, ``(M, 3)`` uint8 colours.

    ``max_points``: return at most this many points, drawn uniformly with ``seed``; the file
    is memory-mapped, so only the drawn records are read (memory does not grow with the cloud).
    """
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(4096)
    end = head.index(b"end_header\n") + len(b"end_header\n")
    rec = np.memmap(path, CLOUD_DTYPE, mode="r", offset=end)
    if max_points is not None and len(rec) > max_points:
        rec = rec[np.sort(np.random.default_rng(seed).choice(len(rec), max_points, replace=False))]
    pts = np.stack([rec["x"], rec["y"], rec["z"]], 1)
    col = np.stack([rec["red"], rec["green"], rec["blue"]], 1)
    return pts, col
