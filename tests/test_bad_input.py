"""Bad input: one line naming the file and the problem, exit code 2, no traceback."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from ecsv_recon_cli.main import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ecsv_recon_cli", *args], capture_output=True, text=True, timeout=120)


def _expect_error(args, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert "Traceback" not in err
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture()
def plain_copy(kitti_clip, tmp_path) -> Path:
    """A 3-frame copy of the shared clip in the plain layout."""
    root = tmp_path / "clip"
    for side in ("image_l", "image_r"):
        (root / side).mkdir(parents=True)
        for i in range(3):
            shutil.copy(kitti_clip / side / f"{i:06d}.png", root / side)
    shutil.copy(kitti_clip / "calib.txt", root)
    (root / "times.txt").write_text("0.0\n0.1\n0.2\n")
    (root / "poses.txt").write_text("\n".join((kitti_clip / "poses.txt").read_text().splitlines()[:3]))
    return root


def test_subprocess_error_has_no_traceback_and_exit_2(tmp_path):
    proc = run_cli("info", str(tmp_path / "missing"))
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"ecsv-recon: error: {tmp_path / 'missing'}: sequence folder not found"
    proc = run_cli("--debug", "info", str(tmp_path / "missing"))
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _expect_error(["info", str(tmp_path / "empty")], "sequence folder is empty", capsys)


def test_unknown_layout(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("hi")
    _expect_error(["info", str(tmp_path / "x")], "unknown layout", capsys)
    _expect_error(["info", str(tmp_path / "x"), "--layout", "bogus"], "unknown layout 'bogus'", capsys)


def test_unequal_counts(plain_copy, capsys):
    (plain_copy / "image_r" / "000002.png").unlink()
    line = _expect_error(["info", str(plain_copy)], "3 left frames but 2 right frames", capsys)
    assert "without a partner: 000002" in line


def test_truncated_image(plain_copy, capsys):
    p = plain_copy / "image_l" / "000000.png"
    p.write_bytes(p.read_bytes()[:200])
    line = _expect_error(["info", str(plain_copy)], "not a readable image", capsys)
    assert "000000.png" in line


def test_non_image_among_frames(plain_copy, capsys):
    (plain_copy / "image_l" / "README.txt").write_text("x")
    _expect_error(["info", str(plain_copy)], "README.txt: not an image file", capsys)


@pytest.mark.parametrize("side", ["image_l", "image_r"])
def test_left_right_size_mismatch(plain_copy, capsys, side):
    p = plain_copy / side / "000001.png"  # not frame 0, whose left image sets the plain layout's size
    cv2.imwrite(str(p), cv2.imread(str(p))[:, :600])
    line = _expect_error(["info", str(plain_copy)], "left and right frames differ in size", capsys)
    assert f"error: {p}:" in line, line  # the file that differs from the rig, not always the right one


def test_size_change_mid_sequence(plain_copy):
    from ecsv_recon.errors import InputError
    from ecsv_recon.io.readers import open_sequence

    for side in ("image_l", "image_r"):
        p = plain_copy / side / "000002.png"
        cv2.imwrite(str(p), cv2.imread(str(p))[:300])
    seq = open_sequence(plain_copy)
    seq.frame(1)
    with pytest.raises(InputError, match="frame size 1226x300 differs"):
        seq.frame(2)


def test_sixteen_bit_and_colour_frames_are_converted_not_misread(plain_copy):
    from ecsv_recon.io.readers import open_sequence

    ref = open_sequence(plain_copy).frame(0).left
    grey16 = ref.astype(np.uint16) * 257
    cv2.imwrite(str(plain_copy / "image_l" / "000000.png"), grey16)
    assert np.array_equal(open_sequence(plain_copy).frame(0).left, ref)
    cv2.imwrite(str(plain_copy / "image_l" / "000000.png"), np.repeat(ref[:, :, None], 3, 2))
    left = open_sequence(plain_copy).frame(0).left
    assert left.shape == ref.shape + (3,) and np.array_equal(left[:, :, 1], ref)


def test_twelve_bit_frames_in_sixteen_bit_files_keep_their_brightness(plain_copy):
    """A 12-bit camera writes 0-4095 into 16-bit PNGs: scaled by 255/65535 the frames were
    nearly black (max 16) and SLAM found nothing; the clip's bit depth is found once."""
    from ecsv_recon.io.readers import open_sequence

    seq = open_sequence(plain_copy)
    refs = [seq.frame(i) for i in range(3)]
    for i, f in enumerate(refs):
        for side, img in (("image_l", f.left), ("image_r", f.right)):
            cv2.imwrite(str(plain_copy / side / f"{i:06d}.png"), np.round(img * (4095 / 255)).astype(np.uint16))
    seq12 = open_sequence(plain_copy)
    for i, f in enumerate(refs):
        assert np.array_equal(seq12.frame(i).left, f.left) and np.array_equal(seq12.frame(i).right, f.right)
    assert seq12.source.bits == 12


