"""Collects a run's records and metrics into :class:`ecsv_recon.export.report.ReportData`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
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
from ..metrics.depth import BoundaryErrorSums, DepthErrorSums, temporal_inconsistency
from ..sequence import StereoSequence
from .rundir import RunDir
from .artifacts import (STAGES, IngestInfo, Poses, depth_path, exported_camera, final_depth_kind, format_frame_ranges,
                        ingest_info, load_input, load_mask, load_poses, lost_ranges, source_sequence)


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


@dataclass
class _Report:
    """A run's loaded artefacts and the report parts collected from them.

    The section functions below read the inputs and add to ``metrics`` (report.json),
    ``tables`` (title -> rows, header first), ``figures`` (name -> PNG bytes) and ``notes``,
    in the order the report shows them.
    """

    run: RunDir
    cfg: Config
    seq: StereoSequence
    info: IngestInfo
    poses: Poses
    kind: str
    """Final depth: ``"ttt"`` or ``"initial"``."""
    csum: dict
    """``consistency/summary.json``."""
    fsum: dict
    """``fusion/summary.json``."""
    metrics: dict = field(default_factory=dict)
    tables: dict[str, list[list[str]]] = field(default_factory=dict)
    figures: dict[str, bytes] = field(default_factory=dict)
    captions: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def voxel(self) -> float:
        """TSDF voxel size (m)."""
        return self.fsum["params"]["voxel_size"]

    @property
    def depth_max(self) -> float:
        """Fusion's depth cut-off (m); also the GT-depth range of the depth metrics."""
        return self.fsum["params"]["depth_max"]

    @property
    def ids(self) -> list[int]:
        """Fused frames (valid pose and used), ascending."""
        return [int(i) for i in np.flatnonzero(self.poses.use)]

    @property
    def kinds(self) -> list[str]:
        """Depth kinds compared: ``initial`` (D0), plus ``ttt`` when that is the final depth."""
        return ["initial"] + (["ttt"] if self.kind == "ttt" else [])

    @property
    def estimated_vs_gt(self) -> bool:
        """GT poses exist, the poses are not them, and at least two frames are used."""
        return self.seq.gt_poses is not None and self.poses.backend != "gt" and self.poses.use.sum() >= 2


_LABELS = {"initial": "D0", "ttt": "after TTT"}


def ttt_regression_note(metrics: dict, tolerance: float = 1.05) -> str | None:
    """A warning when the depth after TTT is less consistent over time than D^0 (the report's
    ``metrics["temporal_inconsistency"]``, more than ``tolerance`` times D^0's), else None."""
    t = metrics.get("temporal_inconsistency") or {}
    before, after = t.get("initial"), t.get("ttt")
    if before is None or after is None or not np.isfinite(before) or not np.isfinite(after) or after <= tolerance * before:
        return None
    return (f"TTT made the depth less consistent over time than the backbone's (temporal inconsistency {before:.3g} "
            f"-> {after:.3g} with {t.get('poses')} poses): check the poses, or compare with --no-ttt")


def merge_stage_warnings(notes: list[str], warnings: dict[str, list[str]]) -> list[str]:
    """``notes`` with each stage's ``warnings`` (stage -> messages, in pipeline order) tagged
    ``warning (stage): ...``; a warning that repeats a note (the poses stage warns of what it
    notes: little motion, several segments) takes the note's place instead of a second line."""
    out = list(notes)
    for stage, messages in warnings.items():
        for w in messages:
            tagged = f"warning ({stage}): {w}"
            if w in out:
                out[out.index(w)] = tagged
            else:
                out.append(tagged)
    return out


