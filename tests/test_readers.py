"""Readers for the five layouts, built from real shared data and the synthetic renderer."""

from __future__ import annotations

import json
import re
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from ecsv_recon.errors import InputError
from ecsv_recon.geometry import invert_pose, make_pose
from ecsv_recon.io.checks import check_pair
from ecsv_recon.io.readers import detect_layout, open_sequence
from ecsv_recon.rig import StereoRig
from ecsv_recon.synth import get_preset, render_sequence
from ecsv_recon_cli.main import main


def test_plain_layout_shared_kitti_clip(kitti_clip, capsys):
    seq = open_sequence(kitti_clip)
    assert seq.layout == "plain" and len(seq) == 51
    assert seq.rig.baseline == pytest.approx(0.5372, abs=1e-4)
    assert (seq.rig.width, seq.rig.height) == (1226, 370)
    assert seq.gt_poses.shape == (51, 4, 4)
    np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-6)
    f = seq.frame(50)
    assert f.left.shape == (370, 1226) and f.left.dtype == np.uint8
    main(["info", str(kitti_clip), "--json"])
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 51 and round(info["baseline_m"], 3) == 0.537 and info["gt_poses"]


def _make_kitti_layout(src: Path, dst: Path, frames: int = 3) -> Path:
    for a, b in (("image_l", "image_0"), ("image_r", "image_1")):
        (dst / b).mkdir(parents=True)
        for i in range(frames):
            os.symlink((src / a / f"{i:06d}.png").resolve(), dst / b / f"{i:06d}.png")
    rows = (src / "calib.txt").read_text().split("\n")
    labelled = [f"P{k}: {r}" for k, r in enumerate(rows[:2])] + [f"P2: {rows[0]}", f"P3: {rows[1]}", "Tr: " + " ".join(["0"] * 12)]
    (dst / "calib.txt").write_text("\n".join(labelled) + "\n")
    (dst / "times.txt").write_text("".join(l + "\n" for l in (src / "times.txt").read_text().split()[:frames]))
    poses_dir = dst.parent.parent / "poses"
    poses_dir.mkdir(parents=True)
    (poses_dir / f"{dst.name}.txt").write_text("\n".join((src / "poses.txt").read_text().splitlines()[:frames]))
    return dst


def test_kitti_layout_labelled_calib_and_devkit_poses(kitti_clip, tmp_path):
    root = _make_kitti_layout(kitti_clip, tmp_path / "sequences" / "06")
    assert detect_layout(root) == "kitti"
    seq = open_sequence(root)
    assert len(seq) == 3 and seq.rig.baseline == pytest.approx(0.5372, abs=1e-4)
    assert seq.gt_poses is not None and seq.gt_poses.shape == (3, 4, 4)
    assert seq.timestamps[1] == pytest.approx(0.1044989)


def test_generic_layout_synthetic(tiny_seq):
    seq = open_sequence(tiny_seq)
    assert seq.layout == "generic" and len(seq) == 4
    assert seq.gt_depth(0).shape == (120, 160)
    assert seq.frame(3).left.shape == (120, 160, 3)


def test_unpadded_frame_numbers_are_read_in_numeric_order(tiny_seq, tmp_path):
    """``2.png`` before ``10.png``: sorted as text the frames (and GT rows) would be shuffled."""
    clip = tmp_path / "unpadded"
    for side in ("left", "right", "depth"):
        (clip / side).mkdir(parents=True)
    shutil.copy(tiny_seq / "rig.yaml", clip / "rig.yaml")
    for i in range(12):
        for side in ("left", "right"):
            cv2.imwrite(str(clip / side / f"{i}.png"), np.full((120, 160), 10 * i, np.uint8))
        np.save(clip / "depth" / f"{i}.npy", np.full((120, 160), i + 1.0, np.float32))
    seq = open_sequence(clip)
    assert [p.name for p in seq.source.left_paths[:3]] == ["0.png", "1.png", "2.png"]
    for i in range(12):
        assert seq.frame(i).left.mean() == 10 * i
        assert seq.gt_depth(i)[0, 0] == i + 1


