"""The report's parts on their own: the viewpoint chosen from the camera path, the scene
packed for the browser, the metre ticks of the inverse-depth colour bar, the per-pixel
edge map behind the boundary figure."""

from __future__ import annotations

import base64

import numpy as np
import pytest

from ecsv_recon.export.report import _metre_ticks, render_mesh_thumbnail, robust_depth_range
from ecsv_recon.export.viewer import View, choose_view, decimate_mesh, scene_payload


def _drive(n: int = 10, step: float = 1.0) -> np.ndarray:
    """Cameras driving along +z, KITTI-style (y down), 1.6 m above a ground plane at y = 1.6."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n) * step
    return T


def _ground_and_wall():
    import open3d as o3d

    ground = o3d.geometry.TriangleMesh.create_box(20.0, 0.1, 40.0)
    ground.translate([-10.0, 1.6, -2.0])
    wall = o3d.geometry.TriangleMesh.create_box(0.2, 8.0, 40.0)
    wall.translate([6.0, -6.4, -2.0])
    m = ground + wall
    m = m.subdivide_midpoint(3)
    m.paint_uniform_color([0.6, 0.5, 0.4])
    return m


def test_view_looks_down_the_drive_from_behind_and_above():
    T = _drive()
    mesh = _ground_and_wall()
    v = choose_view(T, np.asarray(mesh.vertices))
    up = np.array([0.0, -1.0, 0.0])
    assert np.allclose(v.up, up, atol=1e-9)
    look = (v.target - v.eye) / np.linalg.norm(v.target - v.eye)
    assert look[2] > 0.7  # along the direction of travel
    assert (v.eye - T[0, :3, 3]) @ up > 1.0  # above the first camera
    assert look @ up < -0.05  # looking down at the scene
    # the scene fills the picture: its 2nd-98th percentile footprint reaches past 60 % of the half image
    uv, z = v.project(np.asarray(mesh.vertices), 640, 400)
    assert (z > 0).all()
    half = np.array([320.0, 200.0])
    ext = np.abs(np.percentile(uv, [2, 98], axis=0) - (half - 0.5)).max(axis=0) / half
    assert 0.6 < ext.max() <= 0.95


def test_view_projection_matches_the_basis():
    v = View(np.zeros(3), np.array([0.0, 0.0, 10.0]), np.array([0.0, -1.0, 0.0]), 60.0)
    assert np.allclose(v.basis(), np.eye(3))  # x right, y down, z forward: the camera frame itself
    uv, z = v.project(np.array([[1.0, 2.0, 10.0]]), 640, 400)
    f = 200 / np.tan(np.radians(30))
    assert np.allclose(uv[0], [f * 0.1 + 319.5, f * 0.2 + 199.5]) and z[0] == 10.0


def test_thumbnail_shows_the_scene_and_the_path():
    T = _drive()
    mesh = _ground_and_wall()
    v = choose_view(T, np.asarray(mesh.vertices))
    img = render_mesh_thumbnail(mesh, view=v, path=T[:, :3, 3])
    assert img.shape == (400, 640, 3)
    scene = (img != 255).any(axis=2)
    assert scene.mean() > 0.2
    r, g, b = (img[..., k].astype(int) for k in range(3))
    assert ((r > 200) & (g > 80) & (g < 140) & (b < 60)).sum() > 30  # the orange path


def test_scene_payload_round_trips_and_respects_the_caps():
    T = _drive()
    mesh = _ground_and_wall()
    n_tri = len(mesh.triangles)
    rng = np.random.default_rng(0)
    cloud = rng.uniform([-10, -6, 0], [10, 1.6, 38], (5000, 3))
    cols = rng.integers(0, 255, (5000, 3), dtype=np.uint8)
    v = choose_view(T, np.asarray(mesh.vertices))
    p = scene_payload(mesh, cloud, cols, T, v, max_triangles=n_tri // 4, max_points=1000, cloud_total=9999)
    assert 0 < p["mesh"]["triangles"] <= n_tri // 4 and p["mesh"]["triangles_full"] == n_tri
    assert p["cloud"]["points"] == 1000 and p["cloud"]["points_full"] == 9999
    lo, hi = np.array(p["lo"]), np.array(p["hi"])
    q = np.frombuffer(base64.b64decode(p["cloud"]["positions"]), "<u2").reshape(-1, 3)
    pts = lo + q / 65535 * (hi - lo)
    # each decoded point is a cloud point, to within the quantisation step
    from scipy.spatial import cKDTree

    d, _ = cKDTree(cloud).query(pts)
    assert d.max() <= np.linalg.norm(hi - lo) / 65535
    idx = np.frombuffer(base64.b64decode(p["mesh"]["indices"]), "<u4")
    assert idx.size == 3 * p["mesh"]["triangles"] and idx.max() == p["mesh"]["vertices"] - 1
    cams = np.array(p["cameras"]).reshape(-1, 3, 4)
    assert np.allclose(cams, T[:, :3, :], atol=1e-5)
    assert 0 < p["camera_size"] < 1.0


def test_scene_payload_of_an_empty_mesh():
    import open3d as o3d

    T = _drive(3)
    empty = o3d.geometry.TriangleMesh()
    v = choose_view(T, np.zeros((0, 3)))
    p = scene_payload(empty, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), T, v)
    assert p["mesh"]["triangles"] == 0 and p["cloud"]["points"] == 0 and len(p["cameras"]) == 3
    assert render_mesh_thumbnail(empty, view=v).min() == 255


def test_decimate_keeps_small_meshes_and_caps_large_ones():
    mesh = _ground_and_wall()
    assert len(decimate_mesh(mesh, 10**7).triangles) == len(mesh.triangles)
    small = decimate_mesh(mesh, 500)
    assert 0 < len(small.triangles) <= 500 and small.has_vertex_colors()


def test_depth_range_is_robust_and_ticks_are_metres_inside_it():
    d = np.full((100, 100), 10.0)
    d[:50] = 80.0
    d[0, 0] = 5000.0  # one outlier does not stretch the range
    d[1, 1] = 0.0
    near, far = robust_depth_range([d])
    assert near == pytest.approx(10.0) and far == pytest.approx(80.0)
    ticks = _metre_ticks(near, far)
    assert ticks[0] == near and ticks[-1] == far and 20.0 in ticks and all(near <= t <= far for t in ticks)
    inv = 1 / np.array(ticks)
    assert (np.abs(np.diff(inv)) >= 0.1 * (1 / near - 1 / far) - 1e-12).all()  # labels do not collide


def test_edge_map_agrees_with_the_boundary_score():
    from ecsv_recon.metrics.depth import boundary_errors, boundary_match_map

    gt = np.full((40, 60), 10.0)
    gt[:, 30:] = 20.0  # one vertical depth edge
    pred = gt.copy()
    pred[:20, 30:] = 10.5  # the top half loses it
    gt_edges, found, pred_edges = boundary_match_map(pred, gt)
    top, bottom = gt_edges[:15].any(axis=0), gt_edges[25:].any(axis=0)  # away from where the edge ends
    assert top.any() and bottom.any()
    assert found[25:].sum() == gt_edges[25:].sum() and not found[:15].any()
    assert not pred_edges[:15].any()
    # the top half's GT edge pixels are up to 10 px (the truncation) from the nearest predicted edge
    e = boundary_errors(pred, gt)
    assert 3.0 < e["boundary_completeness_px"] < 7.0


def test_a_ttt_that_raised_the_temporal_inconsistency_is_flagged():
    from ecsv_recon.pipeline.report_builder import ttt_regression_note

    worse = {"temporal_inconsistency": {"poses": "orbslam3", "initial": 0.10, "ttt": 0.14}}
    note = ttt_regression_note(worse)
    assert note and "0.1 -> 0.14" in note and "orbslam3" in note and "--no-ttt" in note
    assert ttt_regression_note({"temporal_inconsistency": {"poses": "gt", "initial": 0.10, "ttt": 0.06}}) is None
    assert ttt_regression_note({"temporal_inconsistency": {"poses": "gt", "initial": 0.10, "ttt": 0.104}}) is None
    assert ttt_regression_note({"temporal_inconsistency": {"poses": "gt", "initial": 0.10}}) is None  # no TTT
    assert ttt_regression_note({}) is None


def test_report_gt_surface_is_read_at_the_source_resolution(tiny_seq, tmp_path):
    """A run processed at half size: the GT points the mesh is scored against lie on the GT
    mesh (they did not when the processing size's nearest-resized GT depth was back-projected)."""
    import open3d as o3d

    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline
    from ecsv_recon.pipeline.report_builder import observed_gt_surface
    from ecsv_recon.pipeline.rundir import RunDir

    out = tmp_path / "run"
    run_pipeline(tiny_seq, out, load_config(None, ["ingest.width=80", "poses.backend=gt"]), until="ingest")
    pts, median = observed_gt_surface(RunDir(out), [0, 1, 2, 3], 30.0, 0.05)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(tiny_seq / "gt_mesh.ply"))))
    dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert len(pts) > 1000 and 1.0 < median < 30.0
    assert np.percentile(dist, 99) < 2e-3


def test_a_warning_that_repeats_a_stage_note_is_listed_once():
    """Audit of session 19: the report listed the poses' motion message as a note and again as a warning."""
    from ecsv_recon.pipeline.report_builder import merge_stage_warnings

    notes = ["camera hardly moves", "metric scale from the stereo baseline"]
    out = merge_stage_warnings(notes, {"poses": ["camera hardly moves"], "fusion": ["empty mesh"]})
    assert out == ["warning (poses): camera hardly moves", "metric scale from the stereo baseline",
                   "warning (fusion): empty mesh"]
