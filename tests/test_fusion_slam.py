"""Mesh scoring with estimated poses: the trajectory alignment that takes an estimate's
frame into the GT frame (:func:`pose_alignment_se3`, :func:`umeyama_se3`)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ecsv_recon.fusion.evaluate import pose_alignment_se3, umeyama_se3
from ecsv_recon.geometry import make_pose


def _drive(n: int = 40, lateral: float = 0.25, step: float = 0.6) -> np.ndarray:
    """(n, 4, 4) T_wc along +z with a small lateral sway and yaw, like the synthetic street."""
    out = []
    for i in range(n):
        yaw = 0.03 * np.sin(0.15 * i)
        R = Rotation.from_euler("y", yaw).as_matrix()
        out.append(make_pose(R, [lateral * np.sin(0.1 * i), 0.02 * np.sin(0.7 * i), step * i]))
    return np.stack(out)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


def test_umeyama_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3)) * [5, 2, 10]
    S = make_pose(Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix(), [1.0, -2.0, 3.0])
    dst = src @ S[:3, :3].T + S[:3, 3]
    np.testing.assert_allclose(umeyama_se3(src, dst), S, atol=1e-9)
    with pytest.raises(ValueError, match="collinear"):
        line = np.outer(np.arange(10.0), [0, 0, 1])
        umeyama_se3(line, line)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama_se3(src[:2], dst[:2])


def test_pose_alignment_is_exact_for_a_rigidly_moved_trajectory():
    gt = _drive()
    S = make_pose(Rotation.from_rotvec([0.05, 0.8, -0.1]).as_matrix(), [3.0, 0.5, -7.0])
    est = np.linalg.inv(S) @ gt  # the estimate's frame differs from the GT frame by S
    for arm in (0.0, 10.0):
        np.testing.assert_allclose(pose_alignment_se3(est, gt, arm), S, atol=1e-8)
    # NaN rows (frames without a pose) and rows marked invalid are ignored
    est_nan = est.copy()
    est_nan[3] = np.nan
    est_nan[5, :3, 3] += 50.0
    valid = np.ones(len(gt), bool)
    valid[5] = False
    np.testing.assert_allclose(pose_alignment_se3(est_nan, gt, 10.0, valid), S, atol=1e-8)


def test_orientation_fixes_the_roll_about_a_straight_drive():
    """Centimetre position noise on a nearly straight drive leaves the roll about the drive
    axis badly determined by the centres alone (degrees); with the orientations (arm = 10 m)
    the alignment is as good as the estimate's own rotation error (0.1 deg here)."""
    rng = np.random.default_rng(1)
    gt = _drive()
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=0.01, size=(len(gt), 3))
    for i in range(len(gt)):
        est[i, :3, :3] = Rotation.from_rotvec(rng.normal(scale=np.radians(0.1), size=3)).as_matrix() @ gt[i, :3, :3]
    centres = pose_alignment_se3(est, gt, 0.0)
    frames = pose_alignment_se3(est, gt, 10.0)
    assert _angle_deg(centres[:3, :3]) > 0.5  # the positions-only fit tilts the whole map
    assert _angle_deg(frames[:3, :3]) < 0.1
    assert np.linalg.norm(frames[:3, 3]) < 0.03
    # a surface point 10 m to the side of the last camera lands within 2 cm with the pose fit
    p = gt[-1, :3, :3] @ [10.0, 0, 10.0] + gt[-1, :3, 3]
    assert np.linalg.norm(frames[:3, :3] @ p + frames[:3, 3] - p) < 0.02


def test_pose_alignment_rejects_bad_input():
    gt = _drive(5)
    with pytest.raises(ValueError, match="arm"):
        pose_alignment_se3(gt, gt, -1.0)
    with pytest.raises(ValueError, match="must both be"):
        pose_alignment_se3(gt[:4], gt, 1.0)


@pytest.mark.slow
def test_native_resolution_slam_meets_the_fscore_target(tmp_path):
    """Issue 5's target on a synthetic street: ORB-SLAM3 on 832x256 frames (as the pipeline
    runs it on the source frames), GT depth fused at 384x112 with the scaled rig: F-score at
    2 voxels >= 0.9 against the GT mesh after the pose alignment. ~60 s."""
    import dataclasses

    import open3d as o3d

    from ecsv_recon.fusion.evaluate import observed_gt_points, score_mesh
    from ecsv_recon.fusion.tsdf import default_fusion_params, fuse_frames
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.poses import estimate_poses
    from ecsv_recon.synth import get_preset, preset_rig, render_sequence

    native = get_preset("street", frames=30, width=832, height=256, supersample=1)
    work = dataclasses.replace(native, width=384, height=112)
    nseq = open_sequence(render_sequence(tmp_path / "native", native, seed=3))
    wseq = open_sequence(render_sequence(tmp_path / "work", work, seed=3, rig=preset_rig(native).scaled(384, 112)))
    np.testing.assert_allclose(nseq.gt_poses, wseq.gt_poses)
    res = estimate_poses(nseq, "orbslam3")
    assert res.valid.all()
    K = wseq.rig.K_left
    params = default_fusion_params(wseq.rig.focal, wseq.rig.baseline, voxel_size=0.1)
    depths = [wseq.gt_depth(i) for i in range(len(wseq))]
    arm = float(np.median(np.concatenate([d[(d > 0) & (d <= params.depth_max)] for d in depths])))
    S = pose_alignment_se3(res.T_wc, wseq.gt_poses, arm)
    assert np.linalg.norm((S @ res.T_wc)[:, :3, 3] - wseq.gt_poses[:, :3, 3], axis=1).max() < 0.1
    mesh = fuse_frames(((d, None, T) for d, T in zip(depths, res.T_wc)), K, params).mesh
    mesh.transform(S)
    gt_mesh = o3d.io.read_triangle_mesh(str(wseq.root / "gt_mesh.ply"))
    pts = observed_gt_points(depths, wseq.gt_poses, K, params.depth_max, params.voxel_size)
    s2 = score_mesh(mesh, gt_mesh, pts, 2 * params.voxel_size, n_samples=30_000)
    assert s2.fscore >= 0.9, s2