def test_frame_order_compares_numbers_by_value():
    from ecsv_recon.io.layout_common import frame_order

    names = ["10.png", "2.png", "1403636579.2.png", "1403636579.15.png", "1403636579.1.png", "f_9.png", "f_10.png"]
    assert sorted(names, key=lambda n: frame_order(Path(n))) == [
        "2.png", "10.png", "1403636579.1.png", "1403636579.15.png", "1403636579.2.png", "f_9.png", "f_10.png"]


@pytest.mark.parametrize("extra", ["000003.jpg", "3.png"])
def test_one_frame_under_two_names_is_refused(tiny_seq, tmp_path, extra):
    """``000003.jpg`` (or ``3.png``) beside ``000003.png`` was read as a fifth frame (both with the
    same GT depth), and a times.txt of 4 rows was then blamed for the count."""
    clip = tmp_path / "dup"
    shutil.copytree(tiny_seq, clip)
    shutil.copy(clip / "left" / "000003.png", clip / "left" / extra)
    with pytest.raises(InputError, match=rf"000003.png and {re.escape(extra)} are the same frame|"
                                         rf"{re.escape(extra)} and 000003.png are the same frame") as exc:
        open_sequence(clip)
    assert exc.value.path == clip / "left"


def test_sixteen_bit_depth_is_found_over_every_frame(tiny_seq, tmp_path, monkeypatch):
    """A 12-bit clip whose first, middle and last frames are dim: the bit depth used to be found
    from those three (10 bits here), and the bright frames were clipped to white."""
    clip = tmp_path / "bits"
    shutil.copytree(tiny_seq, clip)
    seq = open_sequence(clip)
    frames = [seq.frame(i) for i in range(len(seq))]
    for i, f in enumerate(frames):  # frames 0, 2, 3 at a quarter of the range (< 1024), frame 1 full 12 bits
        gain = 4095 / 255 if i == 1 else 1023 / 255 / 4
        for side, img in (("left", f.left), ("right", f.right)):
            cv2.imwrite(str(clip / side / f"{i:06d}.png"),
                        cv2.cvtColor(np.round(img * gain).astype(np.uint16), cv2.COLOR_RGB2BGR))
    seq12 = open_sequence(clip)
    assert np.array_equal(seq12.frame(1).left, frames[1].left)
    assert seq12.source.bits == 12
    # found once, at ingest: a stage that opens the source again is given it, not searching again
    import ecsv_recon.sequence as sequence_module
    from ecsv_recon.config import IngestConfig
    from ecsv_recon.pipeline.artifacts import ingest_info, plate_sequence
    from ecsv_recon.pipeline.rundir import RunDir
    from ecsv_recon.pipeline.stages import ingest

    run = RunDir(tmp_path / "run")
    ingest(clip, run, IngestConfig(max_pixels=None))
    assert ingest_info(run).bits == 12

    def no_search(views):
        raise AssertionError("the bit depth was searched for again")

    monkeypatch.setattr(sequence_module, "sensor_bits", no_search)
    assert np.array_equal(plate_sequence(run).frame(1).left, frames[1].left)


def _unrectified_rig(width: int, height: int) -> StereoRig:
    fx = 180.0
    K0 = np.array([[fx, 0, width / 2 - 0.5], [0, fx, height / 2 - 0.5], [0, 0, 1]])
    K1 = np.array([[fx * 1.02, 0, width / 2 + 3], [0, fx * 1.02, height / 2 - 2], [0, 0, 1]])
    R = Rotation.from_euler("xyz", [1.5, -2.0, 1.0], degrees=True).as_matrix()
    T_rl = invert_pose(make_pose(R, [0.3, 0.01, -0.005]))  # right camera 0.3 m to the right
    return StereoRig(K0, K1, width, height, T_rl, rectified=False)


