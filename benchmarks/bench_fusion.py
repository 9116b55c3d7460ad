"""Fusion benchmark: integration throughput at 384x112 on the CPU, and mesh accuracy on a
synthetic street with a GT mesh for GT poses vs ORB-SLAM3 poses (and GT vs SGBM depth).

    .venv/bin/python benchmarks/bench_fusion.py [--frames 40] [--no-slam] [--slam-runs 3]
        [--slam-width 1248 --slam-height 384] [--keep DIR] [--icp-rpe]
    .venv/bin/python benchmarks/bench_fusion.py --icp-kitti ../shared/data/kitti_odom_06_f000-050

As in the pipeline (``poses.source_resolution``), ORB-SLAM3 runs on the camera's native
frames and depth is fused at the working size: the street is rendered twice with the same
seed, at ``--slam-width x --slam-height`` (default 1248x384, about KITTI's 1241x376 and
field of view) for SLAM and at ``--width x --height`` (384x112) with the native rig
``StereoRig.scaled`` to that size for depth, fusion and scoring (the same scene, poses and
GT mesh). ORB-SLAM3 is also run on the 384x112 frames for comparison (``--slam-width 0``
runs it only there).

Throughput: frames are held in memory and only ``TSDFFusion.integrate`` is timed (the
pipeline adds PNG/npy reading). The baseline in the same process is Open3D's usual
16^3-voxel blocks; ours uses 8^3 blocks (``fusion.block_resolution``). Timings on a
shared machine are noisy: compare the ratio; "frames per CPU-second" (process time, all
threads) does not depend on what else the machine runs.

Accuracy: F-score at ``tau = 1`` and ``2`` voxels and Chamfer distance (metres), see
:mod:`ecsv_recon.fusion.evaluate`. ORB-SLAM3 poses are expressed in the first camera's
frame; the mesh is moved into the GT frame with the SE3 (Umeyama) alignment of the
trajectory before scoring. That alignment uses the camera orientations too
(:func:`ecsv_recon.fusion.evaluate.pose_alignment_se3`, arm = the median GT depth): the
centres alone leave the roll about the nearly straight drive free (it tilted the meshes by
up to 1 deg for native-resolution SLAM and 7-14 deg for 384x112 SLAM). The rows marked
"centres" score the same meshes with the positions-only (ATE) alignment, as before.

``--icp-rpe`` / ``--icp-kitti``: is a depth-based pose refinement worth it? The 1-frame
relative pose error of ORB-SLAM3 against that of point-to-plane ICP between consecutive
depth maps started from ORB-SLAM3's motion (GT and SGBM depth on the street; SGBM depth
on a real clip with GT poses).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _throughput(frames, K, params, repeats: int = 2) -> tuple[float, float]:
    """Best (wall-clock frames/s, frames per CPU-second of this process) over ``repeats``."""
    from ecsv_recon.fusion.tsdf import TSDFFusion

    best_wall = best_cpu = 0.0
    for _ in range(repeats):
        fusion = TSDFFusion(params)
        fusion.integrate(*frames[0][:2], K, frames[0][2])  # warm-up (allocation, first blocks)
        t0, c0 = time.perf_counter(), time.process_time()
        for d, c, T in frames[1:]:
            fusion.integrate(d, c, K, T)
        best_wall = max(best_wall, (len(frames) - 1) / (time.perf_counter() - t0))
        best_cpu = max(best_cpu, (len(frames) - 1) / max(time.process_time() - c0, 1e-9))
    return best_wall, best_cpu


def _icp_rpe(depths, K, T_slam, T_gt, depth_max: float) -> dict[str, tuple[float, float]]:
    """1-frame relative pose error (RMSE cm, mean deg) of ORB-SLAM3's consecutive motions and
    of point-to-plane ICP between consecutive depth maps started from them (Open3D tensor
    ICP: 5 cm voxel downsampling, normals within 0.3 m, 0.3 m correspondences, Tukey kernel
    0.1 m, 30 iterations): is a depth-based pose refinement worth it?"""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from ecsv_recon.geometry import backproject

    reg = o3d.t.pipelines.registration

    def cloud(d):
        ok = np.isfinite(d) & (d > 0.5) & (d < depth_max)
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(backproject(np.where(ok, d, 0), K)[ok].astype(np.float32)))
        pc = pc.voxel_down_sample(0.05)
        pc.estimate_normals(max_nn=20, radius=0.3)
        return pc

    def err(A, B):
        E = np.linalg.inv(A) @ B
        return np.linalg.norm(E[:3, 3]), np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec()))

    clouds = [cloud(d) for d in depths]
    est = reg.TransformationEstimationPointToPlane(
        reg.robust_kernel.RobustKernel(reg.robust_kernel.RobustKernelMethod.TukeyLoss, 0.1))
    e_slam, e_icp = [], []
    for i in range(len(depths) - 1):
        g = np.linalg.inv(T_gt[i]) @ T_gt[i + 1]
        s = np.linalg.inv(T_slam[i]) @ T_slam[i + 1]
        r = reg.icp(clouds[i + 1], clouds[i], 0.3, o3d.core.Tensor(s), est, reg.ICPConvergenceCriteria(1e-6, 1e-6, 30))
        e_slam.append(err(g, s))
        e_icp.append(err(g, r.transformation.numpy()))
    out = {}
    for name, e in (("ORB-SLAM3", np.array(e_slam)), ("ICP", np.array(e_icp))):
        out[name] = (100 * float(np.sqrt(np.mean(e[:, 0] ** 2))), float(e[:, 1].mean()))
    return out


def _icp_real(path: Path, width: int, height: int) -> None:
    """ORB-SLAM3 on the clip's native frames, SGBM depth at ``width x height``; ATE and the
    1-frame RPE of ORB-SLAM3 vs depth ICP (see :func:`_icp_rpe`)."""
    import cv2

    from ecsv_recon.depth import build_backbone, predict_disparity
    from ecsv_recon.fusion.tsdf import default_fusion_params
    from ecsv_recon.geometry import disparity_to_depth
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.pipeline.report_builder import pose_alignment
    from ecsv_recon.poses import estimate_poses

    seq = open_sequence(path)
    rig = seq.rig.scaled(width, height)
    pr = estimate_poses(seq, "orbslam3")
    rep, _ = pose_alignment(pr.T_wc, pr.valid, seq.gt_poses, seq.timestamps)
    print(f"{path.name}: ORB-SLAM3 on {seq.rig.width}x{seq.rig.height}: {int(pr.valid.sum())}/{len(seq)} posed, "
          f"ATE RMSE {rep.ape_trans_m.rmse:.3f} m")
    if not pr.valid.all():
        print("  not every frame posed: no ICP comparison")
        return
    model = build_backbone("sgbm", max_disparity=64)

    def small(img):
        return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)

    depths = [disparity_to_depth(predict_disparity(model, small(f.left), small(f.right)), rig.focal, rig.baseline)
              for f in (seq.frame(i) for i in range(len(seq)))]
    depth_max = default_fusion_params(rig.focal, rig.baseline).depth_max
    rpe = _icp_rpe(depths, rig.K_left, pr.T_wc, seq.gt_poses, depth_max)
    print(f"  1-frame RPE with SGBM depth at {width}x{height}: " + ", ".join(
        f"{k} {v[0]:.2f} cm / {v[1]:.3f} deg" for k, v in rpe.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--width", type=int, default=384)
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--no-slam", action="store_true", help="skip the ORB-SLAM3 comparison")
    ap.add_argument("--slam-width", type=int, default=1248, help="native size ORB-SLAM3 sees (0: working size only)")
    ap.add_argument("--slam-height", type=int, default=384)
    ap.add_argument("--slam-runs", type=int, default=1, help="ORB-SLAM3 runs per size (it is not deterministic)")
    ap.add_argument("--icp-rpe", action="store_true",
                    help="also compare ORB-SLAM3's frame-to-frame motions with depth ICP (GT and SGBM depth)")
    ap.add_argument("--keep", type=Path, default=None, help="render into this folder (reused if present)")
    ap.add_argument("--icp-kitti", type=Path, default=None,
                    help="only the ICP check on a real clip with GT poses (SGBM depth at --width x --height), then exit")
    args = ap.parse_args()
    if args.icp_kitti is not None:
        _icp_real(args.icp_kitti, args.width, args.height)
        return

    import dataclasses

    import open3d as o3d

    from ecsv_recon.fusion.evaluate import observed_gt_points, pose_alignment_se3, score_mesh
    from ecsv_recon.fusion.tsdf import default_fusion_params, fuse_frames
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.synth import get_preset, preset_rig, render_sequence

    tmp = tempfile.TemporaryDirectory()
    base_dir = args.keep or Path(tmp.name)
    native = (args.slam_width, args.slam_height) if args.slam_width > 0 else (args.width, args.height)
    root = base_dir / f"street_{args.width}x{args.height}_from_{native[0]}x{native[1]}"
    native_root = base_dir / f"street_{native[0]}x{native[1]}"

    def render(out: Path, size: tuple[int, int], rig=None) -> None:
        if (out / "rig.yaml").is_file():
            return
        t0 = time.perf_counter()
        render_sequence(out, get_preset("street", frames=args.frames, width=size[0], height=size[1],
                                        supersample=1), seed=3, rig=rig)
        print(f"rendered {args.frames} frames {size[0]}x{size[1]} in {time.perf_counter() - t0:.1f} s")

    native_rig = preset_rig(get_preset("street", width=native[0], height=native[1]))
    render(root, (args.width, args.height), native_rig.scaled(args.width, args.height))
    seq = open_sequence(root)
    K = seq.rig.K_left
    n = len(seq)
    frames = [(seq.gt_depth(i), seq.frame(i).left, seq.gt_poses[i]) for i in range(n)]
    gt_mesh = o3d.io.read_triangle_mesh(str(root / "gt_mesh.ply"))

    # ---- throughput
    params = default_fusion_params(seq.rig.focal, seq.rig.baseline)
    print(f"\nrig: f = {seq.rig.focal:.1f} px, B = {seq.rig.baseline:.2f} m -> default depth_max "
          f"{params.depth_max:.1f} m, voxel {params.voxel_size:.3f} m, truncation {params.truncation:.3f} m")
    base = _throughput(frames, K, dataclasses.replace(params, block_resolution=16, block_count=1000))
    ours = _throughput(frames, K, params)
    print(f"integration throughput at {args.width}x{args.height} (CPU, GT depth, {n - 1} frames timed; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores):")
    print(f"  {'':26} {'wall frames/s':>14} {'frames/CPU-s':>13}")
    print(f"  Open3D usual 16^3 blocks : {base[0]:14.1f} {base[1]:13.1f}")
    print(f"  ours 8^3 blocks          : {ours[0]:14.1f} {ours[1]:13.1f}   ({ours[0] / base[0]:.2f}x the baseline "
          "wall-clock; target >= 60 frames/s)")

    # ---- accuracy
    gt_points: dict[float, np.ndarray] = {}

    def score(mesh, voxel, align=np.eye(4)):
        m = o3d.geometry.TriangleMesh(mesh)
        m.transform(align)
        if voxel not in gt_points:
            gt_points[voxel] = observed_gt_points((f[0] for f in frames), seq.gt_poses, K, params.depth_max, voxel)
        pts = gt_points[voxel]
        return [score_mesh(m, gt_mesh, pts, k * voxel, n_samples=60_000) for k in (1, 2)]

    rows = []
    for voxel in (0.05, 0.1):
        p = dataclasses.replace(params, voxel_size=voxel)
        res = fuse_frames(iter(frames), K, p)
        rows.append(("GT depth", "GT poses", voxel, score(res.mesh, voxel)))

    from ecsv_recon.depth import build_backbone, predict_disparity
    from ecsv_recon.fusion.consistency import check_frame
    from ecsv_recon.geometry import disparity_to_depth

    sgbm_depth: list[np.ndarray] = []

    def masked_fusion_rows(label: str, model) -> None:
        sd = [disparity_to_depth(predict_disparity(model, seq.frame(i).left, seq.frame(i).right), seq.rig.focal,
                                 seq.rig.baseline) for i in range(n)]
        masked = []
        kept = valid = 0
        for i in range(n):
            nb = [(sd[j], seq.gt_poses[j]) for j in range(max(0, i - 2), min(n, i + 3)) if j != i]
            m, _, _ = check_frame(sd[i], seq.gt_poses[i], nb, K, 0.03, 2, params.depth_max)
            kept += int(m.sum())
            valid += int(((sd[i] > 0) & (sd[i] <= params.depth_max)).sum())
            masked.append(np.where(m, sd[i], 0).astype(np.float32))
        if label == "SGBM":
            sgbm_depth[:] = sd
        print(f"{label}: consistency keeps {kept / max(valid, 1) * 100:.1f} % of in-range pixels")
        for voxel in (0.05, 0.1):
            p = dataclasses.replace(params, voxel_size=voxel)
            res = fuse_frames(((masked[i], frames[i][1], frames[i][2]) for i in range(n)), K, p)
            rows.append((f"{label}+consistency", "GT poses", voxel, score(res.mesh, voxel)))

    masked_fusion_rows("SGBM", build_backbone("sgbm", max_disparity=64))
    from ecsv_recon.depth import SHIPPED_COMPACT, load_backbone

    if SHIPPED_COMPACT.is_file():
        masked_fusion_rows("compact", load_backbone("compact"))

    if not args.no_slam:
        from ecsv_recon.pipeline.report_builder import pose_alignment
        from ecsv_recon.poses import estimate_poses

        depths_in_range = np.concatenate([f[0][(f[0] > 0) & (f[0] <= params.depth_max)] for f in frames])
        arm = float(np.median(depths_in_range))
        slam_inputs = [(f"{args.width}x{args.height}", seq)]
        if native != (args.width, args.height):
            render(native_root, native)
            nseq = open_sequence(native_root)
            if not np.allclose(nseq.gt_poses, seq.gt_poses):
                raise RuntimeError("native and working renders disagree on the camera path")
            slam_inputs.insert(0, (f"{native[0]}x{native[1]}", nseq))
        print(f"\nORB-SLAM3 (mesh alignment from the trajectory's centres and orientations, arm {arm:.1f} m):")
        for size_label, sseq in slam_inputs:
            for run in range(args.slam_runs):
                try:
                    t0 = time.perf_counter()
                    pr = estimate_poses(sseq, "orbslam3")
                except Exception as exc:  # noqa: BLE001 - report and go on
                    print(f"  {size_label}: ORB-SLAM3 failed: {type(exc).__name__}: {exc}")
                    continue
                slam_s = time.perf_counter() - t0
                use = np.asarray(pr.valid, bool)
                rep, align_c = pose_alignment(pr.T_wc, use, seq.gt_poses, seq.timestamps)
                align = pose_alignment_se3(pr.T_wc, seq.gt_poses, arm, use)
                rot = [np.degrees(np.arccos(np.clip((np.trace((align[:3, :3] @ pr.T_wc[i, :3, :3]).T
                                                              @ seq.gt_poses[i, :3, :3]) - 1) / 2, -1, 1)))
                       for i in np.flatnonzero(use)]
                print(f"  SLAM at {size_label} run {run + 1}: {use.sum()}/{n} frames posed in {slam_s:.1f} s, "
                      f"ATE RMSE {rep.ape_trans_m.rmse:.3f} m (centres-only Umeyama; its rotation error "
                      f"{rep.ape_rot_deg.rmse:.2f} deg), rotation error after the pose alignment "
                      f"{float(np.sqrt(np.mean(np.square(rot)))):.2f} deg")
                if args.icp_rpe and run == 0 and size_label == slam_inputs[0][0] and use.all():
                    for dname, ds in (("GT", [f[0] for f in frames]), ("SGBM", sgbm_depth)):
                        rpe = _icp_rpe(ds, K, pr.T_wc, seq.gt_poses, params.depth_max)
                        print(f"    1-frame RPE with {dname} depth: " + ", ".join(
                            f"{k} {v[0]:.2f} cm / {v[1]:.3f} deg" for k, v in rpe.items()))
                for voxel in (0.05, 0.1):
                    p = dataclasses.replace(params, voxel_size=voxel)
                    res = fuse_frames(((frames[i][0], frames[i][1], pr.T_wc[i]) for i in range(n) if use[i]), K, p)
                    label = f"SLAM {size_label}"
                    rows.append(("GT depth", label, voxel, score(res.mesh, voxel, align)))
                    rows.append(("GT depth", label + " centres", voxel, score(res.mesh, voxel, align_c)))

    print("\nmesh accuracy vs the GT mesh (synthetic street, seed 3):")
    print(f"  {'depth':<21} {'poses':<22} {'voxel':>6} {'P@1v':>6} {'R@1v':>6} {'F@1v':>6} "
          f"{'P@2v':>6} {'R@2v':>6} {'F@2v':>6} {'Chamfer m':>10}")
    for depth, poses, voxel, (s1, s2) in rows:
        print(f"  {depth:<21} {poses:<22} {voxel:6.2f} {s1.precision:6.3f} {s1.recall:6.3f} {s1.fscore:6.3f} "
              f"{s2.precision:6.3f} {s2.recall:6.3f} {s2.fscore:6.3f} {s2.chamfer:10.4f}")
    tmp.cleanup()


if __name__ == "__main__":
    main()
