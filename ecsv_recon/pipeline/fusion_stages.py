"""The fusion stages of the pipeline: multi-view consistency, TSDF fusion, and the exports
and report of a whole run. They read the final depth that the depth stages left
(:mod:`ecsv_recon.pipeline.depth_stages`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..config import Config
from ..errors import InputError
from ..io.atomic import atomic_write_text
from ..progress import NullProgress, Progress
from .artifacts import exported_camera, final_depth_kind, ingest_info, load_depth, load_input, load_mask, load_poses, plate_rectification
from .rundir import RunDir
from .stages import StageOutput, pose_failure_message

# ----------------------------------------------------------------------------- consistency


BEYOND_MAX_WARN_SHARE = 0.4
"""Warn when more than this share of the depth lies beyond the fusion's depth limit."""


def consistency_stage(run: RunDir, cfg: Config, progress: Progress | None = None) -> StageOutput:
    """Multi-view consistency of the final depth (:mod:`ecsv_recon.fusion.consistency`):
    ``RUN/consistency/{masks,scores}/``, ``summary.json`` and ``RUN/cloud.ply``."""
    from ..fusion.consistency import run_consistency
    from ..fusion.tsdf import depth_quantiles, stereo_depth_max

    progress = progress or NullProgress()
    seq = load_input(run)
    poses = load_poses(run)
    kind = final_depth_kind(run, cfg.ttt.enabled)
    c = cfg.consistency
    ids = [int(i) for i in np.flatnonzero(poses.use)]
    f = cfg.fusion
    # the scene floor of the derived limit and the fusion's cap (98th percentile of all the
    # final depth, beyond the limit too): not read when fusion.depth_max fixes the limit
    scene = p98 = None
    if f.depth_max is None:
        q = depth_quantiles((load_depth(run, kind, i, cfg.depth.min_depth) for i in ids), (f.scene_share, 0.98))
        if q is not None:
            scene, p98 = (q[0] if f.scene_share > 0 else None), q[1]
    max_depth = c.max_depth
    if max_depth is None:
        max_depth = f.depth_max or stereo_depth_max(seq.rig.focal, seq.rig.baseline, f.max_rel_error,
                                                    scene_depth=scene)
    if not ids:
        raise InputError("nothing to fuse: " + pose_failure_message(poses.backend, 0, len(seq), ingest_info(run).gt_poses),
                         run.path("poses"))
    if len(ids) < 2:
        progress.warn("only one posed frame: the multi-view consistency check cannot run, all its depth is kept")
    elif len(ids) <= c.min_views:
        progress.warn(f"only {len(ids)} posed frames: consistency asks {len(ids) - 1} neighbour(s) to agree "
                      f"instead of consistency.min_views={c.min_views}")
    summary = run_consistency(
        ids, lambda i: load_depth(run, kind, i, cfg.depth.min_depth), lambda i: seq.frame(i).left, poses.T_wc,
        seq.rig.K_left, run.path("consistency"), c.neighbours, c.min_views, c.rel_tol, max_depth,
        c.cloud_stride, progress, cloud_path=run.path("cloud.ply"),
    )
    if summary.beyond_max_share > BEYOND_MAX_WARN_SHARE:
        why = (f"where 0.25 px of disparity error is {100 * f.max_rel_error:g} % of depth; to fuse farther "
               f"surfaces: --set fusion.scene_share=S (at least that share of the depth; now {f.scene_share:g}) or "
               "--set fusion.depth_max=M"
               if c.max_depth is None and f.depth_max is None else "the depth limit of the config")
        progress.warn(f"{100 * summary.beyond_max_share:.0f} % of the depth lies beyond {max_depth:.2f} m and is "
                      f"not fused ({why})")
    files = [run.path("cloud.ply"), run.path("consistency", "summary.json")]
    files += [run.path("consistency", d, f"{i:06d}.{e}") for i in ids for d, e in (("masks", "png"), ("scores", "npy"))]
    return StageOutput(files, {**summary.to_dict(), "depth": kind, "scene_depth_m": scene, "depth_p98_m": p98})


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
    _, p50, _ = csum.get("kept_depth_percentiles", [None] * 3)
    rec = run.read_record("consistency")
    summary = rec.summary if rec is not None else {}
    scene, p98 = summary.get("scene_depth_m"), summary.get("depth_p98_m")  # the floor and cap of the depth limit
    # an explicit consistency.max_depth is the limit of what was checked, and so of what is fused
    depth_max = f.depth_max if f.depth_max is not None else cfg.consistency.max_depth
    params = default_fusion_params(
        seq.rig.focal, seq.rig.baseline, p98, f.voxel_size, f.trunc_voxels, f.depth_min, depth_max,
        f.max_rel_error, p50, weight_threshold=f.weight_threshold, min_component_share=f.min_component_share,
        min_component_triangles=f.min_component_triangles, block_count=f.block_count,
        block_resolution=f.block_resolution, device=device or f.device, scene_depth_m=scene,
    )
    ids = [int(i) for i in np.flatnonzero(poses.use)]

    def frames():
        for i in ids:
            d = load_depth(run, kind, i, cfg.depth.min_depth)
            if f.use_consistency:
                d = np.where(load_mask(run, i), d, 0).astype(np.float32)
            yield d, seq.frame(i).left, poses.T_wc[i]

    res = fuse_frames(frames(), seq.rig.K_left, params, len(ids), progress)
    if len(res.mesh.triangles) == 0:
        progress.warn("the fused mesh is empty: no depth survived the consistency check and depth range "
                      f"({params.depth_min:g}-{params.depth_max:g} m); a wider range: --set fusion.depth_max=M, "
                      "a looser check: --set consistency.rel_tol=R")
    files = []
    formats = [fmt.lower().lstrip(".") for fmt in cfg.export.mesh_formats]
    if "ply" not in formats:
        formats.insert(0, "ply")
    for fmt in formats:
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