def _write_euroc(seq_dir: Path, dst: Path, rig: StereoRig) -> Path:
    src = open_sequence(seq_dir, layout="generic")
    for cam, side, T_bs in (("cam0", "left", np.eye(4)), ("cam1", "right", rig.T_lr)):
        data = dst / "mav0" / cam / "data"
        data.mkdir(parents=True)
        lines = ["#timestamp [ns],filename"]
        for i, p in enumerate(getattr(src.source, f"{side}_paths")):
            name = f"{int(1e9 + i * 5e7)}.png"
            cv2.imwrite(str(data / name), cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2GRAY))
            lines.append(f"{int(1e9 + i * 5e7)},{name}")
        (dst / "mav0" / cam / "data.csv").write_text("\n".join(lines) + "\n")
        K = rig.K_left if cam == "cam0" else rig.K_right
        sensor = {
            "sensor_type": "camera",
            "T_BS": {"cols": 4, "rows": 4, "data": T_bs.reshape(-1).tolist()},
            "rate_hz": 20,
            "resolution": [rig.width, rig.height],
            "camera_model": "pinhole",
            "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
            "distortion_model": "radial-tangential",
            "distortion_coefficients": [float(x) for x in ((rig.dist_left if cam == "cam0" else rig.dist_right)[:4]
                                                           if rig.dist_left.size else np.zeros(4))],
        }
        (dst / "mav0" / cam / "sensor.yaml").write_text("%YAML:1.0\n" + yaml.safe_dump(sensor))
    return dst


def test_euroc_layout_is_rectified_on_the_fly(tmp_path):
    rig = _unrectified_rig(240, 180)
    preset = get_preset("room", frames=2, width=240, height=180, supersample=1)
    rendered = render_sequence(tmp_path / "render", preset, seed=3, rig=rig)
    raw = open_sequence(rendered)  # generic with rectified: false is rectified too
    root = _write_euroc(rendered, tmp_path / "euroc", rig)
    seq = open_sequence(root)
    assert seq.layout == "euroc" and len(seq) == 2
    assert seq.rig.rectified and seq.rig.baseline == pytest.approx(rig.baseline, rel=1e-6)
    f = seq.frame(0)
    assert f.left.ndim == 2
    before = check_pair(*open_sequence(rendered).source.read(0))
    after = check_pair(f.left, f.right)
    assert before.median_dy > 2.0  # the raw pair is visibly not row-aligned
    assert after.median_dy < 0.6 and after.share_negative < 0.05
    assert raw.rig.rectified and check_pair(*(lambda fr: (fr.left, fr.right))(raw.frame(0))).median_dy < 0.6


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


@pytest.mark.parametrize("side_by_side", [False, True])
def test_video_layout(tiny_seq, tmp_path, side_by_side):
    root = tmp_path / "video"
    pairs = _video_clip(tiny_seq, root, len(open_sequence(tiny_seq)), side_by_side)
    seq = open_sequence(root)
    assert seq.layout == "video" and len(seq) == 4
    assert seq.timestamps[1] == pytest.approx(0.1)
    for i in (2, 0, 1):  # random access and sequential reads
        f = seq.frame(i)
        assert f.left.shape == (120, 160, 3)
        assert np.abs(f.left.astype(int) - pairs[i][0]).mean() < 8  # MJPG is lossy
        assert np.abs(f.right.astype(int) - pairs[i][1]).mean() < 8


def test_side_by_side_video_with_the_whole_frame_as_image_size(tiny_seq, tmp_path):
    """image_size of the whole 320x120 side-by-side frame: the error said the frames were 160x120
    without saying that image_size (and K) are per view."""
    src = open_sequence(tiny_seq)
    root = tmp_path / "video"
    root.mkdir()
    rig = yaml.safe_load((tiny_seq / "rig.yaml").read_text())
    rig["image_size"] = [320, 120]
    for side in ("left", "right"):  # K of the whole frame too, so only the size is wrong
        rig[side]["K"][0][2] = 159.5
    (root / "rig.yaml").write_text(yaml.safe_dump(rig))
    _write_video(root / "stereo.avi", [np.hstack(src.source.read(i)) for i in range(2)])
    with pytest.raises(InputError, match=r"image_size 320x120 is the whole side-by-side frame of stereo.avi; "
                                         r"image_size and K are those of one view \(160x120, the left half\)"):
        open_sequence(root)