@pytest.mark.parametrize(
    "calib, needle",
    [
        (None, "calibration file not found"),
        ("1 2 3\n", "found 1"),
        ("a b c\nd e f\n", "not numeric"),
        ("1 0 600 0 0 1 180 0 0 0 1 0\n1 0 600 0 0 1 180 0 0 0 1\n", "has 11 numbers"),
        ("nan 0 600 0 0 700 180 0 0 0 1 0\nnan 0 600 -380 0 700 180 0 0 0 1 0\n", "NaN or inf"),
        ("700 0 600 0 0 700 180 0 0 0 1 0\n700 0 600 0 0 700 180 0 0 0 1 0\n", "baseline is 0"),
        ("-700 0 600 0 0 700 180 0 0 0 1 0\n-700 0 600 380 0 700 180 0 0 0 1 0\n", "focal length must be positive"),
        ("700 0 600 0 0 700 180 0 0 0 1 0\n700 0 600 380 0 700 180 0 0 0 1 0\n", "swapped"),
    ],
)
def test_bad_calibration(plain_copy, capsys, calib, needle):
    if calib is None:
        (plain_copy / "calib.txt").unlink()
    else:
        (plain_copy / "calib.txt").write_text(calib)
    line = _expect_error(["info", str(plain_copy)], needle, capsys)
    assert "calib.txt" in line


def test_swapped_views_detected_from_the_images(plain_copy, capsys):
    (plain_copy / "image_l").rename(plain_copy / "tmp")
    (plain_copy / "image_r").rename(plain_copy / "image_l")
    (plain_copy / "tmp").rename(plain_copy / "image_r")
    _expect_error(["info", str(plain_copy)], "views look swapped", capsys)


def test_unrectified_pair_declared_rectified(plain_copy, capsys):
    for i in range(3):
        p = plain_copy / "image_r" / f"{i:06d}.png"
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        M = cv2.getRotationMatrix2D((613, 185), 2.0, 1.0)  # a 2 degree roll of the right camera
        cv2.imwrite(str(p), cv2.warpAffine(img, M, (img.shape[1], img.shape[0])))
    _expect_error(["info", str(plain_copy)], "declared rectified but matched features differ", capsys)


@pytest.mark.parametrize(
    "times, needle",
    [("0.0\n0.2\n0.1\n", "not strictly increasing at line 3"), ("0.0\n0.1\n", "has 2 timestamps"), ("0 x 1", "not numeric")],
)
def test_bad_timestamps(plain_copy, capsys, times, needle):
    (plain_copy / "times.txt").write_text(times)
    _expect_error(["info", str(plain_copy)], needle, capsys)


def test_bad_gt_poses(plain_copy, capsys):
    rows = (plain_copy / "poses.txt").read_text().splitlines()
    (plain_copy / "poses.txt").write_text("\n".join(rows[:2]))
    _expect_error(["info", str(plain_copy)], "has 2 pose rows but the sequence has 3 frames", capsys)
    bad = rows[:2] + [" ".join(["2"] * 12)]
    (plain_copy / "poses.txt").write_text("\n".join(bad))
    _expect_error(["info", str(plain_copy)], "line 3: not a rigid pose", capsys)


