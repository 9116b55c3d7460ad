"""A pose file is checked against the images: world-to-camera matrices, OpenGL camera axes and
translations in other units are named, before TTT and the fusion run on them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ecsv_recon.io.readers import open_sequence
from ecsv_recon.poses.check import READINGS, pose_file_verdict, pose_image_agreement, reread

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "kitti06_f000-019"
GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _message(agreement, refused: bool = True) -> str | None:
    """The verdict's message, checked to refuse the file (or not)."""
    verdict = pose_file_verdict(agreement)
    if verdict is None:
        return None
    assert verdict[1] is refused, verdict
    return verdict[0]


@pytest.fixture(scope="module")
def kitti():
    return open_sequence(EXAMPLE)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A hand-held orbit: it turns and moves sideways, so every reading moves the camera differently."""
    from ecsv_recon.synth import get_preset, render_sequence

    preset = get_preset("room", frames=8, width=320, height=240, supersample=1)
    return open_sequence(render_sequence(tmp_path_factory.mktemp("room") / "clip", preset, seed=2))


@pytest.mark.parametrize("reading", READINGS)
def test_reread_undoes_each_way_of_writing_a_pose(reading):
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, :3] = np.linalg.qr(rng.normal(size=(3, 3, 3)))[0] * np.array([1, 1, -1])[None, None]  # some are reflections
    T[:, :3, :3] *= np.sign(np.linalg.det(T[:, :3, :3]))[:, None, None]
    T[:, :3, 3] = rng.normal(size=(3, 3))
    written = {READINGS[0]: T, READINGS[1]: np.linalg.inv(T), READINGS[2]: T @ GL,
               READINGS[3]: np.linalg.inv(T @ GL)}[reading]
    assert np.allclose(reread(written, reading), T, atol=1e-9)


def test_true_poses_agree_with_the_images(kitti, room):
    for seq in (kitti, room):
        a = pose_image_agreement(seq, seq.gt_poses)
        assert a is not None and a.points > 200
        assert a.error_px[READINGS[0]] < 2.5
        assert abs(np.log(a.best_scale[READINGS[0]])) < np.log(1.25)
        assert pose_file_verdict(a) is None


def test_world_to_camera_file_is_named(kitti, room):
    for seq in (kitti, room):
        msg = _message(pose_image_agreement(seq, np.linalg.inv(seq.gt_poses)))
        assert msg and "disagree" in msg and "world-to-camera" in msg.split(";")[1], msg
        assert "times" not in msg


def test_opengl_axes_are_told_from_inversion_where_the_motion_can(room):
    """On a straight drive, flipping y and z looks like inverting; a hand-held orbit tells them apart."""
    msg = _message(pose_image_agreement(room, room.gt_poses @ GL))
    assert msg and "as camera-to-world in OpenGL axes they agree" in msg, msg


def test_millimetres_and_monocular_scale_are_named(kitti):
    T = kitti.gt_poses.copy()
    T[:, :3, 3] *= 1000.0
    msg = _message(pose_image_agreement(kitti, T))
    assert msg and "translations times 0.001" in msg and "metres" in msg, msg
    T[:, :3, 3] *= 1.85 / 1000.0  # a monocular tracker's path, 1.85x too long
    a = pose_image_agreement(kitti, T)
    assert abs(a.best_scale[READINGS[0]] * 1.85 - 1) < 0.1
    assert "times 0.5" in _message(a)


def test_a_still_camera_gives_no_verdict(kitti):
    still = np.tile(np.eye(4), (len(kitti), 1, 1))
    frames = open_sequence(EXAMPLE)
    frames.frame = lambda i, f=kitti.frame: f(0)  # every frame the first one
    assert pose_image_agreement(frames, still) is None


def test_depth_refuses_a_world_to_camera_file_in_one_line(kitti, tmp_path, capsys):
    from ecsv_recon.traj.trajectory import Trajectory
    from ecsv_recon.traj.writing import write_trajectory
    from ecsv_recon_cli.main import main

    pose_file = tmp_path / "w2c.tum"
    write_trajectory(pose_file, Trajectory(np.asarray(kitti.timestamps, float), np.linalg.inv(kitti.gt_poses)),
                     "tum")
    args = ["depth", str(EXAMPLE), "-o", str(tmp_path / "run"), "--poses", str(pose_file), "--set", "ingest.end=8"]
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    err = [line for line in err.splitlines() if "error" in line]  # after the ingest's progress line
    assert exc.value.code == 2 and len(err) == 1, err
    assert "w2c.tum" in err[0] and "world-to-camera" in err[0] and "poses.options.check=false" in err[0]


def test_poses_that_fit_no_reading_are_doubted_not_refused(kitti):
    """Another clip's trajectory (or a scene that moves) fits no reading: a warning, the run goes on."""
    T = kitti.gt_poses.copy()
    T[:, :3, 3] = T[:, :3, 3][:, [2, 1, 0]]  # sideways instead of ahead: no reading turns one into the other
    msg = _message(pose_image_agreement(kitti, T), refused=False)
    assert msg and "read any way" in msg, msg