def test_unrectified_generic_clip_gt_is_moved_into_the_rectified_camera(tmp_path, capsys):
    """Rectifying on the fly rotates the left camera too (R1): the GT poses and depth must be
    those of the rectified left camera, or every metric against them is off. Checked by ray
    casting the GT mesh from the rectified camera the sequence reports."""
    import open3d as o3d

    rig = _unrectified_rig(240, 180)
    rendered = render_sequence(tmp_path / "render", get_preset("room", frames=2, width=240, height=180,
                                                               supersample=1), seed=3, rig=rig)
    seq = open_sequence(rendered)
    raw_T = np.loadtxt(rendered / "poses.txt").reshape(-1, 3, 4)
    assert not np.allclose(seq.gt_poses[0][:3, :3], raw_T[0][:3, :3], atol=1e-3)  # R1 is not the identity
    assert np.allclose(seq.gt_poses[:, :3, 3], raw_T[:, :3, 3])  # same centres
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(rendered / "gt_mesh.ply"))))
    from ecsv_recon_cli.main import main

    main(["info", str(rendered)])
    assert "rectified  yes (on the fly from the raw pair" in capsys.readouterr().out
    K, T = seq.rig.K_left, seq.gt_poses[1]
    u, v = np.meshgrid(np.arange(240.0), np.arange(180.0))
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T[:3, 3], dirs.shape), dirs], -1).reshape(-1, 6).astype(np.float32)
    cast = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(180, 240)  # z-depth (dirs have z = 1)
    gt = seq.gt_depth(1)
    both = (gt > 0) & np.isfinite(cast)
    assert both.mean() > 0.8
    assert np.median(np.abs(gt[both] - cast[both]) / cast[both]) < 0.005


def test_kitti_colour_projections_are_a_row_aligned_rig():
    """KITTI odometry 06's colour pair (P2, P3 of its calib.txt): the right camera sits 3.3 mm
    (0.6 % of the baseline) off the x axis. It must count as row-aligned, or ORB-SLAM3 (the
    default poses) refuses the colour images and the stereo check of the left-right flow is off."""
    from ecsv_recon.io.layout_kitti import rig_from_projections

    p2 = np.array([707.0912, 0, 601.8873, 46.88783, 0, 707.0912, 183.1104, 0.1178601, 0, 0, 1, 0.006203223])
    p3 = np.array([707.0912, 0, 601.8873, -333.4597, 0, 707.0912, 183.1104, 1.930130, 0, 0, 1, 0.003318498])
    rig = rig_from_projections(p2, p3, (1226, 370), Path("calib.txt"))
    assert rig.row_aligned and rig.baseline == pytest.approx(0.5355, abs=1e-4)
    assert rig.rectification_residue[1] == pytest.approx(0.0033, abs=1e-4)


def test_kitti_colour_pair_gt_is_that_of_camera_2(kitti_clip, tmp_path):
    """KITTI's poses are camera 0's; the colour pair's left camera sits K^-1 P2[:, 3] from it."""
    root = _make_kitti_layout(kitti_clip, tmp_path / "sequences" / "06")
    grey = open_sequence(root)
    for a, b in (("image_0", "image_2"), ("image_1", "image_3")):
        (root / a).rename(root / b)
    rows = (root / "calib.txt").read_text().splitlines()
    p0 = np.array(rows[0].split()[1:], float).reshape(3, 4)
    p2 = p0.copy()
    p2[:, 3] = [46.89, 0.0, 0.0]  # camera 2 at -46.89 / fx = -6.6 cm along camera 0's x (as in KITTI)
    p3 = p2.copy()
    p3[0, 3] -= 379.81
    rows[2], rows[3] = "P2: " + " ".join(map(str, p2.ravel())), "P3: " + " ".join(map(str, p3.ravel()))
    (root / "calib.txt").write_text("\n".join(rows) + "\n")
    colour = open_sequence(root)
    centre_in_cam0 = np.array([-46.89 / p0[0, 0], 0.0, 0.0])
    expected = grey.gt_poses[:, :3, :3] @ centre_in_cam0 + grey.gt_poses[:, :3, 3]
    assert np.allclose(colour.gt_poses[:, :3, 3], expected, atol=1e-9)
    assert np.allclose(colour.gt_poses[:, :3, :3], grey.gt_poses[:, :3, :3])
    assert colour.rig.baseline == pytest.approx(379.81 / p0[0, 0], rel=1e-6)