def build_report(run: RunDir, cfg: Config) -> tuple[list[Path], dict]:
    """Write the report files of ``run``; returns them and the metrics dict."""
    seq = load_input(run)
    info = ingest_info(run)
    poses = load_poses(run)
    records = {s: run.read_record(s) for s in STAGES}
    csum = json.loads(run.path("consistency", "summary.json").read_text())
    fsum = json.loads(run.path("fusion", "summary.json").read_text())
    r = _Report(run, cfg, seq, info, poses, final_depth_kind(run, cfg.ttt.enabled), csum, fsum,
                metrics={"consistency": csum, "fusion": fsum}, notes=list(poses.notes))
    if records["ingest"] and records["ingest"].summary.get("size_choice"):
        r.notes.insert(0, f"processed {records['ingest'].summary['size_choice']}")
    # the warnings the terminal showed, so the report does not read as all clear
    r.notes = merge_stage_warnings(r.notes, {s: rec.summary.get("warnings", []) for s in STAGES
                                             if (rec := records.get(s)) is not None})
    lost = lost_ranges(poses.valid)
    if lost:
        spans = format_frame_ranges(lost)
        r.notes.append(f"tracking lost (no pose, not fused) for frames {spans}: {int((~poses.valid).sum())} of "
                       f"{len(poses.valid)}")
    _pose_section(r)
    per_frame = _depth_vs_gt_section(r) if r.seq.gt_depth_paths is not None else None
    _depth_preview_section(r)
    _temporal_section(r, per_frame)
    _self_consistency_section(r)
    note = ttt_regression_note(r.metrics)
    if note:
        r.notes.append(note)
    mesh, viewer = _mesh_section(r)
    if (r.info.gt_mesh and Path(r.info.gt_mesh).is_file() and r.seq.gt_depth_paths is not None
            and r.seq.gt_poses is not None):
        _mesh_vs_gt_section(r, mesh)
    stages = []
    for s in STAGES[:-1]:  # not export: the report is written inside it
        rec = records.get(s)
        stages.append({"stage": s, "status": "done" if rec else "disabled", "seconds": rec.seconds if rec else 0.0})
    r.metrics["run"] = {  # the summary table's numbers, for scripts
        "source": str(info.source), "frames": len(seq), "size": list(info.size), "source_size": list(info.source_size),
        "poses_backend": poses.backend, "posed": int(poses.valid.sum()), "fused": int(poses.use.sum()),
        "depth_backend": cfg.depth.backend, "depth": r.kind, "stage_seconds": {d["stage"]: d["seconds"] for d in stages},
        "export_grid": _export_grid_summary(run) if cfg.export.depth else None}
    data = ReportData(f"ecsv-recon run: {Path(r.info.source).name}", _summary_rows(r), stages, r.tables, r.figures,
                      r.notes, r.metrics, viewer, r.captions)
    return write_report(run.root, data), r.metrics


def _pose_section(r: _Report) -> None:
    """Estimated vs GT poses (SE3-aligned ATE / RPE table, ``metrics["poses"]``) and the
    ``trajectory`` figure (evo-style plot against GT, else our own top view)."""
    poses, seq, gt = r.poses, r.seq, r.seq.gt_poses
    if r.estimated_vs_gt:
        try:
            rep, _ = pose_alignment(poses.T_wc, poses.use, gt, seq.timestamps)
            r.metrics["poses"] = rep.to_dict()
            r.tables["Poses vs ground truth (SE3-aligned)"] = [
                ["metric", "value"], ["ATE RMSE (m)", _fmt(rep.ape_trans_m.rmse)],
                ["ATE max (m)", _fmt(rep.ape_trans_m.max)], ["RPE trans RMSE (m/frame)", _fmt(rep.rpe_trans_m.rmse)],
                ["RPE rot RMSE (deg/frame)", _fmt(rep.rpe_rot_deg.rmse)], ["matched frames", str(rep.n_matched)]]
        except Exception as exc:  # noqa: BLE001 - a metric failing must not lose the report
            r.notes.append(f"pose evaluation failed: {exc}")
    try:
        from ..traj.io import Trajectory
        from ..traj.plot import plot_trajectories

        if r.estimated_vs_gt:
            tmp = r.run.path("report_assets", ".traj_tmp.png")
            est = Trajectory.from_poses(np.where(poses.use[:, None, None], poses.T_wc, np.nan), seq.timestamps,
                                        poses.backend)
            plot_trajectories(tmp, Trajectory.from_poses(gt, seq.timestamps, "gt"), {poses.backend: est})
            r.figures["trajectory"] = tmp.read_bytes()
            tmp.unlink()
    except Exception:  # noqa: BLE001 - fall back to our own plot
        pass
    if "trajectory" not in r.figures:
        r.figures["trajectory"] = trajectory_figure(poses.T_wc, poses.valid, gt if poses.backend != "gt" else None,
                                                    poses.backend)