def _npz_bytes() -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, depth=np.ones((120, 160), np.float32))
    return buf.getvalue()


@pytest.mark.parametrize("bad, needle", [
    (lambda p: np.save(p, np.ones((60, 80), np.float32)), "float32 (60, 80), it must be real numbers of 120x160"),
    (lambda p: p.write_bytes(b"not a numpy file"), "not a readable .npy depth map"),
    (lambda p: np.save(p, np.ones((120, 160), np.complex64)), "complex64 (120, 160)"),
    (lambda p: p.write_bytes(_npz_bytes()), "a zip of arrays, .npz"),
])
def test_bad_gt_depth_file(tiny_seq, tmp_path, capsys, bad, needle):
    """A GT depth map of the wrong size was resized to the frames without a word (the report
    then scored against it: AbsRel 1.64 instead of 0.08)."""
    clip = tmp_path / "clip"
    shutil.copytree(tiny_seq, clip)
    bad(clip / "depth" / "000001.npy")
    line = _expect_error(["depth", str(clip), "-o", str(tmp_path / "run"), "--no-ttt", "--poses", "gt"], needle, capsys)
    assert "000001.npy" in line


def test_synth_size_must_be_positive(tmp_path, capsys):
    _expect_error(["synth", str(tmp_path / "s"), "--preset", "tiny", "--size", "0x10"], "--size: size '0x10' is too small", capsys)


def test_malformed_rig_yaml(tiny_seq, tmp_path, capsys):
    root = tmp_path / "g"
    shutil.copytree(tiny_seq, root)
    (root / "rig.yaml").write_text("image_size: [160, 120]\nleft: {K: 3}\n")
    _expect_error(["info", str(root)], "rig.yaml: missing key 'right'", capsys)
    rig = yaml.safe_load((tiny_seq / "rig.yaml").read_text())
    del rig["right"]["K"]
    (root / "rig.yaml").write_text(yaml.safe_dump(rig))
    _expect_error(["info", str(root)], "rig.yaml: missing key 'right.K'", capsys)
    (root / "rig.yaml").write_text("image_size: [160, 120\n")
    _expect_error(["info", str(root)], "rig.yaml: not valid YAML", capsys)