def test_distorted_synthetic_lens_matches_opencvs_projection(raw_clip):
    """Each raw pixel's GT depth is that of the point OpenCV's lens model projects onto it:
    the renderer's rays are checked against cv2.projectPoints, not against our own inverse."""
    seq = open_sequence(raw_clip)
    rig = seq.rectification.raw
    depth = seq.gt_depth(1, rectified=False)
    T = np.loadtxt(raw_clip / "poses.txt").reshape(-1, 3, 4)[1]
    import open3d as o3d

    mesh = o3d.t.geometry.RaycastingScene()
    mesh.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(raw_clip / "gt_mesh.ply"))))
    v, u = np.mgrid[5:240:23, 7:320:29]
    from ecsv_recon.io.rectify import undistort_to_normalised

    xn = undistort_to_normalised(np.stack([u, v], -1).reshape(-1, 1, 2).astype(float), rig.K_left, rig.dist_left)
    rays_c = np.concatenate([xn.reshape(-1, 2), np.ones((xn.shape[0], 1))], 1)
    back = cv2.projectPoints(rays_c, np.zeros(3), np.zeros(3), rig.K_left, rig.dist_left)[0].reshape(-1, 2)
    assert np.abs(back - np.stack([u.ravel(), v.ravel()], -1)).max() < 1e-3
    dirs = rays_c @ T[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T[:3, 3], dirs.shape), dirs], -1).astype(np.float32)
    cast = mesh.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    assert np.allclose(depth[v.ravel(), u.ravel()], cast, rtol=1e-4)
    assert not np.allclose(seq.rig.K_left, rig.K_left)  # the rectified camera is another one


def test_rectified_depth_goes_back_to_the_raw_grid(raw_clip):
    """The rectified GT depth warped back by Rectification.to_raw_grid is the raw GT depth
    (a step stays a step: no ramp of mixed depths at edges), with z on the raw camera's axis;
    raw pixels outside the rectified crop get confidence 0. Read as raw without the warp, the
    rectified depth is wrong on ~9 % of the plate."""
    seq = open_sequence(raw_clip)
    rect = seq.rectification
    raw_gt, rect_gt = seq.gt_depth(1, rectified=False), seq.gt_depth(1)
    back, conf = rect.to_raw_grid(rect_gt, np.ones_like(rect_gt))
    unknown = rect.raw_pixels_in_rectified[3]
    assert 0.02 < unknown.mean() < 0.2  # the corners of a barrel-distorted plate, cropped by alpha=0
    assert (conf[unknown] == 0).all() and (conf[~unknown] > 0.99).all()
    ok = ~unknown & (raw_gt > 0) & (back > 0)
    rel = np.abs(back[ok] - raw_gt[ok]) / raw_gt[ok]
    assert np.median(rel) < 2e-3 and (rel > 0.05).mean() < 1e-3
    naive = np.abs(rect_gt[ok] - raw_gt[ok]) / raw_gt[ok]
    assert (naive > 0.05).mean() > 0.03
    scale = rect.raw_pixels_in_rectified[2]
    assert 1e-3 < np.abs(scale - 1).max() < 0.05  # the z axes differ by R1's small turn


def test_synth_raw_renders_a_distorted_unrectified_rig_that_is_read_rectified(tmp_path, capsys):
    out = tmp_path / "raw"
    main(["synth", str(out), "--preset", "tiny", "--frames", "2", "--raw"])
    data = yaml.safe_load((out / "rig.yaml").read_text())
    assert data["rectified"] is False and data["left"]["dist"][0] < 0
    seq = open_sequence(out)
    assert seq.rig.rectified and seq.rectification is not None
    main(["info", str(out)])
    printed = capsys.readouterr().out
    assert re.search(r"raw plate  \d+\.\d % of it \(the corners\) lies outside the rectified frames", printed)
    assert f"raw left   fx={data['left']['K'][0][0]:.4f}" in printed and f"dist={data['left']['dist'][0]:g}," in printed