def _depth_vs_gt_section(r: _Report) -> dict[str, dict[str, list[float]]]:
    """Depth vs GT table and ``metrics["depth"]`` per kind (every frame, GT <= ``depth_max``;
    depth boundaries in the style of iBims-1 over all GT, :class:`BoundaryErrorSums`).

    Returns:
        Per-frame values of the fused frames (``ids`` order): ``{"abs_rel" | "edges":
        {label: [value per frame]}}`` (``edges``: boundary completeness, px), labels as in
        :data:`_LABELS`.
    """
    id_set = set(r.ids)
    rows = [["depth", "AbsRel", "RMSE (m)", "delta<1.25", "delta>1.25 (paper)", "edge completeness (px)",
             "edge accuracy (px)", "pixels"]]
    r.metrics["depth"] = {}
    per_frame: dict[str, dict[str, list[float]]] = {"abs_rel": {}, "edges": {}}
    for k in r.kinds:
        total = DepthErrorSums(r.depth_max, min_depth=0.0)
        edges_total = BoundaryErrorSums()
        abs_rel, edges = [], []
        for i in range(len(r.seq)):  # the table counts every frame, the per-frame plots the fused ones
            d, g = np.load(depth_path(r.run, k, i)), r.seq.gt_depth(i)
            total.add(d, g)
            frame_edges = BoundaryErrorSums()
            frame_edges.add(d, g)
            edges_total.merge(frame_edges)
            if i in id_set:
                frame = DepthErrorSums(r.depth_max, min_depth=0.0)
                frame.add(d, g)
                abs_rel.append(frame.result().abs_rel)
                edges.append(frame_edges.result()["boundary_completeness_px"])
        e = total.result()
        per_frame["abs_rel"][_LABELS[k]], per_frame["edges"][_LABELS[k]] = abs_rel, edges
        res = {}
        if e.n:
            res = {"abs_rel": e.abs_rel, "rmse_m": e.rmse, "delta_lt_1.25": e.delta_acc_1,
                   "delta_gt_1.25 (paper)": e.delta_exceed_1, "pixels": e.n, "sq_rel": e.sq_rel,
                   "rmse_log": e.rmse_log, **edges_total.result()}
            rows.append([k, _fmt(e.abs_rel), _fmt(e.rmse), _fmt(e.delta_acc_1), _fmt(e.delta_exceed_1),
                         _fmt(res["boundary_completeness_px"]), _fmt(res["boundary_accuracy_px"]), str(e.n)])
        r.metrics["depth"][k] = res
    from ..ttt.evaluate import evaluate_export

    exported = evaluate_export(r.run, len(r.seq), r.depth_max)
    if exported:  # the files a user takes away, on their own (the source's) grid and its GT
        r.metrics["depth"]["export"] = exported
        w, h = exported["size"]
        rows.append([f"exported, {w}x{h}"] + [_fmt(exported[f"gt_{m}"]) for m in (
            "abs_rel", "rmse", "delta_acc_1", "delta_exceed_1", "boundary_completeness_px", "boundary_accuracy_px")]
            + [str(exported["gt_n"])])
    r.tables[f"Depth vs ground truth (pixels with GT <= {r.depth_max:.1f} m; edges over all GT)"] = rows
    return per_frame


def _depth_preview_section(r: _Report) -> None:
    """``depth_previews`` figure of ``cfg.export.depth_previews`` evenly spaced fused frames
    (left image, each kind's depth, consistency mask and score) and, with GT depth, the
    ``depth_edges`` figure of the first three; ``metrics["depth_preview_range_m"]``."""
    ids = r.ids
    n_prev = max(0, min(r.cfg.export.depth_previews, len(ids)))
    if not n_prev:
        return
    prev = []
    for i in [ids[int(round(x))] for x in np.linspace(0, len(ids) - 1, n_prev)]:
        row = {"index": i, "left": r.seq.frame(i).left, "mask": load_mask(r.run, i)}
        for k in r.kinds:
            row[k] = np.load(depth_path(r.run, k, i))
        score = r.run.path("consistency", "scores", f"{i:06d}.npy")
        if score.is_file():
            row["score"] = np.load(score)
        prev.append(row)
    drange = robust_depth_range([p[k] for p in prev for k in r.kinds])
    r.metrics["depth_preview_range_m"] = list(drange)
    r.figures["depth_previews"] = depth_preview_figure(prev, drange)
    if "ttt" not in r.kinds:
        r.captions["depth_previews"] = "Depth (without test-time training), the multi-view consistency"
    if r.seq.gt_depth_paths is not None:
        edge_rows = [{"index": p["index"], "left": p["left"], "gt": r.seq.gt_depth(p["index"]),
                      **{k: p[k] for k in r.kinds}} for p in prev[:3]]
        r.figures["depth_edges"] = edge_figure(edge_rows, drange)


