"""Bad input: one line naming the file and the problem, exit code 2, no traceback."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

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
    _expect_error(["info", str(plain_copy)], "3 left frames but 2 right frames", capsys)


def test_truncated_image(plain_copy, capsys):
    p = plain_copy / "image_l" / "000000.png"
    p.write_bytes(p.read_bytes()[:200])
    line = _expect_error(["info", str(plain_copy)], "not a readable image", capsys)
    assert "000000.png" in line


def test_non_image_among_frames(plain_copy, capsys):
    (plain_copy / "image_l" / "README.txt").write_text("x")
    _expect_error(["info", str(plain_copy)], "README.txt: not an image file", capsys)


def test_left_right_size_mismatch(plain_copy, capsys):
    p = plain_copy / "image_r" / "000000.png"
    cv2.imwrite(str(p), cv2.imread(str(p))[:, :600])
    _expect_error(["info", str(plain_copy)], "left and right frames differ in size", capsys)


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


def test_malformed_rig_yaml(tiny_seq, tmp_path, capsys):
    root = tmp_path / "g"
    shutil.copytree(tiny_seq, root)
    (root / "rig.yaml").write_text("image_size: [160, 120]\nleft: {K: 3}\n")
    _expect_error(["info", str(root)], "rig.yaml: malformed rig file", capsys)
    (root / "rig.yaml").write_text("image_size: [160, 120\n")
    _expect_error(["info", str(root)], "rig.yaml: not valid YAML", capsys)