def test_a_distorted_euroc_clip_is_exported_on_cam0s_own_grid(raw_clip, tmp_path):
    """EuRoC's cam0 with its radial-tangential lens: depth, images and camera.json on cam0's
    own 320x240 grid (grey, as recorded), its K and distortion; poses given as a TUM file of
    cam0 come back unchanged in export/poses_tum.txt."""
    from ecsv_recon.export.depth import read_depth_exr
    from ecsv_recon.export.poses import format_tum
    from ecsv_recon.synth import get_preset, raw_rig
    from ecsv_recon.traj.io import read_trajectory

    rig = raw_rig(get_preset("room", width=320, height=240))
    root = _write_euroc(raw_clip, tmp_path / "euroc", rig)
    seq = open_sequence(root)
    raw_T = np.loadtxt(raw_clip / "poses.txt").reshape(-1, 3, 4)
    T = np.tile(np.eye(4), (len(raw_T), 1, 1))
    T[:, :3] = raw_T
    (tmp_path / "cam0.tum").write_text(format_tum(T, seq.timestamps))
    run = tmp_path / "run"
    main(["depth", str(root), "-o", str(run), "--no-ttt", "--poses", str(tmp_path / "cam0.tum")])
    cam = json.loads((run / "export" / "depth" / "camera.json").read_text())
    assert cam["grid"] == "raw" and np.allclose(cam["K"], rig.K_left) and np.allclose(cam["dist"], rig.dist_left[:4])
    assert read_depth_exr(run / "export" / "depth" / "000001.exr")["Z"].shape == (240, 320)
    assert cv2.imread(str(run / "export" / "images" / "000001.png"), cv2.IMREAD_UNCHANGED).shape == (240, 320)
    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline

    run_pipeline(root, run, load_config(None, ["poses.backend=file", f"poses.file={tmp_path / 'cam0.tum'}",
                                                "ttt.enabled=false", "export.report=false"]))
    assert np.allclose(read_trajectory(run / "export" / "poses_tum.txt").T_wc[:, :3], raw_T, atol=1e-6)


def _video_clip(tiny_seq: Path, root: Path, frames: int, side_by_side: bool = True, fps_right: float = 10.0) -> list:
    """``root``: tiny_seq's rig.yaml and its first ``frames`` pairs as MJPG video(s); the pairs."""
    src = open_sequence(tiny_seq)
    pairs = [src.source.read(i) for i in range(frames)]
    root.mkdir()
    shutil.copy(tiny_seq / "rig.yaml", root / "rig.yaml")
    if side_by_side:
        _write_video(root / "stereo.avi", [np.hstack(p) for p in pairs])
    else:
        _write_video(root / "left.avi", [p[0] for p in pairs])
        _write_video(root / "right.avi", [p[1] for p in pairs], fps=fps_right)
    return pairs


def test_a_one_frame_video_reads_its_frame_again(tiny_seq, tmp_path):
    """Audit of session 19: a 1-frame video read twice (the stereo-order check, then the frame
    check) failed with "cannot decode frame 0": a seek after the end fails on such a file."""
    pairs = _video_clip(tiny_seq, tmp_path / "v", 1)
    seq = open_sequence(tmp_path / "v")
    assert len(seq) == 1
    for _ in range(3):
        assert np.abs(seq.frame(0).left.astype(int) - pairs[0][0]).mean() < 8


