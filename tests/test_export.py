"""Exports read back by other tools: meshes (Open3D, trimesh), the COLMAP text model
(pycolmap), nerfstudio transforms.json, pose files, the self-contained report."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from ecsv_recon.config import load_config
from ecsv_recon.pipeline import run_pipeline


@pytest.fixture(scope="module")
def run(tiny_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "run"
    cfg = load_config(None, ["poses.backend=gt", "ttt.enabled=false", "depth.backend=sgbm",
                             "export.mesh_formats=[ply, obj, glb]", "export.depth_previews=2",
                             "export.colmap_max_points=120"])
    run_pipeline(tiny_seq, out, cfg)
    from ecsv_recon.io.readers import open_sequence

    return out, open_sequence(tiny_seq)


@pytest.mark.parametrize("fmt", ["ply", "obj", "glb"])
def test_mesh_reads_back_in_open3d_and_trimesh(run, fmt):
    import open3d as o3d
    import trimesh

    out, _ = run
    ref = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(ref.triangles) > 100 and ref.has_vertex_colors()
    path = out / f"mesh.{fmt}"
    tm = trimesh.load(str(path), force="mesh", process=False)
    assert len(tm.faces) == len(ref.triangles)
    expected = np.asarray(ref.vertices) * ([1, -1, -1] if fmt == "glb" else 1)  # glTF: +Y up, -Z forward
    assert np.allclose(np.sort(tm.vertices, axis=0), np.sort(expected, axis=0), atol=1e-4)
    if fmt in ("ply", "obj"):  # the same vertices and colours (an OBJ at 6 digits had some merged)
        m = o3d.io.read_triangle_mesh(str(path))
        assert len(m.triangles) == len(ref.triangles) and len(m.vertices) == len(ref.vertices)

        def by_position(mesh):  # Open3D's OBJ reader reorders the vertices
            v, c = np.asarray(mesh.vertices), np.asarray(mesh.vertex_colors)
            order = np.lexsort(v.T[::-1])
            return v[order], c[order]

        (v1, c1), (v0, c0) = by_position(m), by_position(ref)
        assert np.allclose(v1, v0, atol=1e-6) and np.allclose(c1, c0, atol=0.5 / 255 + 1e-6)
    if fmt in ("ply", "glb"):
        from ecsv_recon.export.mesh import srgb_to_linear

        c = np.asarray(tm.visual.vertex_colors)[:, :3] / 255.0
        want = np.asarray(ref.vertex_colors) if fmt == "ply" else srgb_to_linear(np.asarray(ref.vertex_colors))
        assert np.allclose(np.sort(c.mean(0)), np.sort(want.mean(0)), atol=0.01)  # glTF's COLOR_0 is linear


def test_colmap_model_reads_back_with_camera_centres_equal_to_T_wc(run):
    import pycolmap

    out, seq = run
    rec = pycolmap.Reconstruction(str(out / "export" / "colmap"))
    assert rec.num_images() == len(seq) and rec.num_cameras() == 1 and rec.num_points3D() == 120  # colmap_max_points
    cam = next(iter(rec.cameras.values()))
    K = seq.rig.K_left
    assert cam.width == seq.rig.width and np.isclose(cam.focal_length_x, K[0, 0])
    assert np.isclose(cam.principal_point_x, K[0, 2] + 0.5)  # COLMAP: pixel centres at +0.5
    for img in rec.images.values():
        i = int(img.name.split(".")[0])
        assert np.allclose(img.projection_center(), seq.gt_poses[i][:3, 3], atol=1e-6)
        R_cw = img.cam_from_world().rotation.matrix()
        assert np.allclose(R_cw, seq.gt_poses[i][:3, :3].T, atol=1e-6)
    # a 3D point projects where our convention says (pixel centres at integers + 0.5 shift)
    p = next(iter(rec.points3D.values())).xyz
    img = rec.images[1]
    T_cw = np.linalg.inv(seq.gt_poses[int(img.name.split(".")[0])])
    q = T_cw[:3, :3] @ p + T_cw[:3, 3]
    uv_ours = (K @ q)[:2] / q[2]
    uv_colmap = cam.img_from_cam(q[None] if hasattr(cam, "img_from_cam") else q)
    assert np.allclose(np.asarray(uv_colmap).reshape(-1)[:2], uv_ours + 0.5, atol=1e-4)


def test_transforms_json_is_opengl_convention(run):
    from ecsv_recon.export.nerfstudio import read_transforms_json

    out, seq = run
    data, T = read_transforms_json(out / "transforms.json")
    assert data["w"] == seq.rig.width and len(data["frames"]) == len(seq)
    assert np.allclose(T, seq.gt_poses, atol=1e-9)
    M = np.asarray(data["frames"][0]["transform_matrix"])
    # OpenGL camera looks down -z: the camera's -z axis in the world is our optical axis
    assert np.allclose(-M[:3, 2], seq.gt_poses[0][:3, 2]) and np.allclose(-M[:3, 1], seq.gt_poses[0][:3, 1])
    for f in data["frames"]:
        assert (out / f["file_path"]).is_file()
    assert (out / data["ply_file_path"]).is_file()


def test_pose_files_read_back(run):
    from ecsv_recon.traj.io import read_trajectory

    out, seq = run
    tum = read_trajectory(out / "export" / "poses_tum.txt", "tum")
    assert np.allclose(tum.T_wc, seq.gt_poses, atol=1e-6)
    kitti = np.loadtxt(out / "export" / "poses_kitti.txt").reshape(-1, 3, 4)
    assert np.allclose(kitti, seq.gt_poses[:, :3, :], atol=1e-8)


def test_report_is_self_contained(run):
    out, _ = run
    html = (out / "report.html").read_text()
    srcs = re.findall(r"src='([^']*)'", html) + re.findall(r'src="([^"]*)"', html)
    assert len(srcs) >= 5 and all(s.startswith("data:image/png;base64,") for s in srcs)
    for needle in ("Stages", "Mesh vs ground-truth mesh", "Depth vs ground truth", "consistent pixels",
                   "Depth boundaries against GT", "3D view", "id='ecsv-viewer'", "var ECSV_THREE="):
        assert needle in html
    md = (out / "report.md").read_text()
    linked = re.findall(r"\]\((report_assets/[^)]+)\)", md)
    assert {"report_assets/depth_previews.png", "report_assets/mesh_thumbnail.png",
            "report_assets/depth_edges.png", "report_assets/depth_per_frame.png"} <= set(linked)
    for name in linked:
        assert (out / name).is_file()
    assert "ECSV_THREE" not in md  # the interactive view is HTML only; the Markdown has the thumbnail
    metrics = json.loads((out / "report.json").read_text())
    # SGBM depth on the tiny street: a mesh that is mostly right, depth close to GT
    assert metrics["mesh"]["tau_2_voxel"]["fscore"] > 0.4
    assert metrics["depth"]["initial"]["abs_rel"] < 0.1 and metrics["depth"]["initial"]["pixels"] > 10_000
    # the exported files scored on their own grid (here the processing size is the source's)
    exported = metrics["depth"]["export"]
    assert exported["size"] == [160, 120] and "| exported, 160x120 |" in md
    assert exported["gt_abs_rel"] == pytest.approx(metrics["depth"]["initial"]["abs_rel"], rel=0.02)
    assert exported["gt_boundary_completeness_px"] == pytest.approx(
        metrics["depth"]["initial"]["boundary_completeness_px"], rel=0.05)
    near, far = metrics["depth_preview_range_m"]
    assert 0 < near < far
    summary = metrics["run"]  # the summary table's numbers, readable without parsing the Markdown
    assert summary["frames"] == 4 and summary["size"] == summary["source_size"] == [160, 120]
    assert summary["posed"] == summary["fused"] == 4 and summary["poses_backend"] == "gt"
    assert set(summary["stage_seconds"]) >= {"ingest", "poses", "depth", "fusion"}
    # the GT-free table: the same photometric error eval-depth computes (all 4 frames are fused)
    from ecsv_recon.ttt.evaluate import evaluate_depth_run

    assert "Depth self-consistency" in md
    photo = evaluate_depth_run(out)["after"]["photometric_l1"]
    assert metrics["photometric_l1"]["initial"] == pytest.approx(photo, rel=1e-6)


def test_depth_files_read_back(run):
    from ecsv_recon.export.depth import read_depth_exr, read_depth_png

    out, _ = run
    d = np.load(out / "depth" / "initial" / "000002.npy")
    exr = read_depth_exr(out / "export" / "depth" / "000002.exr")
    assert np.allclose(exr["Z"], d, atol=1e-5)
    assert "confidence" in exr and 0 <= exr["confidence"].min() <= exr["confidence"].max() <= 1
    png = read_depth_png(out / "export" / "depth" / "000002.png")
    ok = d < 65
    assert np.allclose(png[ok], d[ok], atol=0.0011)


def test_camera_exports_are_on_the_plates_grid_with_its_images_and_depth(tmp_path):
    """A 640x480 plate processed at 239x179: transforms.json and the COLMAP model carry the
    plate's own intrinsics and name the rectified left frames and depth written on that grid."""
    import cv2
    import pycolmap

    from ecsv_recon.export.nerfstudio import read_transforms_json
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.synth import get_preset, render_sequence

    clip = render_sequence(tmp_path / "plate", get_preset("room", frames=3, width=640, height=480), seed=0)
    src = open_sequence(clip)
    run_pipeline(clip, tmp_path / "run", load_config(None, ["poses.backend=gt", "ttt.enabled=false",
                                                            "export.report=false"]))
    data, T = read_transforms_json(tmp_path / "run" / "transforms.json")
    K = src.rig.K_left
    assert (data["w"], data["h"]) == (640, 480) and np.isclose(data["fl_x"], K[0, 0]) and data["cx"] == K[0, 2] + 0.5
    assert np.allclose(T, src.gt_poses, atol=1e-9)
    for f in data["frames"]:
        img = cv2.imread(str(tmp_path / "run" / f["file_path"]), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(tmp_path / "run" / f["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        assert img.shape[:2] == depth.shape == (480, 640) and depth.dtype == np.uint16
    i = int(Path(data["frames"][1]["file_path"]).stem)
    written = cv2.imread(str(tmp_path / "run" / "export" / "images" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(written[..., ::-1] if written.ndim == 3 else written, src.frame(i).left)  # the plate itself
    rec = pycolmap.Reconstruction(str(tmp_path / "run" / "export" / "colmap"))
    cam = next(iter(rec.cameras.values()))
    assert (cam.width, cam.height) == (640, 480) and np.isclose(cam.focal_length_x, K[0, 0])
    assert {img.name for img in rec.images.values()} == {f"{k:06d}.png" for k in range(3)}
    assert not list((tmp_path / "run" / "export" / "depth").glob("stmap_*"))  # a pinhole plate has no lens maps
    # recorded at ingest, so later stages need not open (for a video: decode) the source to know
    assert json.loads((tmp_path / "run" / "input" / "source.json").read_text())["rectified_on_the_fly"] is False


def test_report_of_a_run_without_ttt_does_not_caption_a_ttt_comparison(run):
    out, _ = run  # ttt.enabled=false
    html = (out / "report.html").read_text()
    assert "Depth (without test-time training)" in html and "before / after TTT" not in html


def test_fusion_depth_limit_is_the_one_consistency_announces(run):
    """The fusion's cap is the 98th percentile of all the final depth: when more than 2 % of the
    depth lies beyond the consistency stage's limit, the fusion keeps that limit (it used to cut
    a further 2 % of the kept depth, below the limit the warning named)."""
    out, _ = run
    csum = json.loads((out / "consistency" / "summary.json").read_text())
    fsum = json.loads((out / "fusion" / "summary.json").read_text())
    rec = json.loads((out / "stages" / "consistency.json").read_text())
    p98 = rec["summary"]["depth_p98_m"]
    assert csum["beyond_max_share"] > 0.02 and p98 > csum["max_depth"]
    assert fsum["params"]["depth_max"] == pytest.approx(csum["max_depth"])


def test_fusion_takes_an_explicit_consistency_limit(tiny_seq, tmp_path):
    """``consistency.max_depth`` set, ``fusion.depth_max`` not: the fusion fuses up to the limit
    the consistency stage checked and announced (it derived its own, 11.4 m here, and silently
    dropped a third of the checked depth under a 60 m limit)."""
    out = tmp_path / "run"
    cfg = load_config(None, ["poses.backend=gt", "ttt.enabled=false", "depth.backend=sgbm", "consistency.max_depth=60",
                             "export.depth=false"])
    run_pipeline(tiny_seq, out, cfg, until="fusion")
    csum = json.loads((out / "consistency" / "summary.json").read_text())
    fsum = json.loads((out / "fusion" / "summary.json").read_text())
    assert csum["max_depth"] == 60.0 and fsum["params"]["depth_max"] == pytest.approx(60.0)


def test_a_raw_rig_is_exported_on_the_plates_own_distorted_grid(raw_clip, tmp_path):
    """A rig rectified on the fly: depth, images, poses, transforms.json and the COLMAP model
    describe the raw left camera (its K, lens distortion and orientation), so a compositor can
    lay the depth over the plate as shot. COLMAP's own lens model projects the exported depth's
    points back onto their pixels, and the depth agrees with the raw GT where the rectified
    crop saw the scene."""
    import cv2
    import pycolmap

    from ecsv_recon.export.depth import read_depth_exr
    from ecsv_recon.export.nerfstudio import read_transforms_json
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.io.rectify import undistort_to_normalised

    seq = open_sequence(raw_clip)
    raw = seq.rectification.raw
    out = tmp_path / "run"
    run_pipeline(raw_clip, out, load_config(None, ["poses.backend=gt", "ttt.enabled=false"]))
    cam = json.loads((out / "export" / "depth" / "camera.json").read_text())
    assert cam["grid"] == "raw" and (cam["width"], cam["height"]) == (320, 240)
    assert all((out / "export" / "depth" / f"stmap_{k}.exr").is_file() for k in ("undistort", "redistort"))
    assert json.loads((out / "input" / "source.json").read_text())["rectified_on_the_fly"] is True
    assert np.allclose(cam["K"], raw.K_left) and np.allclose(cam["dist"], raw.dist_left)
    raw_T = np.loadtxt(raw_clip / "poses.txt").reshape(-1, 3, 4)
    data, T = read_transforms_json(out / "transforms.json")
    assert np.allclose(T[:, :3], raw_T, atol=1e-9)  # the raw camera's poses, not the rectified one's
    assert [data[k] for k in ("k1", "k2", "p1", "p2", "k3")] == pytest.approx(list(raw.dist_left))
    tum = np.loadtxt(out / "export" / "poses_tum.txt")
    assert np.allclose(tum[:, 1:4], raw_T[:, :, 3], atol=1e-9)
    plate = cv2.imread(str(out / "export" / "images" / "000001.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    assert np.array_equal(plate, seq.frame_and_raw_left(1)[1])
    rec = pycolmap.Reconstruction(str(out / "export" / "colmap"))
    camera = rec.cameras[1]
    assert camera.model.name == "OPENCV"
    image = next(im for im in rec.images.values() if im.name == "000001.png")
    z = read_depth_exr(out / "export" / "depth" / "000001.exr")
    depth, conf = z["Z"], z["confidence"]
    v, u = np.mgrid[0:240, 0:320]
    pix = np.stack([u, v], -1).reshape(-1, 2).astype(float)
    xn = undistort_to_normalised(pix.reshape(-1, 1, 2), raw.K_left, raw.dist_left).reshape(-1, 2)
    pts_cam = np.concatenate([xn, np.ones((len(xn), 1))], 1) * depth.reshape(-1, 1)
    pts_w = pts_cam @ T[1][:3, :3].T + T[1][:3, 3]
    pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    back = np.asarray(camera.img_from_cam(pts_w @ pose.rotation.matrix().T + pose.translation))[:, :2] - 0.5
    assert np.abs(back - pix).max() < 1e-3
    gt = seq.gt_depth(1, rectified=False)
    outside = seq.rectification.raw_pixels_in_rectified[3]  # the corners the rectified crop lost
    assert 0.02 < outside.mean() < 0.2 and (conf[outside] == 0).all() and (depth[outside] > 0).all()
    seen = ~outside & (gt > 0)
    assert seen.mean() > 0.8 and (conf[seen] > 0).mean() > 0.5
    assert np.median(np.abs(depth[seen] - gt[seen]) / gt[seen]) < 0.05
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["export_grid"] == {"size": [320, 240], "grid": "raw"}
    assert "320x240, the raw plate" in (out / "report.md").read_text()
    scored = report["depth"]["export"]  # against the raw GT
    assert scored["size"] == [320, 240] and scored["frames_scored"] == 3 and scored["gt_abs_rel"] < 0.15


def test_lens_models_of_colmap_and_nerfstudio_carry_opencvs_coefficients(tmp_path):
    """OpenCV's k1, k2, p1, p2 -> COLMAP OPENCV; with k3..k6 -> FULL_OPENCV (same order);
    nerfstudio has no rational terms, COLMAP no thin-prism ones: those are refused, not dropped."""
    from ecsv_recon.export.colmap_text import colmap_camera
    from ecsv_recon.export.nerfstudio import write_transforms_json

    K = np.array([[500.0, 0, 319.5], [0, 498.0, 239.5], [0, 0, 1]])
    assert colmap_camera(K, np.zeros(0)) == ("PINHOLE", [500.0, 498.0, 320.0, 240.0])
    assert colmap_camera(K, np.array([-0.2, 0.05, 1e-3, -2e-3]))[0] == "OPENCV"
    model, params = colmap_camera(K, np.array([-0.2, 0.05, 1e-3, -2e-3, 0.01, 0.1, 0.0, 0.0]))
    assert model == "FULL_OPENCV" and params[4:] == pytest.approx([-0.2, 0.05, 1e-3, -2e-3, 0.01, 0.1, 0, 0])
    with pytest.raises(ValueError, match="thin-prism"):
        colmap_camera(K, np.r_[np.zeros(8), 1e-3, 0, 0, 0])
    path = write_transforms_json(tmp_path / "t.json", K, 640, 480, np.eye(4)[None], ["a.png"],
                                 dist=np.array([-0.2, 0.05, 1e-3, -2e-3, 0.01]))
    data = json.loads(path.read_text())
    assert [data[k] for k in ("k1", "k2", "p1", "p2", "k3", "k4")] == pytest.approx([-0.2, 0.05, 1e-3, -2e-3, 0.01, 0])
    with pytest.raises(ValueError, match="rational"):
        write_transforms_json(tmp_path / "u.json", K, 640, 480, np.eye(4)[None], ["a.png"],
                              dist=np.array([-0.2, 0.05, 0, 0, 0, 0.1, 0, 0]))


def test_lens_st_maps_undo_each_other_and_follow_opencvs_lens_model(tmp_path):
    """stmap_redistort on the plate's grid points at where OpenCV's projection without the lens
    lands (checked with cv2.projectPoints, not with our own inverse); stmap_undistort read at
    those positions gives back the plate's pixel; an identity lens gives Nuke's s, t of pixel
    centres ((x + 0.5) / W from the left, (y + 0.5) / H from the bottom)."""
    import cv2

    from ecsv_recon.export.stmap import read_stmap, write_lens_stmaps

    K = np.array([[300.0, 0, 199.5], [0, 300.0, 149.5], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 5e-4, -3e-4, 0.0])
    size = (400, 300)
    und, red = write_lens_stmaps(tmp_path, K, dist, size)
    rx, ry = read_stmap(red, size)
    ux, uy = read_stmap(und, size)
    pts = np.array([[0.3, -0.2, 1.0], [-0.4, 0.25, 1.0], [0.05, 0.1, 1.0]])
    raw = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    pinhole = pts[:, :2] @ np.diag([300.0, 300.0]) + [199.5, 149.5]
    for (xr, yr), (xp, yp) in zip(raw, pinhole):
        sample = lambda m: cv2.remap(m, np.float32([[xr]]), np.float32([[yr]]), cv2.INTER_LINEAR)[0, 0]  # noqa: E731
        assert sample(rx) == pytest.approx(xp, abs=2e-3) and sample(ry) == pytest.approx(yp, abs=2e-3)
    back_x = cv2.remap(ux, rx, ry, cv2.INTER_LINEAR)
    back_y = cv2.remap(uy, rx, ry, cv2.INTER_LINEAR)
    inside = (rx > 1) & (rx < 398) & (ry > 1) & (ry < 298)  # the barrel plate's corners leave the pinhole frame
    v, u = np.mgrid[0:300, 0:400]
    assert inside.mean() > 0.8
    assert np.abs(back_x - u)[inside].max() < 0.02 and np.abs(back_y - v)[inside].max() < 0.02
    import OpenEXR

    write_lens_stmaps(tmp_path / "id", K, np.zeros(0), size)
    with OpenEXR.File(str(tmp_path / "id" / "stmap_undistort.exr")) as f:
        st = f.channels()["RGB"].pixels  # the R, G, B channels Nuke reads
    assert st[0, 0, :2] == pytest.approx([0.5 / 400, 1 - 0.5 / 300]) and st[0, 0, 2] == 0
    assert st[-1, -1, :2] == pytest.approx([1 - 0.5 / 400, 0.5 / 300])


def test_a_raw_rigs_exported_poses_read_back_as_a_pose_file_round_trip(raw_clip, tmp_path):
    """export/poses_*.txt hold the plate's own (raw) left camera whatever grid the images are
    on; given back as --poses FILE they are read as that camera (turned into the rectified
    one), or every export of the second run is turned by R1 twice (0.6 degrees on this rig).
    Without the depth export, transforms.json names the rectified processing frames, so it
    holds the rectified camera's poses."""
    from ecsv_recon.export.nerfstudio import read_transforms_json
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.traj.io import read_trajectory

    cfg = ["ttt.enabled=false", "export.report=false", "export.colmap=false", "export.depth=false"]
    run_pipeline(raw_clip, tmp_path / "a", load_config(None, ["poses.backend=gt", *cfg]))
    tum = tmp_path / "a" / "export" / "poses_tum.txt"
    run_pipeline(raw_clip, tmp_path / "b", load_config(None, ["poses.backend=file", f"poses.file={tum}", *cfg]))
    raw_T = np.loadtxt(raw_clip / "poses.txt").reshape(-1, 3, 4)
    for run in ("a", "b"):
        assert np.allclose(read_trajectory(tmp_path / run / "export" / "poses_tum.txt").T_wc[:, :3], raw_T, atol=1e-6)
    _, T = read_transforms_json(tmp_path / "b" / "transforms.json")
    assert np.allclose(T, open_sequence(raw_clip).gt_poses, atol=1e-6)


def test_camera_json_relates_a_rectified_grid_to_the_plate_cameras_pose_files(raw_clip, tmp_path):
    """With depth on the rectified grid of a raw rig, export/poses_*.txt still describe the
    plate's (raw) camera; camera.json's T_plate_camera turns them into the grid's camera
    (audit of session 19: it said only T_rectified_camera = I, and points combined naively
    were 2 cm off on this rig)."""
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.traj.io import read_trajectory

    cfg = ["poses.backend=gt", "ttt.enabled=false", "export.report=false", "export.colmap=false"]
    for grid in ("rectified", "source"):
        out = tmp_path / grid
        run_pipeline(raw_clip, out, load_config(None, [*cfg, f"export.depth_resolution={grid}"]))
        cam = json.loads((out / "export" / "depth" / "camera.json").read_text())
        T_plate = read_trajectory(out / "export" / "poses_tum.txt").T_wc
        T_grid = T_plate @ np.asarray(cam["T_plate_camera"])
        if grid == "rectified":
            assert cam["grid"] == "rectified" and not np.allclose(cam["T_plate_camera"], np.eye(4))
            assert np.allclose(T_grid, open_sequence(raw_clip).gt_poses, atol=1e-6)  # the rectified camera's
        else:
            assert cam["grid"] == "raw" and np.allclose(cam["T_plate_camera"], np.eye(4))
