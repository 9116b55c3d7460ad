"""The depth stage as functions: backbone depth (+ TTT) -> files in a run folder, and its evaluation.

Run-folder layout written by :func:`run_depth_stage` (``NNNNNN`` = input frame index)::

    RUN/depth/NNNNNN.exr      float32 metres, channel Z (+ channel confidence)
    RUN/depth/NNNNNN.png      uint16 millimetres
    RUN/depth/NNNNNN.pfm      left disparity, pixels of the working resolution
    RUN/depth/NNNNNN.npy      float32 metres (with npy=True)
    RUN/depth/preview/NNNNNN.png, RUN/depth/preview.mp4 (before | after TTT)
    RUN/depth_before/NNNNNN.npy   D^0, the backbone's depth without TTT (TTT runs only)
    RUN/depth_meta.json       settings, poses source, per-epoch losses, timings
    RUN/flow/, RUN/ttt/       flow cache; D^0 cache, epoch checkpoint, final weights

Confidence (``[0, 1]``): 0 where the left-right flow is not forward-backward consistent,
else ``exp(-e)`` with ``e`` the distance in pixels between the depth-reprojected and the
flow-displaced pixel in the right view (the spatial term of L^LR).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..export.depth import (
    PreviewVideoWriter, export_depth_frame, inverse_depth_range, read_depth_exr, read_depth_png, read_pfm, write_npy,
)
from ..geometry import backproject, depth_to_disparity, project, resize_nearest, transform_points
from ..io.atomic import atomic_path, atomic_write_text
from ..io.readers import open_sequence
from ..metrics.depth import DepthErrorSums, disparity_errors, photometric_error, sequence_temporal_inconsistency
from ..progress import NullProgress, Progress
from ..rig import StereoRig
from ..sequence import StereoSequence
from .flow import FlowCache, resize_image, sequence_flow_cache
from .trainer import FrameReader, TTTConfig, TTTResult, predict_depth, run_ttt, ttt_flow_cache

META = "depth_meta.json"


@dataclass
class DepthStageResult:
    """Summary of :func:`run_depth_stage` (also written to ``RUN/depth_meta.json``)."""

    run_dir: Path
    frames: int
    ttt: bool
    seconds: float
    ttt_result: TTTResult | None


def lr_confidence(depth: np.ndarray, flow_lr: np.ndarray, mask_lr: np.ndarray, rig: StereoRig) -> np.ndarray:
    """Per-pixel confidence ``(H, W)`` float32 (see the module docstring); ``rig`` at this size."""
    h, w = depth.shape
    ok = np.isfinite(depth) & (depth > 0)
    uv, z = project(transform_points(rig.T_rl, backproject(np.where(ok, depth, 1.0), rig.K_left)), rig.K_right)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    f = np.stack([u + flow_lr[..., 0], v + flow_lr[..., 1]], -1)
    err = np.linalg.norm(np.nan_to_num(uv, nan=1e6) - f, axis=-1)
    conf = np.exp(-err) * (mask_lr & ok & (z > 0))
    return conf.astype(np.float32)


def run_depth_stage(
    seq: StereoSequence,
    run_dir: str | Path,
    model: torch.nn.Module,
    config: TTTConfig,
    T_wc: np.ndarray | None = None,
    ttt: bool = True,
    npy: bool = False,
    poses_source: str = "",
    backbone: str = "",
    weights: str | None = None,
    progress: Progress | None = None,
) -> DepthStageResult:
    """Predict (and with ``ttt`` fine-tune) depth for every frame and write the run folder.

    Args:
        seq: the sequence; ``model``: a loaded backbone (changed in place by TTT).
        config: TTT settings (its ``size`` and ``device`` apply to ``ttt=False`` too).
        T_wc: ``(N, 4, 4)`` poses (needed for L^T; also stored for ``eval-depth``).
    """
    progress = progress or NullProgress()
    run_dir = Path(run_dir)
    t_start = time.perf_counter()
    W, H = config.size
    rig = seq.rig.scaled(W, H)
    result = None
    if ttt:
        result = run_ttt(seq, T_wc, model, config, run_dir, progress)
        with atomic_path(run_dir / "ttt" / "weights_final.pt") as tmp:
            torch.save(result.state_dict, tmp)
        for i, d in enumerate(result.d0):
            write_npy(run_dir / "depth_before" / f"{i:06d}.npy", d)
    cache = ttt_flow_cache(run_dir, seq, config)
    progress.start("export", total=len(seq))
    out = run_dir / "depth"
    labels = ["before TTT", "after TTT"] if result is not None else ["backbone"]
    video = None
    with contextlib.ExitStack() as stack:
        for i in range(len(seq)):
            frame = seq.frame(i)
            depth, disp = predict_depth(model, frame.left, frame.right, rig, config.device, config.min_disparity)
            pf = cache.get(cache.key_lr(i), frame.left, frame.right)
            conf = lr_confidence(depth, pf.flow_ab, pf.mask_ab, rig)
            if video is None:  # colours fixed by the first frame, for previews and video alike
                pr = inverse_depth_range([depth])
                video = stack.enter_context(PreviewVideoWriter(out / "preview.mp4", labels, pr, fps=10.0))
            export_depth_frame(out, i, depth, disparity=disp, confidence=conf, npy=npy, preview_range=pr)
            video.write([result.d0[i], depth] if result is not None else [depth], resize_image(frame.left, config.size))
            progress.advance(1)
    progress.end()
    if T_wc is not None:
        from ..io.posefiles import format_kitti_poses

        atomic_write_text(run_dir / "depth_poses.kitti", format_kitti_poses(T_wc))
    seconds = time.perf_counter() - t_start
    meta = {
        "format": "ecsv-recon-depth/1",
        "sequence": str(seq.root),
        "layout": seq.layout,
        "frames": len(seq),
        "size": [W, H],
        "backbone": backbone,
        "weights": weights,
        "ttt": ttt,
        "poses": poses_source,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
        "rig_scaled": rig.to_dict(),
        "seconds": seconds,
    }
    if result is not None:
        meta.update(
            epochs=result.epochs, skipped_steps=result.skipped_steps, timings=result.timings,
            temporal_pairs=len(result.temporal_pairs), resumed_from=result.resumed_from,
            edge_share={str(k): v for k, v in result.edge_share.items()}, notes=result.notes,
        )
    atomic_write_text(run_dir / META, json.dumps(meta, indent=2, default=float))
    return DepthStageResult(run_dir, len(seq), ttt, seconds, result)


# ----------------------------------------------------------------------------- evaluation
def _read_depth_file(path: Path) -> np.ndarray:
    if path.suffix == ".exr":
        return read_depth_exr(path)["Z"]
    if path.suffix == ".png":
        return read_depth_png(path)
    if path.suffix == ".npy":
        return np.load(path).astype(np.float32)
    if path.suffix == ".pfm":
        return read_pfm(path)
    raise InputError("unknown depth file type", path)


class _LazyMaps(Sequence):
    """Per-frame maps read on access (``read(i) -> (H, W)`` or None): a whole run's depth
    is never held at once."""

    def __init__(self, n: int, read: Callable[[int], np.ndarray | None]) -> None:
        self.n, self.read = n, read

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):  # type: ignore[override]
        if not 0 <= i < self.n:
            raise IndexError(i)
        return self.read(i)


def _frame_maps(folder: Path, n: int, suffixes: tuple[str, ...], what: str, required: bool = False) -> _LazyMaps:
    """Per-frame maps ``NNNNNN<suffix>`` of ``folder`` for frames ``0..n-1``, read on access
    (None where absent; with ``required`` a missing frame is an error, found up front)."""
    if not folder.is_dir():
        raise InputError(f"{what} folder not found", folder)
    paths = [_find_frame_file(folder, i, suffixes) for i in range(n)]
    if required and None in paths:
        raise InputError(f"{what} of frame {paths.index(None)} missing", folder)
    return _LazyMaps(n, lambda i: _read_depth_file(paths[i]) if paths[i] else None)


def _find_frame_file(folder: Path, i: int, exts: tuple[str, ...]) -> Path | None:
    for e in exts:
        p = folder / f"{i:06d}{e}"
        if p.is_file():
            return p
    return None


def evaluate_depth_series(
    seq: StereoSequence,
    depths: Sequence[np.ndarray],
    size: tuple[int, int],
    T_wc: np.ndarray | None,
    cache: FlowCache,
    gt_depths: Sequence[np.ndarray | None] | None = None,
    gt_disp: Sequence[np.ndarray | None] | None = None,
    max_depth: float | None = None,
) -> dict:
    """All metrics of one depth series at working resolution ``size``, one frame at a time.

    Args:
        depths: ``(H, W)`` metres per frame (any indexable sequence, e.g. maps read lazily).
        gt_depths / gt_disp: per frame GT depth (metres) / left disparity (pixels of its own
            resolution), any resolution, None where a frame has none.
    Returns a dict with ``photometric_l1``, ``photometric_l2``, ``temporal_inconsistency``
    (if poses), the GT depth errors (if GT, pixel-weighted over frames) and ``epe``/``d1``.
    """
    W, H = size
    rig = seq.rig.scaled(W, H)
    frames = FrameReader(seq, size, capacity=2)
    depth_sums = DepthErrorSums(max_depth) if gt_depths is not None else None
    l1 = l2 = cov = epe = d1 = 0.0
    n_disp = 0
    seen_gt = seen_disp = False
    for i in range(len(depths)):
        d = depths[i]
        pe = photometric_error(*frames.pair(i), d, rig)
        if pe.coverage:
            l1 += pe.l1 * pe.coverage
            l2 += pe.l2 * pe.coverage
            cov += pe.coverage
        g = gt_depths[i] if gt_depths is not None else None
        if g is not None:
            seen_gt = True
            depth_sums.add(d, resize_nearest(g, size))
        g = gt_disp[i] if gt_disp is not None else None
        if g is not None:
            seen_disp = True
            gt_d = resize_nearest(g.astype(np.float32), size) * (W / g.shape[1])
            e = disparity_errors(depth_to_disparity(d, rig.focal, rig.baseline), gt_d)
            if e.n:
                epe, d1, n_disp = epe + e.epe * e.n, d1 + e.d1 * e.n, n_disp + e.n
    out: dict = {"photometric_l1": l1 / cov if cov else float("nan"), "photometric_l2": l2 / cov if cov else float("nan")}
    if T_wc is not None:

        def mask_of(k: int) -> np.ndarray:
            key = cache.key_t(k, k + 1)
            pf = cache.load(key, (H, W)) or cache.put(key, seq.frame(k).left, seq.frame(k + 1).left)
            return pf.mask_ab

        out["temporal_inconsistency"] = sequence_temporal_inconsistency(depths, T_wc, rig.K_left, mask_of)
    if seen_gt:
        out.update({f"gt_{k}": v for k, v in depth_sums.result().as_dict().items()})
    if seen_disp:
        out.update(epe=epe / n_disp if n_disp else float("nan"), d1=d1 / n_disp if n_disp else float("nan"))
    return out


def evaluate_depth_run(
    run_dir: str | Path,
    gt: str | Path | None = None,
    gt_disparity: str | Path | None = None,
    max_depth: float | None = None,
) -> dict:
    """Metrics before and after TTT of a run folder written by :func:`run_depth_stage`.

    Args:
        gt: folder of GT depth per frame (``NNNNNN.npy``/``.exr``/``.png``, metres or mm
            PNG, any resolution); default: the sequence's own GT depth if it has one.
        gt_disparity: folder of GT left disparity (``NNNNNN.pfm``/``.npy``, pixels of that
            file's resolution).
    Returns:
        ``{"before": {...} (TTT runs), "after": {...}, "frames": N, ...}``; also written to
        ``RUN/depth_metrics.json``.
    """
    run_dir = Path(run_dir)
    meta_path = run_dir / META
    if not meta_path.is_file():
        raise InputError(f"not a depth run folder (no {META}); run `ecsv-recon depth` first", run_dir)
    meta = json.loads(meta_path.read_text())
    seq = open_sequence(meta["sequence"], meta.get("layout"))
    size = tuple(meta["size"])
    cfg = meta["config"]
    n = len(seq)
    T_wc = None
    pose_file = run_dir / "depth_poses.kitti"
    if pose_file.is_file():
        T_wc = _read_poses_with_nan(pose_file, n)
    elif seq.gt_poses is not None:
        T_wc = seq.gt_poses
    after = _frame_maps(run_dir / "depth", n, (".exr", ".npy", ".png"), "depth", required=True)
    before = None
    if meta.get("ttt"):
        before = _frame_maps(run_dir / "depth_before", n, (".npy",), "depth before TTT", required=True)
    gt_depths = None
    if gt is not None:
        gt_depths = _frame_maps(Path(gt), n, (".npy", ".exr", ".png"), "GT depth")
    elif seq.gt_depth_paths is not None:
        gt_depths = _LazyMaps(n, seq.gt_depth)
    gt_disp = None
    if gt_disparity is not None:
        gt_disp = _frame_maps(Path(gt_disparity), n, (".pfm", ".npy"), "GT disparity")
    cache = sequence_flow_cache(run_dir, seq, size, cfg.get("flow_preset", "medium"), cfg.get("fb_threshold", 1.0),
                                cfg.get("flow_scale", 1.0), cfg.get("stereo_tol", 0.0), cfg.get("lr_sgbm", True))
    res: dict = {"run": str(run_dir), "frames": n, "size": list(size), "ttt": bool(meta.get("ttt")), "poses": meta.get("poses")}
    kw = dict(gt_depths=gt_depths, gt_disp=gt_disp, max_depth=max_depth)
    if before is not None:
        res["before"] = evaluate_depth_series(seq, before, size, T_wc, cache, **kw)
    res["after"] = evaluate_depth_series(seq, after, size, T_wc, cache, **kw)
    if before is not None:
        res["ratio_after_before"] = {
            k: res["after"][k] / res["before"][k]
            for k in res["after"]
            if isinstance(res["after"][k], float) and res["before"].get(k) not in (None, 0.0) and np.isfinite(res["before"][k])
        }
    atomic_write_text(run_dir / "depth_metrics.json", json.dumps(res, indent=2, default=float))
    return res


def _read_poses_with_nan(path: Path, n: int) -> np.ndarray:
    """KITTI rows that may hold NaN (frames without pose), as written by :func:`run_depth_stage`."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if len(rows) != n:
        raise InputError(f"has {len(rows)} pose rows, expected {n}", path)
    out = np.tile(np.eye(4), (n, 1, 1))
    for i, r in enumerate(rows):
        out[i, :3, :] = np.array([float(x) for x in r]).reshape(3, 4)
    return out