def test_video_inputs_that_do_not_fit_are_refused_or_named(tiny_seq, tmp_path, monkeypatch):
    """Audit of session 19: views at different frame rates, an odd side-by-side width and a
    folder with both videos and image folders ran without a word; a cut-off file kept its
    damaged last frame; an implausible header rate was believed."""
    from ecsv_recon.io import layout_video

    _video_clip(tiny_seq, tmp_path / "fps", 3, side_by_side=False, fps_right=30.0)
    with pytest.raises(InputError, match=r"30 fps but left.avi is 10 fps") as exc:
        open_sequence(tmp_path / "fps")
    assert "right.avi" in str(exc.value)

    both = tmp_path / "both"
    shutil.copytree(tiny_seq, both)
    _write_video(both / "stereo.avi", [np.hstack(open_sequence(tiny_seq).source.read(0))])
    with pytest.raises(InputError, match=r"both video \(stereo.avi\) and left/ right/ image folders"):
        open_sequence(both)
    assert open_sequence(both, layout="generic").layout == "generic"

    cut = tmp_path / "cut"
    src = open_sequence(tiny_seq)
    rng = np.random.default_rng(0)  # noise: frames of many bytes, so half the file is frames lost
    frames = [np.hstack(src.source.read(i % len(src))) for i in range(8)]
    frames = [np.clip(f.astype(int) + rng.integers(-40, 40, f.shape), 0, 255).astype(np.uint8) for f in frames]
    cut.mkdir()
    shutil.copy(tiny_seq / "rig.yaml", cut / "rig.yaml")
    _write_video(cut / "stereo.avi", frames)
    data = (cut / "stereo.avi").read_bytes()
    (cut / "stereo.avi").write_bytes(data[: len(data) // 2])
    decodable = layout_video.count_frames(cut / "stereo.avi")
    seq = open_sequence(cut)
    assert 1 < len(seq) < 7 and len(seq) == decodable.frames
    assert any("cut off" in n and "left out" in n for n in seq.notes)

    real = layout_video.count_frames
    sbs = tmp_path / "sbs"
    _video_clip(tiny_seq, sbs, 2)
    monkeypatch.setattr(layout_video, "count_frames", lambda p: layout_video.VideoInfo(2, 10.0, (321, 120), []))
    with pytest.raises(InputError, match=r"side-by-side frames 321 px wide: an odd width"):
        open_sequence(sbs)
    monkeypatch.setattr(layout_video, "count_frames", real)

    capture = cv2.VideoCapture

    class FastHeader:  # a container that says 100000 fps
        def __init__(self, path):
            self.cap = capture(path)

        def get(self, prop):
            return 1e5 if prop == cv2.CAP_PROP_FPS else self.cap.get(prop)

        def __getattr__(self, name):
            return getattr(self.cap, name)

    monkeypatch.setattr(layout_video.cv2, "VideoCapture", FastHeader)
    seq = open_sequence(sbs)
    assert seq.timestamps[1] == pytest.approx(0.1)  # the default 10 fps, not 1e-5 s apart
    assert any("100000 fps is not plausible" in n for n in seq.notes)


def test_euroc_pairs_its_cameras_by_timestamp_checks_the_resolution_and_runs_with_late_gt(tmp_path):
    """Audit of session 19: cam0 and cam1 rows were paired by position (a missing cam1 row
    paired images 50 ms apart, AbsRel 1.3), sensor.yaml's resolution was believed over the
    images, and ground truth starting after the first frame stopped every run."""
    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline
    from ecsv_recon.pipeline.artifacts import load_poses
    from ecsv_recon.pipeline.rundir import RunDir

    rig = _unrectified_rig(240, 180)
    rendered = render_sequence(tmp_path / "render", get_preset("room", frames=4, width=240, height=180,
                                                              supersample=1), seed=3, rig=rig)
    root = _write_euroc(rendered, tmp_path / "euroc", rig)
    cam1 = root / "mav0" / "cam1" / "data.csv"
    rows = cam1.read_text().splitlines()
    # cam1 lost frame 1 and has a frame after cam0's last: still 4 rows, but only 3 pairs
    late = int(rows[-1].split(",")[0]) + 50_000_000
    cam1.write_text("\n".join([rows[0], rows[1], *rows[3:], f"{late},{rows[-1].split(',')[1]}"]) + "\n")
    seq = open_sequence(root)
    assert len(seq) == 3 and seq.timestamps[1] == pytest.approx(1.1)  # frames 0, 2, 3 (1 s + 50 ms each)
    assert any("1 cam0 and 1 cam1 frames have no partner" in n for n in seq.notes)
    assert [p.name for p in seq.source.right_paths] == [r.split(",")[1] for r in (rows[1], rows[3], rows[4])]

    sensors = [root / "mav0" / cam / "sensor.yaml" for cam in ("cam0", "cam1")]
    good = [f.read_text() for f in sensors]
    for f, text in zip(sensors, good):
        f.write_text(text.replace("- 240\n", "- 244\n"))
    with pytest.raises(InputError, match=r"resolution 244x180 differs from the frames' 240x180"):
        open_sequence(root)
    for f, text in zip(sensors, good):
        f.write_text(text)

    gt_dir = root / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir()
    T = open_sequence(rendered, layout="generic").gt_poses  # the raw left camera = body (T_BS of cam0 = I)
    lines = ["#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z"]
    for i in (2, 3):  # GT starts after frame 0 (as in most EuRoC recordings)
        q = Rotation.from_matrix(T[i][:3, :3]).as_quat()
        lines.append(f"{int(1e9 + i * 5e7)},{','.join(map(str, T[i][:3, 3]))},{q[3]},{q[0]},{q[1]},{q[2]}")
    (gt_dir / "data.csv").write_text("\n".join(lines) + "\n")
    run_pipeline(root, tmp_path / "run", load_config(None, ["poses.backend=gt", "ttt.enabled=false"]),
                 until="depth_export")
    assert (tmp_path / "run" / "export" / "depth" / "camera.json").is_file()
    assert load_poses(RunDir(tmp_path / "run")).valid.tolist() == [False, True, True]  # frames 0, 2, 3


def test_part_of_a_kitti_sequence_takes_its_times_rows_by_frame_number(kitti_clip, tmp_path):
    """Audit of session 19: frames 0, 2, 4 beside the sequence's own times.txt (51 rows) were
    refused, although the poses of the same tree are matched by frame number."""
    root = _make_kitti_layout(kitti_clip, tmp_path / "sequences" / "06", frames=5)
    all_times = (kitti_clip / "times.txt").read_text().split()
    (root / "times.txt").write_text("".join(t + "\n" for t in all_times))
    for side in ("image_0", "image_1"):
        for i in (1, 3):
            (root / side / f"{i:06d}.png").unlink()
    seq = open_sequence(root)
    assert len(seq) == 3 and seq.timestamps.tolist() == pytest.approx([float(all_times[i]) for i in (0, 2, 4)])
    assert any("3 of the 51 rows of times.txt, matched by frame number" in n for n in seq.notes)
    (root / "times.txt").write_text("".join(t + "\n" for t in all_times[:2]))
    with pytest.raises(InputError, match="has 2 timestamps but the sequence has 3 frames"):
        open_sequence(root)


def test_euroc_pairs_of_a_rig_synchronised_in_software_are_kept_with_a_note():
    from ecsv_recon.io.layout_euroc import pair_by_timestamp

    t0 = np.arange(6, dtype=np.int64) * 50_000_000
    t1 = t0 + np.array([0, 0, 2_000_000, 0, 0, 0])  # one pair 2 ms apart
    assert [a.tolist() for a in pair_by_timestamp(t0, t1)] == [list(range(6))] * 2
    lost = np.delete(t0, 3)  # cam1 lost frame 3: its neighbours (50 ms away) are not its partner
    i0, i1 = pair_by_timestamp(t0, lost)
    assert i0.tolist() == [0, 1, 2, 4, 5] and i1.tolist() == [0, 1, 2, 3, 4]


def test_fuse_depth_and_batch_take_layout(tiny_seq, tmp_path, capsys):
    """Audit of session 20: README says "--layout to force", but fuse, depth and batch had no
    such flag ("No such option"); only info and the pose commands did."""
    from ecsv_recon_cli.main import main

    for cmd in (["fuse", str(tiny_seq), "-o", str(tmp_path / "f")], ["depth", str(tiny_seq), "-o", str(tmp_path / "d")],
                ["batch", str(tiny_seq), "-o", str(tmp_path / "b"), "--engine", "local"]):
        with pytest.raises(SystemExit) as ex:
            main(cmd + ["--layout", "euroc", "--no-ttt", "--poses", "gt"])
        assert ex.value.code != 0, cmd
        out = capsys.readouterr()
        assert "sensor.yaml" in out.err + out.out, (cmd, out.err[-300:])  # read as EuRoC, as forced
