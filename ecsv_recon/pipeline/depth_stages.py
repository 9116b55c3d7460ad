"""The depth stages of the pipeline: initial depth D^0, optical flow and the export of
per-frame depth (test-time training: :mod:`ecsv_recon.pipeline.ttt_stage`). ``ecsv-recon
depth`` runs these (after ingest and poses) and stops; ``ecsv-recon fuse`` goes on from
them in the same run folder.

Files (``NNNNNN`` = frame index of the ingested sequence, ``SSSSSS`` = source frame index)::

    RUN/depth/initial/NNNNNN.npy   D^0, float32 metres at the processing size (f B / max(d, d_min))
    RUN/depth/ttt/NNNNNN.npy       depth after TTT (:mod:`ecsv_recon.pipeline.ttt_stage`)
    RUN/flow/                      the flow cache TTT reads (:func:`ecsv_recon.ttt.plan.ttt_flow_cache`)
    RUN/export/depth/SSSSSS.exr|png|pfm, preview/SSSSSS.png, preview.mp4

Depth export confidence (``[0, 1]``): 0 where the left-right flow is not forward-backward
consistent, else ``exp(-e)`` with ``e`` the distance in pixels between the depth-reprojected
and the flow-displaced pixel in the right view (the spatial term of L^LR), times the image's
texture ``min(1, t / TEXTURE_FULL)`` (``t``: mean gradient magnitude, grey levels per pixel,
in a 5x5 window): a flat region (sky, a blank wall) has consistent flow but nothing that
fixed its depth (a synthetic street's sky had confidence 0.86-0.88, above its surfaces).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..config import Config
from ..errors import InputError
from ..geometry import backproject, depth_to_disparity, disparity_to_depth, project, transform_points
from ..io.atomic import atomic_write_text
from ..io.images import to_gray, write_image
from ..progress import NullProgress, Progress
from ..rig import StereoRig
from .artifacts import (
    depth_path,
    final_depth_kind,
    ingest_info,
    load_depth,
    load_input,
    load_poses,
    plate_rectification,
    plate_sequence,
    save_npy,
    source_sequence,
)
from .rundir import RunDir
from .stages import StageOutput

if TYPE_CHECKING:
    from ..io.rectify import Rectification
    from ..sequence import StereoSequence


def load_model(cfg: Config, device: str):
    from ..depth import load_backbone

    return load_backbone(cfg.depth.backend, Path(cfg.depth.weights) if cfg.depth.weights else None, device)


def initial_depth(run: RunDir, cfg: Config, device: str = "cpu", progress: Progress | None = None) -> StageOutput:
    """Initial stereo depth ``D^0`` of every ingested frame: ``RUN/depth/initial/NNNNNN.npy``.

    A learned backbone gives ``f B / max(d, ttt.min_disparity)`` (float32 metres at the
    processing size) exactly as TTT starts from it (:func:`ecsv_recon.ttt.infer.initial_depth_batches`),
    so TTT reads these maps instead of predicting them again. ``sgbm``
    (:class:`ecsv_recon.depth.sgbm.SGBMStereo`, ``num_disparities``, ``block_size``) writes 0
    where it has no match; ``gt`` copies the sequence's ground-truth depth (evaluation).
    """
    from ..ttt.data import FrameReader
    from ..ttt.infer import initial_depth_batches

    progress = progress or NullProgress()
    seq = load_input(run)
    dc = cfg.depth
    n = len(seq)
    progress.start(f"depth ({dc.backend})", n)
    t0 = time.perf_counter()
    files: list[Path] = []

    def put(i: int, d: np.ndarray) -> None:
        p = depth_path(run, "initial", i)
        save_npy(p, d.astype(np.float32))
        files.append(p)
        progress.advance(1)

    if dc.backend == "gt":
        if seq.gt_depth_paths is None:
            raise InputError("depth.backend is gt but the sequence has no ground-truth depth", ingest_info(run).source)
        for i in range(n):
            d = seq.gt_depth(i)
            put(i, np.where(np.isfinite(d) & (d >= dc.min_depth), d, 0))
    elif dc.backend == "sgbm":
        from ..depth import build_backbone, predict_disparity

        model = build_backbone("sgbm", max_disparity=dc.num_disparities, block_size=dc.block_size)
        for i in range(n):
            fr = seq.frame(i)
            d = disparity_to_depth(predict_disparity(model, fr.left, fr.right), seq.rig.focal, seq.rig.baseline)
            put(i, np.where(d >= dc.min_depth, d, 0))
    else:
        rig = seq.rig.scaled(seq.rig.width, seq.rig.height)  # as TTT scales it (pixel-centre exact)
        batches = initial_depth_batches(load_model(cfg, device), FrameReader(seq, None, capacity=4), rig, device,
                                        cfg.ttt.min_disparity)
        for batch in batches:
            for d in batch:
                put(len(files), d)
    progress.end()
    secs = time.perf_counter() - t0
    return StageOutput(files, {"backend": dc.backend, "frames": n, "fps": n / max(secs, 1e-9)})


def ttt_inputs(run: RunDir, cfg: Config, device: str):
    """(validated TTTConfig at the processing size on ``device``, input sequence, poses for L^T
    (NaN outside the fused segment), the sequence TTT's flow is computed on)."""
    seq = load_input(run)
    tcfg = dataclasses.replace(cfg.ttt.trainer_config(), size=(seq.rig.width, seq.rig.height), device=device)
    poses = load_poses(run)
    T = np.where(poses.use[:, None, None], poses.T_wc, np.nan)  # other segments: another frame
    flow_seq = source_sequence(run) if tcfg.flow_scale > 1 else seq
    return tcfg, seq, T, flow_seq


def compute_flow(run: RunDir, cfg: Config, device: str = "cpu", progress: Progress | None = None) -> StageOutput:
    """Optical flow (both directions, forward-backward masks) of every pair in TTT's plan
    (:func:`ecsv_recon.ttt.plan.ttt_plan`), one pair at a time, into TTT's cache ``RUN/flow/``."""
    from ..ttt.data import FrameReader
    from ..ttt.flow import precompute_flows
    from ..ttt.plan import ttt_flow_cache, ttt_plan

    progress = progress or NullProgress()
    tcfg, seq, T, flow_seq = ttt_inputs(run, cfg, device)
    plan = ttt_plan(len(seq), T, tcfg)
    cache = ttt_flow_cache(run.root, seq, tcfg)
    progress.start("flow", len(plan.lr_frames) + len(plan.temporal_pairs))
    files: list[Path] = []

    def done(path: Path) -> None:
        files.append(path)
        progress.advance(1)

    precompute_flows(cache, FrameReader(flow_seq, None, capacity=4).pair, len(seq), plan.needs_lr,
                     plan.temporal_pairs, done, lr_frames=plan.lr_frames)
    files.append(cache.root / "source.json")
    progress.end()
    return StageOutput(files, {"pairs": len(plan.temporal_pairs), "lr_pairs": len(plan.lr_frames),
                               "cache": run.rel(cache.root)})


TEXTURE_FULL = 2.0
"""Mean gradient magnitude (grey levels per pixel) at which texture no longer lowers the
confidence: synthetic surfaces measure 4-9 (1st-50th percentile), their sky 0.3 (median)."""


def texture_weight(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 in ``[0, 1]``: ``min(1, t / TEXTURE_FULL)``, ``t`` the 5x5 mean of the
    grey image's Sobel gradient magnitude (grey levels per pixel) of a uint8 ``image``."""
    import cv2

    grey = to_gray(image).astype(np.float32)
    gx, gy = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8, cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8
    return np.minimum(cv2.blur(np.hypot(gx, gy), (5, 5)) / TEXTURE_FULL, 1.0).astype(np.float32)


def lr_confidence(depth: np.ndarray, flow_lr: np.ndarray, mask_lr: np.ndarray, rig: StereoRig,
                  image: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel confidence ``(H, W)`` float32 of ``depth`` (see the module docstring) from the
    left->right flow ``(H, W, 2)`` and its mask ``(H, W)``; ``rig`` at this size; ``image``: the
    left image on the same grid (its texture weighs the confidence)."""
    h, w = depth.shape
    ok = np.isfinite(depth) & (depth > 0)
    uv, z = project(transform_points(rig.T_rl, backproject(np.where(ok, depth, 1.0), rig.K_left)), rig.K_right)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    f = np.stack([u + flow_lr[..., 0], v + flow_lr[..., 1]], -1)
    err = np.linalg.norm(np.nan_to_num(uv, nan=1e6) - f, axis=-1)
    conf = np.exp(-err) * (mask_lr & ok & (z > 0))
    if image is not None:
        conf = conf * texture_weight(image)
    return conf.astype(np.float32)


"""``export.depth_resolution``: the plate's own pixels (for a rig rectified on the fly, the raw,
distorted left camera's), the rectified left camera at the source size, or the processing grid."""


@dataclasses.dataclass
class ExportGrid:
    """The grid the depth export writes on.

    Attributes:
        rig: the rectified rig at that grid's size (its ``K_left`` is the grid's unless ``raw``).
        guide: the source-size sequence whose left frames guide the upsampling (and, with
            ``raw``, give the plate's frames), or None on the processing grid.
        raw: the raw left camera the depth is warped to, or None for a rectified grid.
        notes: why the grid is not the one asked for.
    """

    rig: StereoRig
    guide: StereoSequence | None = None
    raw: Rectification | None = None
    notes: list[str] = dataclasses.field(default_factory=list)


def _export_grid(run: RunDir, cfg: Config, seq) -> ExportGrid:
    """The grid ``export.depth_resolution`` asks for (``source`` by default), or the nearest one
    that the run can still give (its source clip gone: the processing grid, with a note)."""
    res = cfg.export.depth_resolution
    info = ingest_info(run)
    if res == "processing":
        return ExportGrid(seq.rig)
    if not Path(info.source).exists():
        return ExportGrid(seq.rig, notes=[f"the source clip {info.source} is gone: depth exported at the processing size"])
    plate = plate_sequence(run) if res == "source" and info.rectified_on_the_fly is not False else None
    if plate is not None and plate.rectification is not None:  # back onto the raw plate
        return ExportGrid(plate.rig, plate, plate.rectification)
    if tuple(info.size) == tuple(info.source_size):
        return ExportGrid(seq.rig)
    guide = plate if plate is not None else source_sequence(run)
    return ExportGrid(guide.rig, guide)


def _write_camera(path: Path, grid: ExportGrid, kind: str, plate: Rectification | None) -> Path:
    """``export/depth/camera.json``: the camera of the exported grid (left camera). ``plate``:
    the rectification of a rig rectified on the fly, whose plate camera the pose files describe."""
    rig = grid.rig
    # this grid's camera seen from the plate's, the camera of export/poses_*.txt
    T_plate_camera = np.eye(4) if plate is None or grid.raw is not None else np.linalg.inv(plate.T_rect_raw)
    data = {"width": rig.width, "height": rig.height, "K": np.asarray(rig.K_left).tolist(), "dist": [],
            "T_rectified_camera": np.eye(4).tolist(), "baseline_m": rig.baseline,
            "T_plate_camera": T_plate_camera.tolist(),
            "poses": "T_wc of this camera = T_wc of export/poses_*.txt (the plate's left camera) @ T_plate_camera",
            "depth": "z in the left camera, metres; 0 = no depth", "disparity": "pixels of this grid, f*B/z",
            "pixel_centres": "pixel (u, v) has its centre at image coordinates (u, v)", "frames": "SSSSSS = source index",
            "source": kind, "grid": "rectified"}
    if grid.raw is not None:
        raw = grid.raw.raw
        data.update({
            "K": np.asarray(raw.K_left).tolist(), "dist": np.asarray(raw.dist_left).tolist(),
            "T_rectified_camera": grid.raw.T_rect_raw.tolist(), "grid": "raw",
            "disparity": "fx*B/z with this grid's fx: an inverse depth, not a match offset on this unrectified grid",
            "raw": "the plate's own pixels: the calibrated left camera, OpenCV distortion 'dist' "
                   "(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tx, ty]]]]); the pipeline's rectified camera is turned by "
                   "T_rectified_camera (poses of this camera: T_wc = T_w_rectified @ T_rectified_camera)",
        })
    atomic_write_text(path, json.dumps(data, indent=1))
    return path


PNG_CLIPPED_WARN_SHARE = 0.1
"""A warning names the share of depth beyond :data:`PNG_MAX_DEPTH_M` above this."""


def export_depth_stage(run: RunDir, cfg: Config, device: str = "cpu", progress: Progress | None = None) -> StageOutput:
    """Final depth of every frame for other tools in ``RUN/export/depth/``, named by source
    frame index (:func:`ecsv_recon.export.depth.export_depth_frame`: EXR with the left-right
    confidence, 16-bit mm PNG, PFM disparity, preview), ``camera.json`` (the intrinsics of
    that grid) and ``preview.mp4`` (input | D^0 | after TTT, processing size); with
    ``export.images`` the left frame on the same grid in ``RUN/export/images/``.

    On the source grid (``export.depth_resolution: source``, default) the depth and its
    confidence are upsampled with the rectified source left image as guide
    (:func:`ecsv_recon.export.upsample.export_upsample`), and SGBM's matches on the
    source-size pair where it has them (``export.stereo_guide``); for a rig rectified on the
    fly they are then warped onto the raw plate (:meth:`Rectification.to_raw_grid`), whose
    frames the images are, and its lens ST maps are written beside (:mod:`ecsv_recon.export.stmap`).
    """
    from ..export.depth import PNG_MAX_DEPTH_M, PreviewVideoWriter, export_depth_frame, inverse_depth_range
    from ..export.upsample import export_upsample
    from ..ttt.data import FrameReader
    from ..ttt.flow import precompute_flows
    from ..ttt.plan import ttt_flow_cache

    progress = progress or NullProgress()
    tcfg, seq, _, flow_seq = ttt_inputs(run, cfg, device)
    cache = ttt_flow_cache(run.root, seq, tcfg)
    flow_frames = FrameReader(flow_seq, None, capacity=2)
    kind = final_depth_kind(run, cfg.ttt.enabled)
    src_index = ingest_info(run).indices
    grid = _export_grid(run, cfg, seq)
    notes = list(grid.notes)
    if grid.raw is not None:
        outside = 1.0 - grid.raw.plate_kept_share()  # as `info` gives it
        if outside > 0.001:
            notes.append(f"{100 * outside:.1f} % of the plate (its corners) lies outside the rectified frames the depth "
                         "was computed on: there it is the nearest rectified pixel's, with confidence 0")
            progress.warn(notes[-1])
    out = run.path("export", "depth")
    labels = ["before TTT", "after TTT"] if kind == "ttt" else ["depth"]
    files: list[Path] = []
    # the left-right flow of the confidence: TTT's cached flow, else computed here on two threads
    precompute_flows(cache, flow_frames.pair, len(seq), True, [])
    focal = grid.raw.raw.K_left[0, 0] if grid.raw is not None else grid.rig.focal
    progress.start("depth export", len(seq))
    blank: list[int] = []
    clipped = counted = 0  # pixels beyond the mm PNG's 65.535 m, pixels with depth
    with contextlib.ExitStack() as stack:
        video = None
        for i in range(len(seq)):
            depth = load_depth(run, kind, i, cfg.depth.min_depth)
            key = cache.key_lr(i)
            pf = cache.load(key, depth.shape) or cache.put(key, *flow_frames.pair(i))
            frame = seq.frame(i)
            conf = lr_confidence(depth, pf.flow_ab, pf.mask_ab, seq.rig, frame.left)
            if is_blank(frame.left) or is_blank(frame.right):  # nothing to match: no depth, not a guess
                blank.append(int(src_index[i]))
                depth, conf = np.zeros_like(depth), np.zeros_like(conf)
            if video is None:  # colours fixed by the first frame, for previews and video alike
                pr = inverse_depth_range([depth])
                video = stack.enter_context(PreviewVideoWriter(out / "preview.mp4", labels, pr, fps=10.0))
            shown = [load_depth(run, "initial", i, cfg.depth.min_depth), depth] if kind == "ttt" else [depth]
            video.write(shown, frame.left)
            image = frame.left
            if grid.guide is not None:  # the source frame read once: it guides and is exported
                source, plate = grid.guide.frame_and_raw_left(i)
                image = plate if grid.raw is not None else source.left
                if depth.shape != source.left.shape[:2]:
                    depth, conf = export_upsample(depth, source.left, source.right, grid.guide.rig.focal,
                                                  grid.guide.rig.baseline, conf, cfg.export.stereo_guide)
                if grid.raw is not None:
                    depth, conf = grid.raw.to_raw_grid(depth, conf)  # the rectified source grid -> the plate's own
            if cfg.export.min_confidence > 0:
                depth = np.where(conf >= cfg.export.min_confidence, depth, 0).astype(np.float32)
            clipped += int(np.count_nonzero(depth > PNG_MAX_DEPTH_M))
            counted += int(np.count_nonzero(depth > 0))
            if cfg.export.images:
                files.append(run.path("export", "images", f"{src_index[i]:06d}.png"))
                write_image(files[-1], image)
            files += export_depth_frame(out, src_index[i], depth,
                                        depth_to_disparity(depth, focal, grid.rig.baseline), conf,
                                        npy=cfg.export.depth_npy, preview_range=pr)
            progress.advance(1)
    files.append(out / "preview.mp4")
    if grid.raw is not None:  # compositing a pinhole render over the raw plate needs its lens
        from ..export.stmap import write_lens_stmaps

        raw = grid.raw.raw
        files += write_lens_stmaps(out, raw.K_left, raw.dist_left, (raw.width, raw.height))
    camera = _write_camera(out / "camera.json", grid, cfg.export.depth_resolution, plate_rectification(run))
    files.append(camera)  # last: the folder is complete
    progress.end()
    if blank:
        notes.append(f"{len(blank)} frame(s) with a blank (uniform) view exported without depth (0, confidence 0): "
                     f"source frames {describe_ranges(blank)}")
        progress.warn(notes[-1])
    if clipped > PNG_CLIPPED_WARN_SHARE * max(counted, 1):
        notes.append(f"{100 * clipped / counted:.0f} % of the depth lies beyond {PNG_MAX_DEPTH_M} m, where the "
                     "16-bit mm PNG saturates; read the EXR or PFM for it")
        progress.warn(notes[-1])
    return StageOutput(files, {"frames": len(seq), "depth": kind, "size": [grid.rig.width, grid.rig.height],
                               "grid": "raw" if grid.raw is not None else "rectified", "notes": notes,
                               "blank_frames": blank})


BLANK_GREY_RANGE = 4
"""A view whose grey values span fewer levels than this (black, white, a lens cap) is blank."""


def is_blank(img: np.ndarray) -> bool:
    """Whether a uint8 ``(H, W)`` / ``(H, W, 3)`` image is uniform: no texture to match."""
    grey = to_gray(img)
    return int(grey.max()) - int(grey.min()) < BLANK_GREY_RANGE


def describe_ranges(indices: list[int]) -> str:
    """``[3, 4, 5, 9]`` -> ``"3-5, 9"``."""
    parts, start = [], None
    for k, i in enumerate(indices):
        if start is None:
            start = i
        if k + 1 == len(indices) or indices[k + 1] != i + 1:
            parts.append(f"{start}" if start == i else f"{start}-{i}")
            start = None
    return ", ".join(parts)
