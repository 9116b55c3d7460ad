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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..export.depth import (
    PreviewVideoWriter, export_depth_frame, inverse_depth_range, read_depth_exr, read_depth_png, read_pfm, write_npy,
)
from ..geometry import backproject, project, resize_nearest, transform_points
from ..io.atomic import atomic_path, atomic_write_text
from ..io.readers import open_sequence
from ..metrics.depth import depth_errors, disparity_errors, photometric_error, sequence_temporal_inconsistency
from ..progress import NullProgress, Progress
from ..rig import StereoRig
from ..sequence import StereoSequence
from .flow import FlowCache, resize_image, sequence_flow_cache
from .trainer import TTTConfig, TTTResult, infer_depth, load_frames, run_ttt, ttt_flow_cache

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
        for i, (depth, disp) in enumerate(infer_depth(model, seq, config.size, device=config.device,
                                                      min_disparity=config.min_disparity)):
            frame = seq.frame(i)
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


def _read_frame_folder(folder: Path, n: int, suffixes: tuple[str, ...], what: str) -> list[np.ndarray | None]:
    """Per-frame maps ``NNNNNN<suffix>`` of ``folder`` for frames ``0..n-1`` (None where absent)."""
    if not folder.is_dir():
        raise InputError(f"{what} folder not found", folder)
    out = []
    for i in range(n):
        p = _find_frame_file(folder, i, suffixes)
        out.append(_read_depth_file(p) if p else None)
    return out


def _find_frame_file(folder: Path, i: int, exts: tuple[str, ...]) -> Path | None:
    for e in exts:
        p = folder / f"{i:06d}{e}"
        if p.is_file():
            return p
    return None


def evaluate_depth_series(
    seq: StereoSequence,
    depths: list[np.ndarray],
    size: tuple[int, int],
    T_wc: np.ndarray | None,
    cache: FlowCache,
    gt_depths: list[np.ndarray | None] | None = None,
    gt_disp: list[np.ndarray | None] | None = None,
    lefts: np.ndarray | None = None,
    rights: np.ndarray | None = None,
    max_depth: float | None = None,
) -> dict:
    """All metrics of one depth series at working resolution ``size``.

    Returns a dict with ``photometric_l1``, ``photometric_l2``, ``temporal_inconsistency``
    (if poses), the GT depth errors (if GT, pixel-weighted over frames) and ``epe``/``d1``.
    """
    W, H = size
    rig = seq.rig.scaled(W, H)
    if lefts is None or rights is None:
        lefts, rights = load_frames(seq, size)
    out: dict = {}
    l1 = l2 = cov = 0.0
    for i, d in enumerate(depths):
        pe = photometric_error(lefts[i], rights[i], d, rig)
        l1 += pe.l1 * pe.coverage
        l2 += pe.l2 * pe.coverage
        cov += pe.coverage
    out["photometric_l1"] = l1 / cov if cov else float("nan")
    out["photometric_l2"] = l2 / cov if cov else float("nan")
    if T_wc is not None:
        masks = {}
        for i in range(1, len(depths)):
            key = cache.key_t(i - 1, i)
            pf = cache.load(key, (H, W)) or cache.put(key, seq.frame(i - 1).left, seq.frame(i).left)
            masks[i - 1] = pf.mask_ab
        out["temporal_inconsistency"] = sequence_temporal_inconsistency(depths, T_wc, rig.K_left, masks)
    if gt_depths is not None and any(g is not None for g in gt_depths):
        preds = np.concatenate([d.ravel() for d, g in zip(depths, gt_depths) if g is not None])
        gts = np.concatenate([resize_nearest(g, size).ravel() for g in gt_depths if g is not None])
        out.update({f"gt_{k}": v for k, v in depth_errors(preds, gts, max_depth=max_depth).as_dict().items()})
    if gt_disp is not None and any(g is not None for g in gt_disp):
        preds, gts = [], []
        for d, g in zip(depths, gt_disp):
            if g is None:
                continue
            scale = W / g.shape[1]
            gts.append(resize_nearest(g.astype(np.float32), size).ravel() * scale)
            ok = d > 0
            disp = np.zeros_like(d)
            disp[ok] = rig.focal * rig.baseline / d[ok]
            preds.append(disp.ravel())
        e = disparity_errors(np.concatenate(preds), np.concatenate(gts))
        out.update(epe=e.epe, d1=e.d1)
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
    after = []
    for i in range(n):
        p = _find_frame_file(run_dir / "depth", i, (".exr", ".npy", ".png"))
        if p is None:
            raise InputError(f"depth of frame {i} missing", run_dir / "depth")
        after.append(_read_depth_file(p))
    before = None
    if meta.get("ttt"):
        before = [np.load(run_dir / "depth_before" / f"{i:06d}.npy") for i in range(n)]
    gt_depths = None
    if gt is not None:
        gt_depths = _read_frame_folder(Path(gt), n, (".npy", ".exr", ".png"), "GT depth")
    elif seq.gt_depth_paths is not None:
        gt_depths = [seq.gt_depth(i) for i in range(n)]
    gt_disp = None
    if gt_disparity is not None:
        gt_disp = _read_frame_folder(Path(gt_disparity), n, (".pfm", ".npy"), "GT disparity")
    cache = sequence_flow_cache(run_dir, seq, size, cfg.get("flow_preset", "medium"), cfg.get("fb_threshold", 1.0),
                                cfg.get("flow_scale", 1.0), cfg.get("stereo_tol", 0.0))
    lefts, rights = load_frames(seq, size)
    res: dict = {"run": str(run_dir), "frames": n, "size": list(size), "ttt": bool(meta.get("ttt")), "poses": meta.get("poses")}
    kw = dict(gt_depths=gt_depths, gt_disp=gt_disp, lefts=lefts, rights=rights, max_depth=max_depth)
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
