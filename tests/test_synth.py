"""The synthetic renderer is the project's ground truth: check that it is exact and repeatable."""

from __future__ import annotations

import hashlib

import numpy as np
import open3d as o3d
import pytest

from ecsv_recon.fusion.evaluate import distance_to_mesh
from ecsv_recon.geometry import backproject, project, transform_points
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.synth import PRESETS, get_preset, render_sequence


@pytest.mark.parametrize("which", ["left", "right"])
def test_backprojected_gt_depth_lands_on_gt_mesh(tiny_seq, which):
    seq = open_sequence(tiny_seq)
    for i in (0, len(seq) - 1):
        if which == "left":
            depth, K, T_wc = seq.gt_depth(i), seq.rig.K_left, seq.gt_poses[i]
        else:
            depth = np.load(tiny_seq / "depth_right" / f"{i:06d}.npy")
            K, T_wc = seq.rig.K_right, seq.gt_poses[i] @ seq.rig.T_lr
        valid = depth > 0
        assert valid.mean() > 0.5
        pts = transform_points(T_wc, backproject(depth, K)[valid])
        assert np.max(distance_to_mesh(o3d.io.read_triangle_mesh(str(tiny_seq / "gt_mesh.ply")), pts)) < 1e-4


def test_left_right_gt_depths_agree_through_the_rig(tiny_seq):
    """Left depth reprojected into the right view matches the right GT depth (non-occluded)."""
    seq = open_sequence(tiny_seq)
    d_l = seq.gt_depth(1)
    d_r = np.load(tiny_seq / "depth_right" / "000001.npy")
    pts_r = transform_points(seq.rig.T_rl, backproject(d_l, seq.rig.K_left))
    uv, _ = project(pts_r, seq.rig.K_right)
    uv = np.nan_to_num(uv, nan=-1.0)
    ui, vi = np.rint(uv[..., 0]).astype(int), np.rint(uv[..., 1]).astype(int)
    ok = (d_l > 0) & (ui >= 0) & (ui < seq.rig.width) & (vi >= 0) & (vi < seq.rig.height)
    rel = np.abs(d_r[vi[ok], ui[ok]] - pts_r[..., 2][ok]) / pts_r[..., 2][ok]
    assert np.median(rel) < 2e-3  # nearest-pixel sampling; occlusions only in the tail


def _digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_same_seed_same_files_other_seed_other_files(tmp_path):
    preset = PRESETS["tiny"]
    a = render_sequence(tmp_path / "a", preset, seed=5)
    b = render_sequence(tmp_path / "b", preset, seed=5)
    c = render_sequence(tmp_path / "c", preset, seed=6)
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(c)


def test_orbit_preset_looks_at_the_room(tmp_path):
    seq = open_sequence(render_sequence(tmp_path / "room", get_preset("room", frames=3, width=96, height=72, supersample=1), seed=2))
    for i in range(3):
        assert (seq.gt_depth(i) > 0).all()  # a closed room: every ray hits something
    # the camera moves along an arc: distinct positions, similar distance from the centre
    centres = seq.gt_poses[:, :3, 3]
    assert np.linalg.norm(centres[2] - centres[0]) > 0.05


def test_degenerate_paths_and_blackout(tmp_path):

    static = open_sequence(render_sequence(tmp_path / "s", get_preset("tiny", path="static", blackout=(1, 2)), seed=0))
    np.testing.assert_allclose(static.gt_poses, np.tile(np.eye(4), (4, 1, 1)))
    assert static.frame(1).left.max() == 0 and static.frame(2).right.max() == 0
    assert static.frame(3).left.max() > 0
    rot = open_sequence(render_sequence(tmp_path / "r", get_preset("tiny", path="rotate", step=10.0), seed=0))
    np.testing.assert_allclose(rot.gt_poses[:, :3, 3], 0, atol=1e-12)
    yaw = np.degrees(np.arctan2(rot.gt_poses[3][0, 2], rot.gt_poses[3][0, 0]))
    assert yaw == pytest.approx(30.0)


def test_rendering_again_replaces_the_clip_and_refuses_other_folders(tmp_path):
    """A shorter clip rendered over a longer one leaves none of its frames (the two used to mix:
    8 images beside 3 poses); a folder of the user's own files, or a file, is refused."""
    from ecsv_recon.errors import OutputError

    out = tmp_path / "clip"
    render_sequence(out, get_preset("tiny", frames=5), seed=0)
    render_sequence(out, get_preset("tiny", frames=3), seed=1)
    seq = open_sequence(out)
    assert len(seq) == 3 and len(list((out / "depth_right").iterdir())) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip"]  # no partial or old folder left
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not a synthetic clip"):
        render_sequence(out, get_preset("tiny", frames=2), seed=0)
    assert (out / "notes.txt").is_file() and len(open_sequence(out)) == 3
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        render_sequence(tmp_path / "f", get_preset("tiny", frames=2), seed=0)