def _temporal_section(r: _Report, per_frame: dict[str, dict[str, list[float]]] | None) -> None:
    """Temporal inconsistency of consecutive fused frames ``j-1 -> j`` (GT poses where the
    sequence has them, camera-to-world ``(4, 4)``), over pixels valid in every kind's frame
    ``j-1``: ``metrics["temporal_inconsistency"]`` (pixel-weighted means) and the
    ``depth_per_frame`` figure, with the AbsRel / edge panels of ``per_frame`` when given
    (see :func:`_depth_vs_gt_section`)."""
    gt, ids, kinds = r.seq.gt_poses, r.ids, r.kinds
    T_tc = gt if gt is not None else r.poses.T_wc
    temporal: dict[str, list[float]] = {_LABELS[k]: [] for k in kinds}
    pair_frames = [j for a, j in zip(ids, ids[1:])
                   if j == a + 1 and np.all(np.isfinite(T_tc[a])) and np.all(np.isfinite(T_tc[j]))]
    sums = {k: [0.0, 0] for k in kinds}
    for j in pair_frames:
        prev_maps = {k: np.load(depth_path(r.run, k, j - 1)) for k in kinds}
        cur_maps = {k: np.load(depth_path(r.run, k, j)) for k in kinds}
        common = np.logical_and.reduce([np.isfinite(m) & (m > 0) for m in prev_maps.values()])
        for k in kinds:
            m, n = temporal_inconsistency(prev_maps[k], cur_maps[k], T_tc[j - 1], T_tc[j], r.seq.rig.K_left, common)
            temporal[_LABELS[k]].append(m)
            if n:
                sums[k][0] += m * n
                sums[k][1] += n
    if not pair_frames:
        return
    r.metrics["temporal_inconsistency"] = {
        "poses": "gt" if gt is not None else r.poses.backend,
        **{k: (s / n if n else float("nan")) for k, (s, n) in sums.items()}}
    panels = [(f"temporal inconsistency\n(frame j-1 -> j, {'GT' if gt is not None else r.poses.backend} poses)",
               temporal)]
    if per_frame is not None:
        idx = [ids.index(j) for j in pair_frames]
        panels = [("AbsRel vs GT", {lab: [v[x] for x in idx] for lab, v in per_frame["abs_rel"].items()})] + panels
        panels.append(("edge completeness (px, lower is better)",
                       {lab: [v[x] for x in idx] for lab, v in per_frame["edges"].items()}))
    r.figures["depth_per_frame"] = per_frame_figure(pair_frames, panels)


def _self_consistency_section(r: _Report) -> None:
    """What a clip without GT says about its depth, per kind (lower is better for both): the
    photometric L1 of the right view warped into the left by the depth (images in [0, 1], over
    the fused frames, pixels weighted; :class:`ecsv_recon.metrics.depth.PhotometricErrorSums`, as
    ``eval-depth`` computes it) and the temporal inconsistency of :func:`_temporal_section`.
    Adds ``metrics["photometric_l1"]`` and the table."""
    from ..io.images import to_rgb
    from ..metrics.depth import PhotometricErrorSums

    sums = {k: PhotometricErrorSums() for k in r.kinds}
    for i in r.ids:
        f = r.seq.frame(i)
        left, right = to_rgb(f.left), to_rgb(f.right)
        for k in r.kinds:
            sums[k].add(left, right, np.load(depth_path(r.run, k, i)), r.seq.rig)
    photo = {k: s.result()[0] for k, s in sums.items()}
    r.metrics["photometric_l1"] = photo
    temporal = r.metrics.get("temporal_inconsistency", {})
    rows = [["depth", "photometric L1 (left vs warped right)",
             f"temporal inconsistency ({temporal.get('poses', 'no')} poses)"]]
    rows += [[_LABELS[k], _fmt(photo[k]), _fmt(temporal.get(k, float("nan")))] for k in r.kinds]
    if len(r.kinds) == 2:
        ratio = lambda d: d["ttt"] / d["initial"] if d.get("initial") else float("nan")  # noqa: E731
        rows.append(["after / before TTT", _fmt(ratio(photo)), _fmt(ratio(temporal)) if temporal else "nan"])
    r.tables["Depth self-consistency (no ground truth needed; lower is better)"] = rows


