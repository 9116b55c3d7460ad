"""The pipeline's stages as plain functions: each reads its inputs from the run directory,
writes its outputs there atomically and returns a typed result listing its files.

The runner (:mod:`ecsv_recon.pipeline.runner`) decides which stages run; each function
here can also be called on its own from Python on a run directory whose upstream stages
are complete. Frames are read one at a time (never all images in memory); per-frame
depth, masks and scores live on disk.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import Config, DepthConfig, IngestConfig, PosesConfig
from ..errors import ConfigError, InputError
from ..geometry import resize_nearest
from ..io.atomic import atomic_path, atomic_write_text
from ..progress import NullProgress, Progress
from ..sequence import StereoSequence
from .artifacts import (
    STAGES, IngestInfo, Poses, depth_path, final_depth_kind, ingest_info, load_input, load_mask, load_poses,
    lost_ranges, save_npy, source_sequence, subset_sequence,
)
from .rundir import RunDir


@dataclass
class StageOutput:
    """What a stage wrote (absolute paths) and a short JSON-able summary."""

    files: list[Path]
    summary: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- helpers


def frame_indices(n: int, cfg: IngestConfig, source: Path) -> list[int]:
    """Source frame indices selected by ``start``/``end``/``stride``."""
    if cfg.stride < 1:
        raise ConfigError(f"ingest.stride must be >= 1, got {cfg.stride}")
    end = n if cfg.end is None else min(cfg.end, n)
    idx = list(range(max(cfg.start, 0), end, cfg.stride))
    if not idx:
        raise InputError(f"no frames selected (sequence has {n}; start={cfg.start}, end={cfg.end})", source)
    return idx


# ----------------------------------------------------------------------------- ingest


def ingest(source: str | Path, run: RunDir, cfg: IngestConfig, progress: Progress | None = None) -> StageOutput:
    """Read the source sequence, select frames, resize to the processing size and write
    ``RUN/input/`` (left/right PNGs, rig.yaml scaled with :meth:`StereoRig.scaled`,
    times.txt, GT poses and depth if the source has them; GT depth resampled nearest to the pixel centres)."""
    import cv2

    from ..io.generic import write_generic_sequence
    from ..io.readers import open_sequence

    progress = progress or NullProgress()
    source = Path(source)
    seq = open_sequence(source, cfg.layout)
    idx = frame_indices(len(seq), cfg, source)
    sw, sh = seq.rig.width, seq.rig.height
    w = cfg.width or (sw if cfg.height is None else int(round(sw * cfg.height / sh)))
    h = cfg.height or (sh if cfg.width is None else int(round(sh * cfg.width / sw)))
    rig = seq.rig.scaled(w, h) if (w, h) != (sw, sh) else seq.rig
    out = run.path("input")

    def resize(img: np.ndarray) -> np.ndarray:
        if img.shape[1] == w and img.shape[0] == h:
            return img
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if w < img.shape[1] else cv2.INTER_LINEAR)

    progress.start("ingest", len(idx))

    def frames():
        for i in idx:
            f = seq.frame(i)
            progress.advance(1)
            yield resize(f.left), resize(f.right)

    depths = None
    if seq.gt_depth_paths is not None:
        depths = (resize_nearest(seq.gt_depth(i), (w, h)) for i in idx)
    poses = None if seq.gt_poses is None else seq.gt_poses[idx]
    write_generic_sequence(out, rig, frames(), np.asarray(seq.timestamps)[idx], poses, depths)
    progress.end()
    gt_mesh = source / "gt_mesh.ply"
    info = IngestInfo(str(source.resolve()), seq.layout, idx, (sw, sh), (w, h), poses is not None,
                      depths is not None, str(gt_mesh.resolve()) if gt_mesh.is_file() else None)
    atomic_write_text(out / "source.json", json.dumps(dataclasses.asdict(info), indent=1))
    files = [out / "rig.yaml", out / "times.txt", out / "source.json"]
    files += [out / d / f"{k:06d}.png" for d in ("left", "right") for k in range(len(idx))]
    if poses is not None:
        files.append(out / "poses.txt")
    if depths is not None:
        files += [out / "depth" / f"{k:06d}.npy" for k in range(len(idx))]
    return StageOutput(files, {"frames": len(idx), "size": [w, h], "source_size": [sw, sh], "layout": seq.layout,
                               "gt_poses": poses is not None, "gt_depth": depths is not None, "notes": seq.notes})


# ----------------------------------------------------------------------------- poses


def estimate_poses_stage(run: RunDir, cfg: PosesConfig, progress: Progress | None = None) -> StageOutput:
    """Poses from the sequence's ground truth (``gt``) or a pose backend of
    :mod:`ecsv_recon.poses` (``orbslam3``, ``colmap-rig``), written to ``RUN/poses/``:
    ``poses.npz`` (``T_wc``, ``valid``, ``use``) and the backend's files
    (:func:`ecsv_recon.poses.result.write_pose_result`). Later stages use only frames with a
    valid pose in the segment with the most valid frames (others are in another frame)."""
    from ..poses.result import PoseResult, write_pose_result

    progress = progress or NullProgress()
    seq = load_input(run)
    info = ingest_info(run)
    n = len(seq)
    progress.start(f"poses ({cfg.backend})", n)
    if cfg.backend == "gt":
        if seq.gt_poses is None:
            raise InputError("the sequence has no ground-truth poses; use --poses orbslam3 (or colmap-rig)",
                             info.source)
        result = PoseResult("gt", seq.gt_poses.copy(), np.ones(n, bool), ["OK"] * n, [(0, n - 1)],
                            {"total": 0.0}, ["ground-truth poses from the sequence"])
        progress.advance(n)
    else:
        try:
            from ..poses import estimate_poses
        except ImportError:
            raise ConfigError(f"pose backend '{cfg.backend}' is not available in this build "
                              "(ecsv_recon.poses.estimate_poses missing); use --poses gt") from None
        pseq = source_sequence(run) if cfg.source_resolution else seq
        kwargs = dict(cfg.options)
        try:
            import inspect

            if "progress" in inspect.signature(estimate_poses).parameters:
                kwargs["progress"] = progress
        except (TypeError, ValueError):
            pass
        result = estimate_poses(pseq, backend=cfg.backend, **kwargs)
    files = list(write_pose_result(result, run.root, seq.timestamps).values())
    valid = np.asarray(result.valid, bool) & np.all(np.isfinite(result.T_wc.reshape(n, -1)), axis=1)
    use = valid.copy()
    notes = list(result.notes)
    main = result.main_segment() if result.segments else None
    if main is not None and len(result.segments) > 1:
        a, b = result.segments[main]
        use[:a] = False
        use[b + 1:] = False
        notes.append(f"{len(result.segments)} tracked segments; fusing the largest (frames {a}-{b})")
    motion = motion_warning(result.T_wc[use], seq.rig.baseline)
    if motion:
        notes.append(motion)
        progress.warn(motion)
    T = np.where(valid[:, None, None], result.T_wc, np.nan)
    npz = run.path("poses", "poses.npz")
    with atomic_path(npz) as tmp:
        np.savez(tmp, T_wc=T, valid=valid, use=use,
                 segments=np.asarray(result.segments, np.int64).reshape(-1, 2))
    meta = run.path("poses", "poses.json")
    atomic_write_text(meta, json.dumps({"backend": result.backend, "notes": notes,
                                        "segments": [list(s) for s in result.segments]}, indent=1))
    progress.end()
    lost = lost_ranges(valid)
    return StageOutput(files + [npz, meta], {"backend": result.backend, "frames": n, "posed": int(valid.sum()),
                                             "used": int(use.sum()), "segments": len(result.segments),
                                             "lost_ranges": lost, "notes": notes})


def motion_warning(T_wc: np.ndarray, baseline: float) -> str | None:
    """A message when the posed frames ``(N, 4, 4)`` barely move or only rotate, else None.

    Stereo still gives metric depth per frame, but temporal pairs then carry no parallax:
    L^T cannot correct depth (a pure rotation maps pixels by a homography, whatever the
    depth), and the multi-view consistency check only compares stereo depth with itself.
    """
    if len(T_wc) < 2:
        return None
    centres = T_wc[:, :3, 3]
    travel = float(np.linalg.norm(centres - centres[0], axis=1).max())
    cos = (np.einsum("nij,ij->n", T_wc[:, :3, :3], T_wc[0, :3, :3]) - 1.0) / 2.0
    turn = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())
    if travel >= 0.5 * baseline:
        return None
    if turn < 2.0:
        return (f"the camera hardly moves ({travel:.3f} m, {turn:.1f} deg over {len(T_wc)} frames): temporal "
                "consistency has no parallax to work with; depth and mesh come from stereo alone")
    return (f"the camera rotates in place ({turn:.0f} deg, {travel:.3f} m of travel): temporal pairs carry no "
            "parallax, so L^T cannot correct depth; depth and mesh come from stereo alone")


# ----------------------------------------------------------------------------- depth


def initial_depth(run: RunDir, cfg: DepthConfig, device: str = "cpu", progress: Progress | None = None) -> StageOutput:
    """Initial stereo depth ``D^0`` of every ingested frame: ``RUN/depth/initial/NNNNNN.npy``
    (float32 z-depth in metres, ``f B / d`` at the processing size; 0 below ``min_depth``).

    ``sgbm`` uses :class:`ecsv_recon.depth.sgbm.SGBMStereo` with ``num_disparities`` and
    ``block_size`` from the config; ``gt`` copies the sequence's ground-truth depth (for
    evaluation on synthetic scenes); other names go to :func:`ecsv_recon.depth.load_backbone`.
    """
    from ..depth import build_backbone, load_backbone, predict_disparity
    from ..geometry import disparity_to_depth

    progress = progress or NullProgress()
    seq = load_input(run)
    if cfg.backend == "gt":  # evaluation: the sequence's ground-truth depth (synthetic scenes)
        if seq.gt_depth_paths is None:
            raise InputError("depth.backend=gt but the sequence has no ground-truth depth", ingest_info(run).source)
        files = []
        progress.start("depth (gt)", len(seq))
        for i in range(len(seq)):
            d = seq.gt_depth(i)
            d[~np.isfinite(d) | (d < cfg.min_depth)] = 0
            p = depth_path(run, "initial", i)
            save_npy(p, d.astype(np.float32))
            files.append(p)
            progress.advance(1)
        progress.end()
        return StageOutput(files, {"backend": "gt", "frames": len(seq)})
    if cfg.backend == "sgbm":
        model = build_backbone("sgbm", max_disparity=cfg.num_disparities, block_size=cfg.block_size)
    else:
        model = load_backbone(cfg.backend, Path(cfg.weights) if cfg.weights else None, device)
    f, B = seq.rig.focal, seq.rig.baseline
    files = []
    progress.start(f"depth ({cfg.backend})", len(seq))
    t0 = time.perf_counter()
    for i in range(len(seq)):
        fr = seq.frame(i)
        disp = predict_disparity(model, fr.left, fr.right)
        d = disparity_to_depth(disp, f, B)
        d[d < cfg.min_depth] = 0
        p = depth_path(run, "initial", i)
        save_npy(p, d.astype(np.float32))
        files.append(p)
        progress.advance(1)
    progress.end()
    secs = time.perf_counter() - t0
    return StageOutput(files, {"backend": cfg.backend, "frames": len(seq), "fps": len(seq) / max(secs, 1e-9)})


# ----------------------------------------------------------------------------- flow / TTT


def _ttt_module():
    from .. import ttt

    missing = [n for n in ("run_ttt", "TTTConfig") if not hasattr(ttt, n)]
    if missing:
        raise ConfigError(f"test-time training is not available in this build (ecsv_recon.ttt lacks "
                          f"{', '.join(missing)}); run with --no-ttt")
    return ttt


def _ttt_setup(run: RunDir, cfg: Config, device: str):
    """(TTTConfig at the processing size on ``device``, input sequence, poses, T_wc for TTT)."""
    from ..config import make_ttt_config

    _ttt_module()
    seq = load_input(run)
    tcfg = make_ttt_config(cfg.ttt)
    tcfg = dataclasses.replace(tcfg, size=(seq.rig.width, seq.rig.height), device=device).validate()
    poses = load_poses(run)
    T = np.where(poses.use[:, None, None], poses.T_wc, np.nan)  # other segments: another frame
    return tcfg, seq, poses, T


def compute_flow(run: RunDir, cfg: Config, device: str = "cpu", progress: Progress | None = None) -> StageOutput:
    """Optical flow (both directions, forward-backward masks) of every pair TTT will use,
    precomputed one pair at a time into the TTT module's cache ``RUN/flow/``
    (:class:`ecsv_recon.ttt.flow.FlowCache`, same keys and source tag as
    :func:`ecsv_recon.ttt.run_ttt`, which then reads it)."""
    from ..ttt.flow import make_pairs, precompute_flows
    from ..ttt.trainer import FrameReader, ttt_flow_cache, valid_pose_mask

    progress = progress or NullProgress()
    tcfg, seq, _, T = _ttt_setup(run, cfg, device)
    n = len(seq)
    cache = ttt_flow_cache(run.root, seq, tcfg)
    need_lr = "lr" in tcfg.losses or ("t" in tcfg.losses and tcfg.joint_mask)
    pairs: list[tuple[int, int]] = []
    if "t" in tcfg.losses:
        ok = valid_pose_mask(T)
        pairs = [(i, j) for i, j in make_pairs(n, tcfg.pairs) if ok[i] and ok[j]]
    src = source_sequence(run) if tcfg.flow_scale > 1 else seq
    progress.start("flow", (n if need_lr else 0) + len(pairs))
    files: list[Path] = []

    def done(path: Path) -> None:
        files.append(path)
        progress.advance(1)

    precompute_flows(cache, FrameReader(src, None, capacity=4).pair, n, need_lr, pairs, done)
    files.append(cache.root / "source.json")
    progress.end()
    return StageOutput(files, {"pairs": len(pairs), "lr_pairs": n if need_lr else 0, "cache": run.rel(cache.root)})


def test_time_training(run: RunDir, cfg: Config, device: str = "cpu", progress: Progress | None = None) -> StageOutput:
    """Fine-tune the stereo backbone on this sequence (:func:`ecsv_recon.ttt.run_ttt`, which
    resumes from its last epoch checkpoint in ``RUN/ttt/``) and write the adapted depth
    ``RUN/depth/ttt/NNNNNN.npy`` (:func:`ecsv_recon.ttt.infer_depth`) and the final weights
    ``RUN/ttt/weights_final.pt``."""
    import torch

    from ..depth import load_backbone
    from ..ttt import infer_depth, run_ttt

    progress = progress or NullProgress()
    if cfg.depth.backend == "sgbm":
        raise ConfigError("TTT needs a learned backbone (depth.backend=compact), not sgbm; or run with --no-ttt")
    tcfg, seq, poses, T = _ttt_setup(run, cfg, device)
    model = load_backbone(cfg.depth.backend, Path(cfg.depth.weights) if cfg.depth.weights else None, device)
    flow_seq = source_sequence(run) if tcfg.flow_scale > 1 else None
    result = run_ttt(seq, T, model, tcfg, run.root, progress, flow_seq=flow_seq)
    wpath = run.path("ttt", "weights_final.pt")
    with atomic_path(wpath) as tmp:
        torch.save(result.state_dict, tmp)
    files: list[Path] = [wpath]
    progress.start("depth (after TTT)", len(seq))
    for i, (d, _disp) in enumerate(infer_depth(model, seq, tuple(tcfg.size), seq.rig, device, tcfg.min_disparity)):
        d = np.where(np.isfinite(d) & (d >= cfg.depth.min_depth), d, 0).astype(np.float32)
        p = depth_path(run, "ttt", i)
        save_npy(p, d)
        files.append(p)
        progress.advance(1)
    progress.end()
    last = result.epochs[-1] if result.epochs else {}
    summary = {"epochs": len(result.epochs), "skipped_steps": int(result.skipped_steps),
               "final_loss": float(last.get("loss", float("nan"))) if last else None,
               "resumed_from": result.resumed_from, "temporal_pairs": len(result.temporal_pairs),
               "seconds": {k: float(v) for k, v in result.timings.items()}, "notes": list(result.notes)}
    if result.skipped_steps:
        progress.warn(f"TTT skipped {result.skipped_steps} step(s) with a non-finite loss or gradient")
    return StageOutput(files, summary)


# ----------------------------------------------------------------------------- consistency


def consistency_stage(run: RunDir, cfg: Config, progress: Progress | None = None) -> StageOutput:
    """Multi-view consistency of the final depth (:mod:`ecsv_recon.fusion.consistency`):
    ``RUN/consistency/{masks,scores}/``, ``summary.json`` and ``RUN/cloud.ply``."""
    from ..fusion.consistency import run_consistency
    from ..fusion.tsdf import stereo_depth_max

    progress = progress or NullProgress()
    seq = load_input(run)
    poses = load_poses(run)
    kind = final_depth_kind(run, cfg.ttt.enabled)
    c = cfg.consistency
    max_depth = c.max_depth
    if max_depth is None:
        max_depth = cfg.fusion.depth_max or stereo_depth_max(seq.rig.focal, seq.rig.baseline, cfg.fusion.max_rel_error)
    ids = [int(i) for i in np.flatnonzero(poses.use)]
    if not ids:
        raise InputError("no frame has a valid pose; nothing to fuse", run.path("poses"))
    if len(ids) < 2:
        progress.warn("only one posed frame: the multi-view consistency check cannot run, all its depth is kept")
    elif len(ids) <= c.min_views:
        progress.warn(f"only {len(ids)} posed frames: consistency asks {len(ids) - 1} neighbour(s) to agree "
                      f"instead of consistency.min_views={c.min_views}")
    summary = run_consistency(
        ids, lambda i: np.load(depth_path(run, kind, i)), lambda i: seq.frame(i).left, poses.T_wc,
        seq.rig.K_left, run.path("consistency"), c.neighbours, c.min_views, c.rel_tol, max_depth,
        c.cloud_stride, progress, cloud_path=run.path("cloud.ply"),
    )
    files = [run.path("cloud.ply"), run.path("consistency", "summary.json")]
    files += [run.path("consistency", d, f"{i:06d}.{e}") for i in ids for d, e in (("masks", "png"), ("scores", "npy"))]
    return StageOutput(files, {**summary.to_dict(), "depth": kind})


# ----------------------------------------------------------------------------- fusion


def fusion_stage(run: RunDir, cfg: Config, device: str | None = None, progress: Progress | None = None) -> StageOutput:
    """TSDF fusion of the final depth (consistency-masked) into ``RUN/mesh.ply`` (+ the
    other ``export.mesh_formats``); ``RUN/fusion/summary.json`` holds the resolved
    parameters, timings and the mesh-vs-cloud agreement."""
    from ..export.mesh import save_mesh
    from ..fusion.tsdf import default_fusion_params, fuse_frames

    progress = progress or NullProgress()
    seq = load_input(run)
    poses = load_poses(run)
    kind = final_depth_kind(run, cfg.ttt.enabled)
    f = cfg.fusion
    csum = json.loads(run.path("consistency", "summary.json").read_text())
    _, p50, p98 = csum.get("kept_depth_percentiles", [None] * 3)
    params = default_fusion_params(
        seq.rig.focal, seq.rig.baseline, p98, f.voxel_size, f.trunc_voxels, f.depth_min, f.depth_max,
        f.max_rel_error, p50, weight_threshold=f.weight_threshold, min_component_share=f.min_component_share,
        min_component_triangles=f.min_component_triangles, block_count=f.block_count,
        block_resolution=f.block_resolution, device=device or f.device,
    )
    ids = [int(i) for i in np.flatnonzero(poses.use)]

    def frames():
        for i in ids:
            d = np.load(depth_path(run, kind, i))
            if f.use_consistency:
                d = np.where(load_mask(run, i), d, 0).astype(np.float32)
            yield d, seq.frame(i).left, poses.T_wc[i]

    res = fuse_frames(frames(), seq.rig.K_left, params, len(ids), progress)
    if len(res.mesh.triangles) == 0:
        progress.warn("the fused mesh is empty: no depth survived the consistency check and depth range "
                      f"({params.depth_min:g}-{params.depth_max:g} m)")
    files = []
    formats = [fmt.lower().lstrip(".") for fmt in cfg.export.mesh_formats]
    if "ply" not in formats:
        formats.insert(0, "ply")
    for fmt in formats:
        if fmt not in ("ply", "obj", "glb"):
            raise ConfigError(f"export.mesh_formats: unknown format '{fmt}' (ply, obj, glb)")
        p = run.path(f"mesh.{fmt}")
        save_mesh(res.mesh, p)
        files.append(p)
    agree = mesh_cloud_agreement(res.mesh, run.path("cloud.ply"), params.voxel_size)
    summary = {
        "vertices": len(res.mesh.vertices), "triangles": len(res.mesh.triangles), "frames": res.frames,
        "integrate_fps": res.fps, "params": {**dataclasses.asdict(params), "truncation": params.truncation},
        "depth": kind, "mesh_vs_cloud": agree,
    }
    sp = run.path("fusion", "summary.json")
    atomic_write_text(sp, json.dumps(summary, indent=1))
    files.append(sp)
    return StageOutput(files, summary)


def mesh_cloud_agreement(mesh, cloud_path: Path, voxel: float, max_points: int = 200_000) -> dict:
    """Distances from mesh vertices to the nearest consistent-cloud point (m): median, 90th
    percentile and the share within 1 and 2 voxels."""
    from scipy.spatial import cKDTree

    from ..fusion.consistency import read_cloud_ply

    v = np.asarray(mesh.vertices)
    pts, _ = read_cloud_ply(cloud_path, max_points=max_points)
    if len(v) == 0 or len(pts) == 0:
        return {"vertices": int(len(v)), "cloud_points": int(len(pts))}
    d, _ = cKDTree(pts).query(v, k=1, workers=1)
    return {"median_m": float(np.median(d)), "p90_m": float(np.percentile(d, 90)),
            "within_1_voxel": float(np.mean(d <= voxel)), "within_2_voxels": float(np.mean(d <= 2 * voxel)),
            "cloud_points_used": int(len(pts))}


# ----------------------------------------------------------------------------- export


def _export_depth(run: RunDir, cfg: Config, seq: StereoSequence, poses: Poses) -> list[Path]:
    """Final depth of every fused frame via :func:`ecsv_recon.export.depth.export_depth_frame`."""
    from ..export.depth import export_depth_frame
    from ..geometry import depth_to_disparity

    kind = final_depth_kind(run, cfg.ttt.enabled)
    src = ingest_info(run).indices
    files: list[Path] = []
    for i in np.flatnonzero(poses.use):
        i = int(i)
        d = np.load(depth_path(run, kind, i))
        score = np.load(run.path("consistency", "scores", f"{i:06d}.npy"))
        conf = np.nan_to_num(score, nan=0.0).astype(np.float32)
        files += export_depth_frame(run.path("export", "depth"), src[i], d,
                                    depth_to_disparity(d, seq.rig.focal, seq.rig.baseline), conf)
    return files


def export_stage(run: RunDir, cfg: Config, progress: Progress | None = None) -> StageOutput:
    """Files for other tools and the report: ``RUN/export/poses_{tum,kitti}.txt``,
    ``RUN/export/colmap/`` (text model), ``RUN/transforms.json`` (nerfstudio),
    ``RUN/export/depth/`` (:func:`ecsv_recon.export.depth.export_depth_frame`),
    ``RUN/report.{html,md,json}``."""
    from ..export.colmap_text import write_colmap_text
    from ..export.nerfstudio import write_transforms_json
    from ..export.poses import write_pose_exports
    from ..fusion.consistency import read_cloud_ply

    progress = progress or NullProgress()
    seq = load_input(run)
    poses = load_poses(run)
    n = len(seq)
    progress.start("export", 4)
    files = write_pose_exports(run.path("export"), poses.T_wc, seq.timestamps, poses.valid)
    progress.advance(1)
    names = [f"{i:06d}.png" for i in range(n)]
    if cfg.export.depth:
        files += _export_depth(run, cfg, seq, poses)
    if cfg.export.colmap:
        pts, cols = read_cloud_ply(run.path("cloud.ply"), max_points=cfg.export.colmap_max_points)
        files += write_colmap_text(run.path("export", "colmap"), seq.rig.K_left, seq.rig.width, seq.rig.height,
                                   poses.T_wc, names, poses.use, pts, cols)
    progress.advance(1)
    if cfg.export.nerfstudio:
        files.append(write_transforms_json(run.path("transforms.json"), seq.rig.K_left, seq.rig.width,
                                           seq.rig.height, poses.T_wc, [f"input/left/{nm}" for nm in names],
                                           poses.use, "cloud.ply"))
    progress.advance(1)
    summary: dict = {}
    if cfg.export.report:
        from .report_builder import build_report

        rep_files, metrics = build_report(run, cfg)
        files += rep_files
        summary["metrics"] = metrics
    progress.advance(1)
    progress.end()
    summary["files"] = [run.rel(f) for f in files]
    return StageOutput(files, summary)
