"""Collects a run's records and metrics into :class:`ecsv_recon.export.report.ReportData`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..config import Config
from ..export.report import (
    ReportData,
    _img_png,
    depth_preview_figure,
    edge_figure,
    per_frame_figure,
    render_mesh_thumbnail,
    robust_depth_range,
    trajectory_figure,
    write_report,
)
from ..metrics.depth import DepthErrorSums, edge_survival, temporal_inconsistency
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
    id_set = set(ids)
    kinds = ["initial"] + (["ttt"] if kind == "ttt" else [])
    labels = {"initial": "D0", "ttt": "after TTT"}
    has_gt_depth = seq.gt_depth_paths is not None
    if has_gt_depth:
        rows = [["depth", "AbsRel", "RMSE (m)", "delta<1.25", "delta>1.25 (paper)", "edges kept", "pixels"]]
        metrics["depth"] = {}
        per_frame: dict[str, dict[str, list[float]]] = {"abs_rel": {}, "edges": {}}
        for k in kinds:
            total = DepthErrorSums(depth_max, min_depth=0.0)
            abs_rel, edges = [], []
            for i in range(len(seq)):  # the table counts every frame, the per-frame plots the fused ones
                d, g = np.load(depth_path(run, k, i)), seq.gt_depth(i)
                total.add(d, g)
                if i in id_set:
                    frame = DepthErrorSums(depth_max, min_depth=0.0)
                    frame.add(d, g)
                    abs_rel.append(frame.result().abs_rel)
                    edges.append(edge_survival(d, g))
            e = total.result()
            per_frame["abs_rel"][labels[k]], per_frame["edges"][labels[k]] = abs_rel, edges
            res = {}
            if e.n:
                res = {"abs_rel": e.abs_rel, "rmse_m": e.rmse, "delta_lt_1.25": e.delta_acc_1,
                       "delta_gt_1.25 (paper)": e.delta_exceed_1, "pixels": e.n, "sq_rel": e.sq_rel,
                       "rmse_log": e.rmse_log, "edge_survival_frame_mean": float(np.nanmean(edges))}
                rows.append([k, _fmt(e.abs_rel), _fmt(e.rmse), _fmt(e.delta_acc_1), _fmt(e.delta_exceed_1),
                             _fmt(res["edge_survival_frame_mean"]), str(e.n)])
            metrics["depth"][k] = res
        tables[f"Depth vs ground truth (pixels with GT <= {depth_max:.1f} m)"] = rows
    n_prev = max(0, min(cfg.export.depth_previews, len(ids)))
    if n_prev:
        prev = []
        for i in [ids[int(round(x))] for x in np.linspace(0, len(ids) - 1, n_prev)]:
            row = {"index": i, "left": seq.frame(i).left, "mask": load_mask(run, i)}
            for k in kinds:
                row[k] = np.load(depth_path(run, k, i))
            score = run.path("consistency", "scores", f"{i:06d}.npy")
            if score.is_file():
                row["score"] = np.load(score)
            prev.append(row)
        drange = robust_depth_range([r[k] for r in prev for k in kinds])
        metrics["depth_preview_range_m"] = list(drange)
        figures["depth_previews"] = depth_preview_figure(prev, drange)
        if has_gt_depth:
            edge_rows = [{"index": r["index"], "left": r["left"], "gt": seq.gt_depth(r["index"]),
                          **{k: r[k] for k in kinds}} for r in prev[:3]]
            figures["depth_edges"] = edge_figure(edge_rows, drange)
    # temporal consistency of consecutive fused frames (GT poses where the sequence has them)
    T_tc = gt if gt is not None else poses.T_wc
    temporal: dict[str, list[float]] = {labels[k]: [] for k in kinds}
    pair_frames = [j for a, j in zip(ids, ids[1:])
                   if j == a + 1 and np.all(np.isfinite(T_tc[a])) and np.all(np.isfinite(T_tc[j]))]
    sums = {k: [0.0, 0] for k in kinds}
    for j in pair_frames:
        prev_maps = {k: np.load(depth_path(run, k, j - 1)) for k in kinds}
        cur_maps = {k: np.load(depth_path(run, k, j)) for k in kinds}
        common = np.logical_and.reduce([np.isfinite(m) & (m > 0) for m in prev_maps.values()])
        for k in kinds:
            m, n = temporal_inconsistency(prev_maps[k], cur_maps[k], T_tc[j - 1], T_tc[j], seq.rig.K_left, common)
            temporal[labels[k]].append(m)
            if n:
                sums[k][0] += m * n
                sums[k][1] += n
    if pair_frames:
        metrics["temporal_inconsistency"] = {
            "poses": "gt" if gt is not None else poses.backend,
            **{k: (s / n if n else float("nan")) for k, (s, n) in sums.items()}}
        panels = [(f"temporal inconsistency\n(frame j-1 -> j, {'GT' if gt is not None else poses.backend} poses)",
                   temporal)]
        if has_gt_depth:
            idx = [ids.index(j) for j in pair_frames]
            panels = [("AbsRel vs GT", {lab: [v[x] for x in idx] for lab, v in per_frame["abs_rel"].items()})] + panels
            panels.append(("GT edges kept", {lab: [v[x] for x in idx] for lab, v in per_frame["edges"].items()}))
        figures["depth_per_frame"] = per_frame_figure(pair_frames, panels)

    # mesh
    mesh = o3d.io.read_triangle_mesh(str(run.path("mesh.ply")))
    from ..export.viewer import VIEWER_MAX_POINTS, choose_view, scene_payload
    from ..fusion.consistency import read_cloud_ply

    cloud_xyz, cloud_rgb = read_cloud_ply(run.path("cloud.ply"), max_points=VIEWER_MAX_POINTS)
    verts = np.asarray(mesh.vertices)
    scene_pts = verts[:: max(1, len(verts) // 50_000)] if len(verts) else cloud_xyz
    view = choose_view(poses.T_wc[ids], scene_pts)
    figures["mesh_thumbnail"] = _img_png(render_mesh_thumbnail(mesh, view=view, path=poses.T_wc[ids, :3, 3]))
    viewer = scene_payload(mesh, cloud_xyz, cloud_rgb, poses.T_wc[ids], view, cloud_total=csum.get("cloud_points"))
    metrics["viewer"] = {"triangles": viewer["mesh"]["triangles"], "points": viewer["cloud"]["points"],
                         "view": view.to_dict()}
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
    data = ReportData(f"ecsv-recon run: {Path(info.source).name}", summary, stages, tables, figures, notes, metrics,
                      viewer)
    return write_report(run.root, data), metrics