def test_a_doubted_file_is_noted_in_the_run_and_used(kitti, tmp_path):
    import json

    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline.runner import run_pipeline
    from ecsv_recon.traj.trajectory import Trajectory
    from ecsv_recon.traj.writing import write_trajectory

    T = kitti.gt_poses.copy()
    T[:, :3, 3] = T[:, :3, 3][:, [2, 1, 0]]
    pose_file = tmp_path / "other.tum"
    write_trajectory(pose_file, Trajectory(np.asarray(kitti.timestamps, float), T), "tum")
    run = tmp_path / "run"
    run_pipeline(EXAMPLE, run, load_config(None, ["poses.backend=file", f"poses.file={pose_file}", "ingest.end=8"]),
                 until="poses")
    notes = json.loads((run / "poses" / "poses.json").read_text())["notes"]
    assert any(n.startswith(f"{pose_file}: its poses disagree") for n in notes), notes
    assert np.load(run / "poses" / "poses.npz")["use"].all()


def test_frames_without_a_pose_are_left_out(kitti):
    T = kitti.gt_poses.copy()
    T[[2, 5]] = np.nan
    a = pose_image_agreement(kitti, T)
    assert a is not None and a.error_px[READINGS[0]] < 2.5
    T[1:] = np.nan
    assert pose_image_agreement(kitti, T) is None  # one posed frame: nothing to compare


def test_a_turning_camera_names_no_scale(tmp_path):
    """Audit of session 21: a camera that only turns fits every translation factor alike (the
    message named 'times 0.001')."""
    from ecsv_recon.synth import get_preset, render_sequence

    turning = open_sequence(render_sequence(tmp_path / "turn", get_preset("room", frames=8, width=320, height=240,
                                                                          supersample=1, path="rotate"), seed=2))
    msg = _message(pose_image_agreement(turning, np.linalg.inv(turning.gt_poses)))
    assert msg and "as world-to-camera" in msg and "times" not in msg, msg


def test_sparse_and_rescaled_files(room):
    """Audit of session 21: a file posing every 4th frame gave no verdict (pairs were 3 posed rows
    apart); half-length translations on a hand-held clip got a refusal with an empty reason."""
    T = room.gt_poses.copy()
    T[np.arange(len(T)) % 4 != 0] = np.nan  # keyframes only
    assert _message(pose_image_agreement(room, np.linalg.inv(T))) is not None
    assert pose_file_verdict(pose_image_agreement(room, T)) is None
    T = room.gt_poses.copy()
    T[:, :3, 3] *= 0.5
    msg = _message(pose_image_agreement(room, T))
    assert msg and "baseline" in msg, msg  # never an empty reason
    factor = float(msg.split("with their translations times ")[1].split()[0])
    assert 1.6 < factor < 2.2, msg  # within the factors that fit about as well, the one nearest 1


def test_full_resolution_kitti_w2c_is_refused(kitti_clip):
    """At 1226x370 true poses score ~2 px: a fixed 2 px limit took every reading for 'no fit'."""
    seq = open_sequence(kitti_clip)
    assert pose_file_verdict(pose_image_agreement(seq, seq.gt_poses)) is None
    assert "as world-to-camera" in _message(pose_image_agreement(seq, np.linalg.inv(seq.gt_poses)))