@dataclasses.dataclass
class CameraGrid:
    """The pixel grid the camera exports describe: intrinsics ``K`` (3, 3) of a ``width`` x
    ``height`` left image, its OpenCV distortion ``dist`` (empty: a pinhole, the rectified
    camera), ``T_rect_cam`` (4, 4) the pipeline's rectified camera from this one (exported poses
    are ``T_wc @ T_rect_cam``), and per processed frame its image and depth (paths relative to
    the run folder; ``depths`` None when there are none on this grid)."""

    K: np.ndarray
    width: int
    height: int
    images: list[str]
    depths: list[str] | None
    dist: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    T_rect_cam: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))


def camera_grid(run: RunDir, cfg: Config, n: int) -> CameraGrid:
    """The exported depth's grid (the source plate's by default) when the depth export wrote
    its images (``export.images``), else the processing grid of ``RUN/input/left/``."""
    cam = exported_camera(run) if cfg.export.depth and cfg.export.images else None
    if cam is not None:
        names = [f"{i:06d}" for i in ingest_info(run).indices]
        return CameraGrid(np.asarray(cam["K"], float), int(cam["width"]), int(cam["height"]),
                          [f"export/images/{nm}.png" for nm in names], [f"export/depth/{nm}.png" for nm in names],
                          np.asarray(cam.get("dist", []), float), np.asarray(cam.get("T_rectified_camera", np.eye(4)), float))
    rig = load_input(run).rig
    return CameraGrid(rig.K_left, rig.width, rig.height, [f"input/left/{i:06d}.png" for i in range(n)], None)


def _lens_problem(check, *args) -> str | None:
    """Why an export format cannot describe the grid's lens (``check`` raises ValueError), or None."""
    try:
        check(*args)
    except ValueError as exc:
        return str(exc)
    return None


def export_stage(run: RunDir, cfg: Config, progress: Progress | None = None) -> StageOutput:
    """Files for other tools and the report: ``RUN/export/poses_{tum,kitti}.txt``,
    ``RUN/export/colmap/`` (text model) and ``RUN/transforms.json`` (nerfstudio) on the grid of
    :func:`camera_grid`, ``RUN/report.{html,md,json}`` (per-frame depth: the ``depth_export`` stage)."""
    from ..export.colmap_text import colmap_camera, write_colmap_text
    from ..export.nerfstudio import nerfstudio_distortion, write_transforms_json
    from ..export.poses import write_pose_exports
    from ..fusion.consistency import read_cloud_ply

    progress = progress or NullProgress()
    seq = load_input(run)
    poses = load_poses(run)
    progress.start("export", 4)
    grid = camera_grid(run, cfg, len(seq))
    T_wc = poses.T_wc @ grid.T_rect_cam  # the camera of the exported images (the raw plate's, for a raw rig)
    # the plate's own left camera, whatever the grid (pose files given back are read as this camera);
    # the main tracked segment only (poses.use): another segment is another map, in its own frame
    rect = plate_rectification(run)
    T_plate = grid.T_rect_cam if rect is None else rect.T_rect_raw
    files = write_pose_exports(run.path("export"), poses.T_wc @ T_plate, seq.timestamps, poses.use)
    progress.advance(1)
    # a lens model the format lacks (thin prism, tilt, rational): that file is left out, with a note
    colmap_lens = _lens_problem(colmap_camera, grid.K, grid.dist)
    nerfstudio_lens = _lens_problem(nerfstudio_distortion, grid.dist)
    notes = [f"{name} left out: {why}" for name, why, wanted in
             (("export/colmap", colmap_lens, cfg.export.colmap),
              ("transforms.json", nerfstudio_lens, cfg.export.nerfstudio)) if why and wanted]
    if cfg.export.colmap and not colmap_lens:
        pts, cols = read_cloud_ply(run.path("cloud.ply"), max_points=cfg.export.colmap_max_points)
        files += write_colmap_text(run.path("export", "colmap"), grid.K, grid.width, grid.height,
                                   T_wc, [Path(p).name for p in grid.images], poses.use, pts, cols,
                                   max_points=cfg.export.colmap_max_points, dist=grid.dist)
    progress.advance(1)
    if cfg.export.nerfstudio and not nerfstudio_lens:
        files.append(write_transforms_json(run.path("transforms.json"), grid.K, grid.width, grid.height, T_wc,
                                           grid.images, poses.use, "cloud.ply", grid.depths, dist=grid.dist))
    for note in notes:
        progress.warn(note)
    progress.advance(1)
    summary: dict = {"notes": notes}
    if cfg.export.report:
        from .report_builder import build_report, ttt_regression_note

        rep_files, metrics = build_report(run, cfg)
        note = ttt_regression_note(metrics)
        if note:
            progress.warn(note)
        files += rep_files
        summary["metrics"] = metrics
    progress.advance(1)
    progress.end()
    summary["files"] = [run.rel(f) for f in files]
    return StageOutput(files, summary)
