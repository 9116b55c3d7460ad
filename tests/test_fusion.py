"""TSDF fusion: conventions (extrinsic direction, metres), accuracy on a synthetic scene with
a GT mesh (F-score, Chamfer), defaults from the rig, SGBM depth figures."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from ecsv_recon.errors import ConfigError
from ecsv_recon.fusion.evaluate import observed_gt_points, score_mesh
from ecsv_recon.fusion.tsdf import (
    FusionParams,
    TSDFFusion,
    default_fusion_params,
    fuse_frames,
    remove_small_components,
    stereo_depth_max,
)
from ecsv_recon.geometry import invert_pose, make_pose
from ecsv_recon.io.readers import open_sequence


@pytest.fixture(scope="module")
def street(short_street):
    seq = open_sequence(short_street)
    gt_mesh = o3d.io.read_triangle_mesh(str(seq.root / "gt_mesh.ply"))
    return seq, gt_mesh


def _rot(ax, ay, az):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [ax, ay, az]).as_matrix()


def test_plane_lands_where_the_pose_says():
    """A fronto-parallel plane at z = 4 m seen from a rotated, shifted camera: the mesh must
    lie on that plane in the world (catches inverted extrinsics and millimetre scaling)."""
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    T_wc = make_pose(_rot(0.1, -0.3, 0.05), [2.0, -1.0, 5.0])
    depth = np.full((120, 160), 4.0, np.float32)
    fusion = TSDFFusion(FusionParams(voxel_size=0.05, trunc_voxels=4, depth_min=0.1, depth_max=10.0))
    for _ in range(2):
        fusion.integrate(depth, None, K, T_wc)
    mesh = fusion.extract_mesh()
    v = np.asarray(mesh.vertices)
    assert len(v) > 1000
    v_cam = v @ invert_pose(T_wc)[:3, :3].T + invert_pose(T_wc)[:3, 3]
    assert np.abs(v_cam[:, 2] - 4.0).max() < 0.03
    u = 100.0 * v_cam[:, 0] / v_cam[:, 2] + 79.5
    assert u.min() > -2 and u.max() < 162


def test_a_slanted_plane_lands_on_itself_not_half_a_pixel_off():
    """Depth rendered at integer pixel centres (our convention) of a plane slanted along x:
    the fused surface must lie on the plane. Open3D truncates the projected pixel, so
    without the +0.5 on cx, cy the surface moved by 0.5 px sideways (+40 mm at 20 m here)."""
    W, H, f, z0, slope = 384, 112, 221.5, 20.0, 0.8
    K = np.array([[f, 0, 191.5], [0, f, 55.5], [0, 0, 1.0]])
    u = np.arange(W, dtype=np.float64)[None].repeat(H, 0)
    depth = (z0 / (1 - slope * (u - K[0, 2]) / f)).astype(np.float32)  # the plane z = z0 + slope * x
    fusion = TSDFFusion(FusionParams(voxel_size=0.05, trunc_voxels=4, depth_min=0.1, depth_max=60.0,
                                     block_count=40000))
    fusion.integrate(depth, None, K, np.eye(4))
    pts = fusion.extract_points()
    normal = np.array([slope, 0.0, -1.0]) / np.hypot(slope, 1.0)
    signed = pts @ normal + z0 / np.hypot(slope, 1.0)  # distance to the plane, metres
    assert len(pts) > 10000
    half_pixel = 0.5 * z0 / f * slope / np.hypot(slope, 1.0)  # 28 mm: the bias of a 0.5 px shift
    assert abs(float(np.mean(signed))) < 0.2 * half_pixel


def test_depth_max_clips_and_nonfinite_depth_is_ignored():
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    depth = np.full((120, 160), 4.0, np.float32)
    depth[:, :80] = 8.0
    depth[:10] = np.nan
    fusion = TSDFFusion(FusionParams(0.05, 4, 0.1, 6.0))
    fusion.integrate(depth, None, K, np.eye(4))
    v = np.asarray(fusion.extract_mesh().vertices)
    assert len(v) and v[:, 2].max() < 4.2


def test_default_parameters_follow_the_stated_rule():
    # KITTI at 384 px: f = 707.09 * 384 / 1226, B = 0.5372 m
    f, B = 707.0912 * 384 / 1226, 0.5372
    assert stereo_depth_max(f, B) == pytest.approx(f * B * 0.05 / 0.25)
    p = default_fusion_params(f, B)
    assert p.depth_max == pytest.approx(23.8, abs=0.1)
    assert p.voxel_size == pytest.approx(p.depth_max / 256)
    assert p.truncation == pytest.approx(4 * p.voxel_size)
    assert default_fusion_params(f, B, depth_percentile_98=10.0).depth_max == 10.0  # capped by the scene
    assert default_fusion_params(f, B, voxel_size=0.2).voxel_size == 0.2
    assert default_fusion_params(100, 0.01).voxel_size == 0.01  # floor of 1 cm
    with pytest.raises(ConfigError):
        default_fusion_params(f, B, depth_max=0.05)


def test_scene_share_floor_adds_range_not_coarseness():
    from ecsv_recon.fusion.tsdf import scene_depth

    depths = [np.full((8, 8), 2.0), np.full((8, 8), 6.0), np.zeros((8, 8))]  # half near, half far, one empty
    depths[1][0, 0] = np.nan
    assert scene_depth(depths, 0.75, stride=1) == pytest.approx(6.0)
    assert scene_depth(depths, 0.0) is None and scene_depth([np.zeros((4, 4))], 0.75) is None
    f, B = 170.0, 0.09  # a hand-held rig at 239 px: the rule stops at 0.2 f B = 3.06 m
    rule = default_fusion_params(f, B)
    floored = default_fusion_params(f, B, scene_depth_m=6.0)
    assert rule.depth_max == pytest.approx(3.06) and floored.depth_max == pytest.approx(6.0)
    assert floored.voxel_size == rule.voxel_size  # the voxel still follows the rule's range
    assert default_fusion_params(f, B, scene_depth_m=1.0).depth_max == pytest.approx(3.06)  # a floor, never a cap
    assert default_fusion_params(f, B, scene_depth_m=20.0).depth_max == pytest.approx(6.12)  # at most 2x the rule
    assert default_fusion_params(f, B, depth_percentile_98=5.0, scene_depth_m=6.0).depth_max == 5.0


def test_cuda_device_without_gpu_is_a_clear_error():
    if o3d.core.cuda.is_available():
        pytest.skip("a CUDA device exists")
    with pytest.raises(ConfigError, match="CUDA"):
        TSDFFusion(FusionParams(0.05, 4, 0.1, 5.0, device="cuda"))
    with pytest.raises(ConfigError, match="cpu or cuda"):
        TSDFFusion(FusionParams(0.05, 4, 0.1, 5.0, device="tpu"))


def test_canonical_order_makes_a_reordered_mesh_identical():
    """Open3D hands out a mesh's vertices in a run-dependent order; the canonical order makes
    two runs' files the same bytes and keeps every triangle's winding."""
    from ecsv_recon.fusion.tsdf import canonical_order

    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=8)
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.random.default_rng(0).random((len(mesh.vertices), 3)))
    perm = np.random.default_rng(1).permutation(len(mesh.vertices))
    inv = np.argsort(perm)
    shuffled = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices)[perm]),
                                         o3d.utility.Vector3iVector(inv[np.asarray(mesh.triangles)][::-1].copy()))
    shuffled.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[perm])
    a, b = canonical_order(mesh), canonical_order(shuffled)
    for attr in ("vertices", "triangles", "vertex_colors"):
        assert np.array_equal(np.asarray(getattr(a, attr)), np.asarray(getattr(b, attr))), attr
    a.compute_triangle_normals()
    mesh.compute_triangle_normals()
    assert np.allclose(np.sort(np.asarray(a.triangle_normals), axis=0), np.sort(np.asarray(mesh.triangle_normals), axis=0))


def test_small_pieces_are_removed():
    big = o3d.geometry.TriangleMesh.create_box(1, 1, 1).subdivide_midpoint(3)
    small = o3d.geometry.TriangleMesh.create_tetrahedron(0.1).translate((5, 0, 0))
    mesh = remove_small_components(big + small, 0.01, 10)
    assert len(mesh.triangles) == len(big.triangles)


@pytest.mark.parametrize("voxel", [0.05, 0.1])
def test_gt_depth_and_poses_give_fscore_above_0_9(street, voxel):
    seq, gt_mesh = street
    K = seq.rig.K_left
    params = default_fusion_params(seq.rig.focal, seq.rig.baseline, voxel_size=voxel, depth_max=12.0)
    res = fuse_frames(((seq.gt_depth(i), seq.frame(i).left, seq.gt_poses[i]) for i in range(len(seq))), K, params)
    gt_pts = observed_gt_points((seq.gt_depth(i) for i in range(len(seq))), seq.gt_poses, K, 12.0, voxel)
    s = score_mesh(res.mesh, gt_mesh, gt_pts, 2 * voxel, n_samples=30_000)
    assert s.fscore >= 0.9
    assert s.chamfer < 1.5 * voxel
    assert res.mesh.has_vertex_colors()
    c = np.asarray(res.mesh.vertex_colors)
    assert 0.05 < c.mean() < 0.95 and c.std() > 0.02  # colours come from the images


def test_sgbm_depth_reports_numbers(street):
    from ecsv_recon.depth import build_backbone, predict_disparity
    from ecsv_recon.fusion.consistency import check_frame
    from ecsv_recon.geometry import disparity_to_depth

    seq, gt_mesh = street
    K, voxel = seq.rig.K_left, 0.1
    model = build_backbone("sgbm", max_disparity=64)
    depths = [disparity_to_depth(predict_disparity(model, seq.frame(i).left, seq.frame(i).right),
                                 seq.rig.focal, seq.rig.baseline) for i in range(len(seq))]
    masked = []
    for i, d in enumerate(depths):
        nb = [(depths[j], seq.gt_poses[j]) for j in range(max(0, i - 2), min(len(seq), i + 3)) if j != i]
        m, _, _ = check_frame(d, seq.gt_poses[i], nb, K, 0.03, 2, 12.0)
        masked.append(np.where(m, d, 0).astype(np.float32))
    params = default_fusion_params(seq.rig.focal, seq.rig.baseline, voxel_size=voxel, depth_max=12.0)
    res = fuse_frames(((masked[i], seq.frame(i).left, seq.gt_poses[i]) for i in range(len(seq))), K, params)
    gt_pts = observed_gt_points((seq.gt_depth(i) for i in range(len(seq))), seq.gt_poses, K, 12.0, voxel)
    s = score_mesh(res.mesh, gt_mesh, gt_pts, 2 * voxel, n_samples=30_000)
    assert np.isfinite(s.chamfer) and s.precision > 0.5  # SGBM + consistency: accurate where it keeps


def test_a_frame_with_almost_no_depth_in_range_integrates_nothing_without_error():
    """Open3D raises "No block is touched" for such a frame; fusion skips it instead."""
    K = np.array([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]])
    d = np.zeros((60, 80), np.float32)
    d[30, 40] = 1.0  # one pixel
    far = np.full((60, 80), 50.0, np.float32)  # all beyond depth_max
    params = default_fusion_params(60.0, 0.1, voxel_size=0.05, depth_max=3.0)
    res = fuse_frames([(d, None, np.eye(4)), (far, None, np.eye(4))], K, params)
    assert res.frames == 2 and len(res.mesh.triangles) == 0


def test_observed_gt_points_streams_to_the_batch_answer():
    """One point per voxel cell, the first in frame order: the same points, in the same order,
    as de-duplicating all frames' points at once (what it did before it streamed)."""
    from ecsv_recon.geometry import backproject

    rng = np.random.default_rng(0)
    K = np.array([[100.0, 0, 40], [0, 100, 30], [0, 0, 1]])
    depths = [rng.uniform(0.5, 6, (60, 80)) for _ in range(8)]
    depths[3][:] = np.nan  # a frame without GT
    poses = np.repeat(np.eye(4)[None], 8, 0)
    for i in range(8):
        c, s = np.cos(0.1 * i), np.sin(0.1 * i)
        poses[i, :2, :2] = [[c, -s], [s, c]]
        poses[i, :3, 3] = [0.1 * i, -0.05 * i, 0.02 * i]
    pts = []
    for d, T in zip(depths, poses):
        ok = np.isfinite(d) & (d > 0) & (d <= 5.0)
        ok[1::2, :] = False
        ok[:, 1::2] = False
        pts.append(backproject(np.where(ok, d, 0), K)[ok] @ T[:3, :3].T + T[:3, 3])
    allp = np.concatenate(pts)
    _, first = np.unique(np.floor(allp / 0.05).astype(np.int64), axis=0, return_index=True)
    np.testing.assert_array_equal(observed_gt_points(depths, poses, K, 5.0, 0.05), allp[np.sort(first)])


def test_integrate_refuses_inputs_of_the_wrong_kind():
    """Audit of session 20 (the Python API): depth in integer millimetres was taken as metres and
    a colour image of another size was accepted; a 3x4 pose failed deep in numpy."""
    from ecsv_recon.fusion.tsdf import TSDFFusion, default_fusion_params

    fusion = TSDFFusion(default_fusion_params(30.0, 0.1, depth_percentile_98=3.0, voxel_size=0.05))
    K, T = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]), np.eye(4)
    depth = np.full((24, 32), 2.0, np.float32)
    with pytest.raises(TypeError, match="float metres"):
        fusion.integrate((depth * 1000).astype(np.uint16), None, K, T)
    with pytest.raises(ValueError, match="colour must be uint8 of the depth's size"):
        fusion.integrate(depth, np.zeros((10, 32, 3), np.uint8), K, T)
    with pytest.raises(ValueError, match=r"T_wc \(4, 4\)"):
        fusion.integrate(depth, None, K, T[:3])
    fusion.integrate(depth, np.zeros((24, 32, 3), np.uint8), K, T)
    assert fusion.frames == 1