@pytest.mark.parametrize("edit, needle", [
    (lambda d: d.update(rectifed=False), "unknown key 'rectifed' (did you mean 'rectified'?)"),
    (lambda d: d["left"].update(distortion=d["left"].pop("dist")), "unknown key 'left.distortion' (did you mean 'left.dist'?)"),
    (lambda d: d.update(rectified="no"), "'rectified' must be true or false"),
    (lambda d: d.update(baseline_m=0.065), "baseline_m 0.065 contradicts T_right_left"),
    (lambda d: (d["T_right_left"][0].__setitem__(3, -1000 * d["T_right_left"][0][3]),
                d.update(baseline_m=-d["T_right_left"][0][3])), "is it in millimetres?"),
    # distortion on a rectified rig was ignored
    (lambda d: [d[s].update(dist=[0.2, 0.05, 0, 0, 0]) for s in ("left", "right")],
     "rectified: true, but left.dist is not zero"),
    # a rotated "rectified" rig: depth ignored the rotation, ORB-SLAM3 failed naming the run folder
    (lambda d: d.update(T_right_left=[[1, 0, 0, -0.12], [0, 0.9998477, -0.0174524, 0], [0, 0.0174524, 0.9998477, 0],
                                      [0, 0, 0, 1]]),
     "rectified: true, but T_right_left is not a pure x shift (rotation 1 deg"),
    # a vertical pair was refused as "baseline 0 m" once rectified
    (lambda d: d.update(rectified=False, T_right_left=[[1, 0, 0, 0], [0, 1, 0, -0.12], [0, 0, 1, 0], [0, 0, 0, 1]],
                        baseline_m=0.12),
     "the right camera is not beside the left one (it sits at x, y, z = 0.000, 0.120, 0.000 m)"),
    # three distortion numbers (k1, k2, k3): OpenCV failed deep inside the rectification
    (lambda d: d.update(rectified=False) or d["left"].update(dist=[-0.1, 0.01, 0.0]),
     "left.dist must be a flat list of 4, 5, 8, 12 or 14 numbers"),
    # audit of session 18: a nested dist reached the exports ("dist": [[...]] in camera.json, no COLMAP)
    (lambda d: d.update(rectified=False) or d["left"].update(dist=[[-0.12, 0.03, 0.0004, -0.0003, 0.0]]),
     "left.dist must be a flat list of numbers"),
    (lambda d: d.update(rectified=False) or d["left"].update(dist=[float("nan"), 0.03, 0.0, 0.0, 0.0]),
     "left.dist holds a value that is not a finite number"),
    # a skew or a scaled last row of K: the rectification ignored them, camera.json copied them
    (lambda d: d["left"]["K"][0].__setitem__(1, 40.0), "left.K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)"),
    (lambda d: d["right"]["K"].__setitem__(2, [0.0, 0.0, 2.0]), "right.K must be [[fx, 0, cx]"),
    # image_size: a fraction was truncated, a string failed with Python's unpacking message
    (lambda d: d.update(image_size=[160.5, 120]), "image_size must be [width, height] in whole pixels"),
    (lambda d: d.update(image_size="160x120"), "image_size must be [width, height] in whole pixels, not '160x120'"),
    (lambda d: d.update(format="ecsv-recon-rig/99"), "format 'ecsv-recon-rig/99' is not 'ecsv-recon-rig/1'"),
    # a raw rig whose right principal point is off by a focal length: the rectified frames were
    # a sliver of the plate, processed without a word
    (lambda d: d.update(rectified=False) or d["right"]["K"][0].__setitem__(2, d["right"]["K"][0][2] + d["right"]["K"][0][0]),
     "rectifying this rig keeps"),
])
def test_rig_yaml_mistakes_are_named_not_ignored(tiny_seq, tmp_path, capsys, edit, needle):
    """A typo in a key used to be dropped silently (a raw rig read as rectified, distortion
    lost); a baseline in millimetres made every depth 1000x too far."""
    import yaml

    root = tmp_path / "g"
    shutil.copytree(tiny_seq, root)
    data = yaml.safe_load((root / "rig.yaml").read_text())
    edit(data)
    (root / "rig.yaml").write_text(yaml.safe_dump(data))
    _expect_error(["info", str(root)], needle, capsys)


def test_intrinsics_of_another_resolution_are_doubted_aloud(tiny_seq, tmp_path, capsys):
    """K of a 320x240 calibration for 160x120 frames made every depth 2x too far, without a word:
    info notes it and the pipeline warns (a crop has an off-centre principal point too, so it is
    not refused)."""
    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline
    from ecsv_recon.rig import StereoRig

    root = tmp_path / "g"
    shutil.copytree(tiny_seq, root)
    data = yaml.safe_load((root / "rig.yaml").read_text())
    for side in ("left", "right"):
        K = np.array(data[side]["K"])
        K[:2] *= 2
        K[:2, 2] += 0.5  # the pixel-centre convention: cx = (W - 1) / 2 of the 320 px calibration
        data[side]["K"] = K.tolist()
    (root / "rig.yaml").write_text(yaml.safe_dump(data))
    needle = ("the left principal point (159.5, 119.5) is far from the centre of the 160x120 frames (it is the "
              "centre of 320x240 frames): K and image_size must be those of the frames' own resolution")
    main(["info", str(root)])
    assert needle in capsys.readouterr().out
    res = run_pipeline(root, tmp_path / "run", load_config(None, ["poses.backend=gt"]), until="ingest")
    assert any(needle in w for w in res.warnings)
    # K at half the frames' size puts it at 25 % off: also doubted; a centred one is not
    K = np.array([[250.0, 0, 159.5], [0, 250, 119.5], [0, 0, 1]])
    rig = StereoRig.rectified_pair(250, 250, 159.5, 119.5, 0.1, 640, 480)
    assert len(rig.calibration_warnings()) == 2
    assert StereoRig(K, K, 320, 240, rig.T_rl).calibration_warnings() == []


