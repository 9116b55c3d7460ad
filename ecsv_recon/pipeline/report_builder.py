"""Collects a run's records and metrics into :class:`ecsv_recon.export.report.ReportData`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..config import Config
from ..export.report import (
    ReportData,
    _finish_depth,
    _img_png,
    depth_metrics,
    depth_preview_figure,
    render_mesh_thumbnail,
    trajectory_figure,
    write_report,
)
from .rundir import RunDir
from .artifacts import STAGES, depth_path, final_depth_kind, ingest_info, load_input, load_mask, load_poses, lost_ranges


def _fmt(x, digits: int = 4) -> str:
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def pose_alignment(T_wc: np.ndarray, use: np.ndarray, gt: np.ndarray, timestamps: np.ndarray):
    """(report dict, 4x4 similarity est->GT) from :func:`ecsv_recon.traj.evaluate.evaluate` (se3)."""
    from ..traj.evaluate import evaluate
    from ..traj.io import Trajectory

    T = np.where(use[:, None, None], T_wc, np.nan)
    rep = evaluate(Trajectory.from_poses(T, timestamps, "estimate"), Trajectory.from_poses(gt, timestamps, "gt"),
                   align="se3", associate="index")
    S = np.eye(4)
    S[:3, :3] = rep.align_scale * rep.align_R
    S[:3, 3] = rep.align_t
    return rep, S


def build_report(run: RunDir, cfg: Config) -> tuple[list[Path], dict]:
    """Write the report files of ``run``; returns them and the metrics dict."""
    import open3d as o3d

    seq = load_input(run)
    info = ingest_info(run)
    poses = load_poses(run)
    records = {s: run.read_record(s) for s in STAGES}
    csum = json.loads(run.path("consistency", "summary.json").read_text())
    fsum = json.loads(run.path("fusion", "summary.json").read_text())
    kind = final_depth_kind(run, cfg.ttt.enabled)
    voxel = fsum["params"]["voxel_size"]
    depth_max = fsum["params"]["depth_max"]
    metrics: dict = {"consistency": csum, "fusion": fsum}
    notes = list(poses.notes)
    lost = lost_ranges(poses.valid)
    if lost:
        spans = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in lost)
        notes.append(f"tracking lost (no pose, not fused) for frames {spans}: {int((~poses.valid).sum())} of "
                     f"{len(poses.valid)}")
    tables: dict[str, list[list[str]]] = {}
    figures: dict[str, bytes] = {}

    # poses
    gt = seq.gt_poses
    if gt is not None and poses.backend != "gt" and poses.use.sum() >= 2:
        try:
            rep, _ = pose_alignment(poses.T_wc, poses.use, gt, seq.timestamps)
            metrics["poses"] = rep.to_dict()
            tables["Poses vs ground truth (SE3-aligned)"] = [
                ["metric", "value"], ["ATE RMSE (m)", _fmt(rep.ape_trans_m.rmse)],
                ["ATE max (m)", _fmt(rep.ape_trans_m.max)], ["RPE trans RMSE (m/frame)", _fmt(rep.rpe_trans_m.rmse)],
                ["RPE rot RMSE (deg/frame)", _fmt(rep.rpe_rot_deg.rmse)], ["matched frames", str(rep.n_matched)]]
        except Exception as exc:  # noqa: BLE001 - a metric failing must not lose the report
            notes.append(f"pose evaluation failed: {exc}")
    try:
        from ..traj.io import Trajectory
        from ..traj.plot import plot_trajectories

        if gt is not None and poses.backend != "gt" and poses.use.sum() >= 2:
            tmp = run.path("report_assets", ".traj_tmp.png")
            est = Trajectory.from_poses(np.where(poses.use[:, None, None], poses.T_wc, np.nan), seq.timestamps,
                                        poses.backend)
            plot_trajectories(tmp, Trajectory.from_poses(gt, seq.timestamps, "gt"), {poses.backend: est})
            figures["trajectory"] = tmp.read_bytes()
            tmp.unlink()
    except Exception:  # noqa: BLE001 - fall back to our own plot
        pass
    if "trajectory" not in figures:
        figures["trajectory"] = trajectory_figure(poses.T_wc, poses.valid, gt if poses.backend != "gt" else None,
                                                  poses.backend)

    # depth
    ids = [int(i) for i in np.flatnonzero(poses.use)]
    if seq.gt_depth_paths is not None:
        kinds = ["initial"] + (["ttt"] if kind == "ttt" else [])
        rows = [["depth", "AbsRel", "RMSE (m)", "delta<1.25", "delta>1.25 (paper)", "pixels"]]
        metrics["depth"] = {}
        for k in kinds:
            acc: dict = {}
            for i in range(len(seq)):
                m = depth_metrics(np.load(depth_path(run, k, i)), seq.gt_depth(i), depth_max)
                for key, v in m.items():
                    acc[key] = acc.get(key, 0) + v
            res = _finish_depth(acc)
            metrics["depth"][k] = res
            if res:
                rows.append([k, _fmt(res["abs_rel"]), _fmt(res["rmse_m"]), _fmt(res["delta_lt_1.25"]),
                             _fmt(res["delta_gt_1.25 (paper)"]), str(res["pixels"])])
        tables[f"Depth vs ground truth (pixels with GT <= {depth_max:.1f} m)"] = rows
    n_prev = max(0, min(cfg.export.depth_previews, len(ids)))
    if n_prev:
        prev = []
        for i in [ids[int(round(x))] for x in np.linspace(0, len(ids) - 1, n_prev)]:
            row = {"index": i, "left": seq.frame(i).left, "initial": np.load(depth_path(run, "initial", i)),
                   "mask": load_mask(run, i).astype(float)}
            if kind == "ttt":
                row["ttt"] = np.load(depth_path(run, "ttt", i))
            prev.append(row)
        figures["depth_previews"] = depth_preview_figure(prev, depth_max)

    # mesh
    mesh = o3d.io.read_triangle_mesh(str(run.path("mesh.ply")))
    figures["mesh_thumbnail"] = _img_png(render_mesh_thumbnail(mesh))
    if info.gt_mesh and Path(info.gt_mesh).is_file() and seq.gt_depth_paths is not None and gt is not None:
        from ..fusion.evaluate import observed_gt_points, pose_alignment_se3, score_mesh

        gt_mesh = o3d.io.read_triangle_mesh(info.gt_mesh)
        aligned = poses.backend != "gt"
        in_range: list[np.ndarray] = []

        def gt_depths():
            """Each GT depth map, read once; keeps the in-range values for the alignment arm."""
            for i in ids:
                d = seq.gt_depth(i)
                if aligned:
                    in_range.append(d[(d > 0) & (d <= depth_max)])
                yield d

        gt_pts = observed_gt_points(gt_depths(), gt[ids], seq.rig.K_left, depth_max, voxel)
        m_al = o3d.geometry.TriangleMesh(mesh)
        if aligned:
            # positions alone barely fix the roll about a straight drive: align camera frames,
            # with arms of the median GT depth (see fusion.evaluate.pose_alignment_se3)
            d_in = np.concatenate(in_range)
            arm = float(np.median(d_in)) if d_in.size else 0.0
            m_al.transform(pose_alignment_se3(poses.T_wc, gt, arm, poses.use))
        rows = [["threshold", "precision", "recall", "F-score", "Chamfer (m)"]]
        metrics["mesh"] = {}
        for mult in (1, 2):
            s = score_mesh(m_al, gt_mesh, gt_pts, mult * voxel, n_samples=50_000)
            metrics["mesh"][f"tau_{mult}_voxel"] = s.to_dict()
            rows.append([f"{mult} voxel ({mult * voxel:.3f} m)", _fmt(s.precision), _fmt(s.recall), _fmt(s.fscore),
                         _fmt(s.chamfer)])
        tables["Mesh vs ground-truth mesh"] = rows

    mvc = fsum.get("mesh_vs_cloud", {})
    summary = [
        ("source", info.source), ("frames", f"{len(seq)} ({info.size[0]}x{info.size[1]}, source "
                                            f"{info.source_size[0]}x{info.source_size[1]})"),
        ("poses", f"{poses.backend}: {int(poses.valid.sum())} of {len(seq)} posed, {int(poses.use.sum())} fused"),
        ("depth", f"{cfg.depth.backend}" + (" + TTT" if kind == "ttt" else "")),
        ("consistent pixels", f"{csum['kept_share'] * 100:.1f} % of valid depth ({csum['cloud_points']} cloud points)"),
        ("mesh", f"{fsum['vertices']} vertices, {fsum['triangles']} triangles"),
        ("fusion", f"voxel {voxel:.3f} m, truncation {fsum['params']['truncation']:.3f} m, "
                   f"depth {fsum['params']['depth_min']:.2f}-{depth_max:.1f} m, {fsum['integrate_fps']:.0f} frames/s"),
    ]
    if "median_m" in mvc:
        summary.append(("mesh vs cloud", f"median {mvc['median_m']:.3f} m, {mvc['within_2_voxels'] * 100:.1f} % of "
                                         "vertices within 2 voxels of a consistent point"))
    stages = []
    for s in STAGES[:-1]:
        r = records.get(s)
        stages.append({"stage": s, "status": "done" if r else "disabled", "seconds": r.seconds if r else 0.0})
    data = ReportData(f"ecsv-recon run: {Path(info.source).name}", summary, stages, tables, figures, notes, metrics)
    return write_report(run.root, data), metrics