def _mesh_section(r: _Report):
    """Reads ``mesh.ply``; the ``mesh_thumbnail`` figure and the 3D viewer payload (mesh, a
    sample of ``cloud.ply``, the fused cameras; world frame) with ``metrics["viewer"]``.

    Returns:
        ``(open3d TriangleMesh, viewer payload dict)``.
    """
    import open3d as o3d

    from ..export.viewer import VIEWER_MAX_POINTS, choose_view, scene_payload
    from ..fusion.consistency import read_cloud_ply

    ids, T_wc = r.ids, r.poses.T_wc
    mesh = o3d.io.read_triangle_mesh(str(r.run.path("mesh.ply")))
    cloud_xyz, cloud_rgb = read_cloud_ply(r.run.path("cloud.ply"), max_points=VIEWER_MAX_POINTS)
    verts = np.asarray(mesh.vertices)
    scene_pts = verts[:: max(1, len(verts) // 50_000)] if len(verts) else cloud_xyz
    view = choose_view(T_wc[ids], scene_pts)
    r.figures["mesh_thumbnail"] = _img_png(render_mesh_thumbnail(mesh, view=view, path=T_wc[ids, :3, 3]))
    viewer = scene_payload(mesh, cloud_xyz, cloud_rgb, T_wc[ids], view, cloud_total=r.csum.get("cloud_points"))
    r.metrics["viewer"] = {"triangles": viewer["mesh"]["triangles"], "points": viewer["cloud"]["points"],
                           "view": view.to_dict()}
    return mesh, viewer


def _export_grid_summary(run: RunDir) -> dict | None:
    """``{"size": [W, H], "grid": "rectified" | "raw"}`` of the exported depth, or None."""
    cam = exported_camera(run)
    return None if cam is None else {"size": [cam["width"], cam["height"]], "grid": cam.get("grid", "rectified")}


def observed_gt_surface(run: RunDir, ids: list[int], depth_max: float, voxel: float) -> tuple[np.ndarray, float]:
    """The GT surface the fused frames ``ids`` saw: world points ``(M, 3)`` (GT frame, one per
    ``voxel`` cell) of their GT depth within ``depth_max``, and the median of that depth (m).

    The GT depth is read at the source resolution with the source's (rectified) left camera
    (one sample per processing pixel, at least every 2nd source pixel): the processing size's
    nearest-resized GT, taken every 2nd pixel, missed far cells and put points off the surface
    beside every edge.
    """
    from ..fusion.evaluate import observed_gt_points

    src = source_sequence(run)  # the same frames, rectified left camera and GT poses
    ids = [i for i in ids if np.all(np.isfinite(src.gt_poses[i]))]  # GT that starts late (EuRoC) has NaN poses
    in_range: list[np.ndarray] = []

    def gt_depths():
        """Each GT depth map, read once; keeps a sample of the in-range values."""
        for i in ids:
            d = src.gt_depth(i)
            vals = d[(d > 0) & (d <= depth_max)]  # at most ~4096 per frame: memory flat in the length
            in_range.append(vals[:: max(1, vals.size // 4096)])
            yield d

    # a sample per processing pixel, at least every 2nd source pixel: a 1080p plate is not read
    # at 2 M points per frame (np.unique over them costs ~1 s a frame)
    stride = max(2, round(src.rig.width / ingest_info(run).size[0]))
    pts = observed_gt_points(gt_depths(), src.gt_poses[ids], src.rig.K_left, depth_max, voxel, stride)
    d_in = np.concatenate(in_range) if in_range else np.zeros(0)
    return pts, float(np.median(d_in)) if d_in.size else 0.0


def _mesh_vs_gt_section(r: _Report, mesh) -> None:
    """Mesh vs GT mesh at 1 and 2 voxels (precision / recall / F-score / Chamfer table and
    ``metrics["mesh"]``), against :func:`observed_gt_surface`; estimated poses are first
    aligned to GT (camera frames, see ``fusion.evaluate.pose_alignment_se3``)."""
    import open3d as o3d

    from ..fusion.evaluate import pose_alignment_se3, score_mesh

    gt_pts, median_depth = observed_gt_surface(r.run, r.ids, r.depth_max, r.voxel)
    gt_mesh = o3d.io.read_triangle_mesh(r.info.gt_mesh)
    m_al = o3d.geometry.TriangleMesh(mesh)
    if r.poses.backend != "gt":
        # positions alone barely fix the roll about a straight drive: align camera frames,
        # with arms of the median GT depth (see fusion.evaluate.pose_alignment_se3)
        m_al.transform(pose_alignment_se3(r.poses.T_wc, r.seq.gt_poses, median_depth, r.poses.use))
    voxel = r.voxel
    rows = [["threshold", "precision", "recall", "F-score", "Chamfer (m)"]]
    r.metrics["mesh"] = {}
    for mult in (1, 2):
        s = score_mesh(m_al, gt_mesh, gt_pts, mult * voxel, n_samples=50_000)
        r.metrics["mesh"][f"tau_{mult}_voxel"] = s.to_dict()
        rows.append([f"{mult} voxel ({mult * voxel:.3f} m)", _fmt(s.precision), _fmt(s.recall), _fmt(s.fscore),
                     _fmt(s.chamfer)])
    r.tables["Mesh vs ground-truth mesh"] = rows


def _summary_rows(r: _Report) -> list[tuple[str, str]]:
    """The report's ``(label, text)`` summary: source, frames, poses, depth, consistency, mesh, fusion."""
    seq, info, poses, csum, fsum, voxel = r.seq, r.info, r.poses, r.csum, r.fsum, r.voxel
    mvc = fsum.get("mesh_vs_cloud", {})
    summary = [
        ("source", info.source), ("frames", f"{len(seq)} ({info.size[0]}x{info.size[1]}, source "
                                            f"{info.source_size[0]}x{info.source_size[1]})"),
        ("poses", f"{poses.backend}: {int(poses.valid.sum())} of {len(seq)} posed, {int(poses.use.sum())} fused"),
        ("depth", f"{r.cfg.depth.backend}" + (" + TTT" if r.kind == "ttt" else "")),
        ("consistent pixels", f"{csum['kept_share'] * 100:.1f} % of valid depth ({csum['cloud_points']} cloud points)"),
        ("mesh", f"{fsum['vertices']} vertices, {fsum['triangles']} triangles"),
        ("fusion", f"voxel {voxel:.3f} m, truncation {fsum['params']['truncation']:.3f} m, "
                   f"depth {fsum['params']['depth_min']:.2f}-{r.depth_max:.1f} m, {fsum['integrate_fps']:.0f} frames/s"),
    ]
    grid = r.metrics["run"]["export_grid"]  # build_report reads it before the summary rows
    if grid:
        summary.insert(4, ("exported depth", f"{grid['size'][0]}x{grid['size'][1]}, "
                                             + ("the raw plate (its lens distortion, export/depth/camera.json)"
                                                if grid["grid"] == "raw" else "rectified")))
    ttt = r.run.read_record("ttt").summary if r.kind == "ttt" else {}
    if ttt.get("windows"):
        bc = ttt.get("border_consistency", {}).get("ttt", {})
        summary.insert(4, ("TTT windows", f"{len(ttt['windows'])} windows of {r.cfg.ttt.window} frames; temporal "
                                          f"inconsistency at their borders / inside {bc.get('ratio', float('nan')):.2f}"))
    if "median_m" in mvc:
        summary.append(("mesh vs cloud", f"median {mvc['median_m']:.3f} m, {mvc['within_2_voxels'] * 100:.1f} % of "
                                         "vertices within 2 voxels of a consistent point"))
    return summary