def test_a_layout_missing_one_part_names_it(tiny_seq, tmp_path, capsys):
    root = tmp_path / "g"
    shutil.copytree(tiny_seq, root)
    shutil.rmtree(root / "left")
    _expect_error(["info", str(root)], "left not found (the folder has right and rig.yaml)", capsys)


def test_a_grey_frame_in_a_colour_clip_stops_ingest_as_it_stops_info(tiny_seq, tmp_path, capsys):
    root = tmp_path / "g"
    shutil.copytree(tiny_seq, root)
    p = root / "left" / "000002.png"
    cv2.imwrite(str(p), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
    _expect_error(["info", str(root)], "left view is grey but the first frame is colour", capsys)
    with pytest.raises(SystemExit) as exc:
        main(["fuse", str(root), "-o", str(tmp_path / "run"), "--no-ttt", "--until", "ingest"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "Traceback" not in err
    assert f"{p}: left view is grey" in err.strip().splitlines()[-1], err  # after the ingest bar


# ----------------------------------------------------------------------------- issue #16 gaps

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "kitti06_f000-019"


@pytest.fixture()
def example_copy(tmp_path) -> Path:
    """The bundled 20-frame example (plain layout), images linked, small files copied."""
    root = tmp_path / "ex"
    root.mkdir()
    for side in ("image_l", "image_r"):
        (root / side).mkdir()
        for p in sorted((EXAMPLE / side).iterdir()):
            (root / side / p.name).symlink_to(p)
    for name in ("calib.txt", "times.txt", "poses.txt"):
        shutil.copy(EXAMPLE / name, root)
    return root


def _fd_error(args, capfd) -> tuple[int, str]:
    """Exit status and stderr as written to file descriptor 2 (C libraries included)."""
    capfd.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    return exc.value.code, capfd.readouterr().err


def test_gt_with_a_duplicated_row_is_an_error(example_copy, capsys):
    rows = (example_copy / "poses.txt").read_text().splitlines()
    assert len(rows) == 20
    (example_copy / "poses.txt").write_text("\n".join(rows[:10] + [rows[9]] + rows[10:]) + "\n")
    line = _expect_error(["info", str(example_copy)], "has 21 pose rows but the sequence has 20 frames", capsys)
    assert str(example_copy / "poses.txt") in line


def test_gt_with_a_prefix_column_that_is_not_the_clip_time(example_copy, capsys):
    rows = (example_copy / "poses.txt").read_text().splitlines()
    (example_copy / "poses.txt").write_text("".join(f"{100 + k}.5 {r}\n" for k, r in enumerate(rows)))
    _expect_error(["info", str(example_copy)], "is neither the frame index nor the frame's timestamp", capsys)
    times = (example_copy / "times.txt").read_text().split()
    (example_copy / "poses.txt").write_text("".join(f"{t} {r}\n" for t, r in zip(times, rows)))
    main(["info", str(example_copy)])  # the clip's own timestamps: accepted


def test_times_with_an_extra_line_is_an_error(example_copy, capsys):
    times = (example_copy / "times.txt").read_text().split()
    (example_copy / "times.txt").write_text("\n".join(times + ["9.9"]) + "\n")
    _expect_error(["info", str(example_copy)], "has 21 timestamps but the sequence has 20 frames", capsys)


def test_kitti_dataset_poses_are_matched_by_frame_number(kitti_clip, tmp_path, capsys):
    """``poses/<seq>.txt`` of the KITTI odometry layout covers the whole sequence: a folder
    with frames 000002-000004 gets rows 2-4 (a stated note), not rows 0-2."""
    root = tmp_path / "sequences" / "06"
    for a, b in (("image_l", "image_0"), ("image_r", "image_1")):
        (root / b).mkdir(parents=True)
        for i in (2, 3, 4):
            (root / b / f"{i:06d}.png").symlink_to((kitti_clip / a / f"{i:06d}.png").resolve())
    rows = (kitti_clip / "calib.txt").read_text().split("\n")
    (root / "calib.txt").write_text(f"P0: {rows[0]}\nP1: {rows[1]}\n")
    (root / "times.txt").write_text("0.2\n0.3\n0.4\n")
    (tmp_path / "poses").mkdir()
    shutil.copy(kitti_clip / "poses.txt", tmp_path / "poses" / "06.txt")
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.traj.io import read_kitti_poses

    seq = open_sequence(root)
    np.testing.assert_allclose(seq.gt_poses, read_kitti_poses(kitti_clip / "poses.txt")[2:5], atol=1e-12)
    assert any("3 of the 51 rows" in n for n in seq.notes)
    (root / "image_0" / "000099.png").symlink_to((kitti_clip / "image_l" / "000005.png").resolve())
    (root / "image_1" / "000099.png").symlink_to((kitti_clip / "image_r" / "000005.png").resolve())
    (root / "times.txt").write_text("0.2\n0.3\n0.4\n0.5\n")
    _expect_error(["info", str(root)], "has 51 pose rows but the sequence has frame 000099", capsys)


def test_huge_calibration_number_gives_one_line_and_no_numpy_warning(example_copy, capfd):
    rows = (example_copy / "calib.txt").read_text().splitlines()
    vals = rows[1].split()
    vals[3] = "1e300"
    (example_copy / "calib.txt").write_text("\n".join([rows[0], " ".join(vals)] + rows[2:]) + "\n")
    code, err = _fd_error(["info", str(example_copy)], capfd)
    assert code == 2
    assert err.splitlines() == [f"ecsv-recon: error: {example_copy / 'calib.txt'}: right projection row has a value "
                                "out of range (1e+300; a pixel focal length or f * baseline is below 1e+09)"], err


def test_numpy_warnings_of_a_command_are_not_printed(example_copy, capfd, monkeypatch):
    """Whatever a library warns while a command runs stays off the terminal."""
    import warnings

    import ecsv_recon.io.readers as readers

    real = readers.open_sequence

    def noisy(*a, **k):
        np.float64(1e300) * np.float64(1e300)  # RuntimeWarning: overflow encountered
        warnings.warn("a library's own warning")
        return real(*a, **k)

    monkeypatch.setattr(readers, "open_sequence", noisy)
    (example_copy / "times.txt").write_text("x\n")
    code, err = _fd_error(["info", str(example_copy)], capfd)
    assert code == 2 and err.splitlines() == [f"ecsv-recon: error: {example_copy / 'times.txt'}: timestamps are "
                                              "not numeric"], err


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.unlink()  # a link into the example: replace it, never write through it
    path.write_bytes(data[: len(data) // 2])


def test_truncated_png_gives_one_line_without_libpng_noise(example_copy, capfd):
    frame = example_copy / "image_l" / "000013.png"
    _truncate(frame)
    code, err = _fd_error(["info", str(example_copy)], capfd)
    assert code == 2
    assert err.splitlines() == [f"ecsv-recon: error: {frame}: not a readable image (corrupt, truncated or not an "
                                "image)"], err
    # the noise is real: with --debug (no diverting) libpng's own line is there
    with pytest.raises(Exception):
        main(["--debug", "info", str(example_copy)])
    assert "libpng error" in capfd.readouterr().err


def test_info_decodes_every_frame(example_copy, capsys):
    """A truncated frame is reported by ``info`` (it used to read only frame 0 and the three
    frames of the stereo-order check: 0, 10 and 19 here)."""
    frame = example_copy / "image_r" / "000013.png"
    _truncate(frame)
    line = _expect_error(["info", str(example_copy)], "not a readable image", capsys)
    assert str(frame) in line
    main(["info", str(example_copy), "--no-check-frames"])  # the old behaviour: frame 0 only
    assert "frames     20" in capsys.readouterr().out


def test_colour_frame_among_grey_ones(example_copy, capsys):
    frame = example_copy / "image_l" / "000007.png"
    img = cv2.imread(str(frame), cv2.IMREAD_UNCHANGED)
    frame.unlink()
    cv2.imwrite(str(frame), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    line = _expect_error(["info", str(example_copy)], "left view is colour but the first frame is grey", capsys)
    assert str(frame) in line


@pytest.mark.parametrize("args, needle", [
    (["fuse"], "Missing argument 'SEQ'"),
    (["fuse", "clip", "-o", "run", "--bogus", "1"], "No such option: --bogus"),
    (["depth", "clip", "-o", "run", "--epochs", "abc"], "Invalid value for '--epochs'"),
    (["nosuchcmd"], "No such command 'nosuchcmd'"),
])
def test_usage_errors_are_click_messages_with_exit_2(args, needle, capsys):
    """typer >= 0.24 raises its bundled copy of click's exceptions, which are not click's:
    they must still end as click's usage message and exit code 2, not a traceback."""
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert "Traceback" not in err
    assert needle.lower() in err.lower(), err


@pytest.mark.parametrize("setting, needle", [
    ("fusion.voxel_size=-1", "fusion.voxel_size must be > 0"),
    ("fusion.depth_max=0.05", "fusion.depth_max (0.05) must exceed fusion.depth_min (0.1)"),
    ("fusion.scene_share=2", "fusion.scene_share must be in [0, 1]"),
])
def test_bad_fusion_setting_is_refused_before_the_run_folder_is_made(plain_copy, tmp_path, capsys, setting, needle):
    _expect_error(["fuse", str(plain_copy), "-o", str(tmp_path / "run"), "--set", setting], needle, capsys)
    assert not (tmp_path / "run").exists()


def test_unreadable_input_is_one_line_not_a_traceback(tiny_seq, tmp_path, monkeypatch, capsys):
    """A folder the user may not read (chmod 000; simulated, as root reads it anyway) ended in a
    PermissionError traceback in info and fuse."""
    left = tiny_seq / "left"
    real = Path.iterdir

    def iterdir(self):
        if self == left:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "iterdir", iterdir)
    _expect_error(["info", str(tiny_seq)], f"{left}: Permission denied: check the owner and mode", capsys)


@pytest.mark.parametrize("damage, needle", [
    (lambda p: p.write_bytes(b"not numpy"), "not a readable .npy depth map"),
    (lambda p: np.save(p, np.ones((60, 80), np.float32)), "depth map is float32 (60, 80)"),
])
def test_info_reads_every_gt_depth_map(tiny_seq, tmp_path, capsys, damage, needle):
    """info said "GT depth yes" over a corrupt or wrongly sized GT file (audit of session 18);
    the run then failed at ingest, after writing input frames."""
    root = tmp_path / "g"
    shutil.copytree(tiny_seq, root)
    damage(root / "depth" / "000002.npy")
    line = _expect_error(["info", str(root)], needle, capsys)
    assert "000002.npy" in line


def test_ttt_flags_with_no_ttt_are_a_contradiction_not_ignored(tiny_seq, tmp_path, capsys):
    """Audit of session 19: `--no-ttt --epochs 5` and `depth --no-ttt --lr 0.1` ran without a word."""
    _expect_error(["fuse", str(tiny_seq), "-o", str(tmp_path / "a"), "--no-ttt", "--epochs", "5"],
                  "--epochs sets test-time training, which --no-ttt turns off", capsys)
    _expect_error(["depth", str(tiny_seq), "-o", str(tmp_path / "b"), "--no-ttt", "--lr", "0.1"],
                  "--lr sets test-time training, which --no-ttt turns off", capsys)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
