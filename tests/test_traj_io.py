"""Trajectory files: TUM/KITTI/EuRoC round trips, detection, evo can read ours, bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ecsv_recon.errors import InputError, UserError
from ecsv_recon.traj.io import Trajectory, detect_format, read_trajectory, write_trajectory
from ecsv_recon.traj.synthetic import drive_trajectory


def _gt(n: int = 60) -> Trajectory:
    tr = drive_trajectory(n=n, length_m=50.0, seed=3)
    tr.timestamps = 1403636579.76355 + tr.timestamps  # EuRoC-like absolute times
    return tr


def _assert_same(a: Trajectory, b: Trajectory, t_atol: float = 1e-8) -> None:
    assert len(a) == len(b)
    np.testing.assert_allclose(a.timestamps, b.timestamps, atol=t_atol, rtol=0)
    np.testing.assert_allclose(a.T_wc, b.T_wc, atol=1e-8, rtol=0)


@pytest.mark.parametrize("fmt,name", [("tum", "x.tum"), ("tum", "x.txt"), ("euroc", "data.csv"), ("kitti", "x.kitti")])
def test_round_trip(tmp_path: Path, fmt: str, name: str) -> None:
    gt = _gt()
    p = tmp_path / name
    write_trajectory(p, gt, fmt, times_path=tmp_path / "times.txt" if fmt == "kitti" else None)
    assert detect_format(p) == fmt
    back = read_trajectory(p, times=tmp_path / "times.txt" if fmt == "kitti" else None)
    # EuRoC stores integer nanoseconds of ~1.4e9 s: float64 keeps ~0.2 us of that
    _assert_same(gt, back, t_atol=1e-6 if fmt == "euroc" else 1e-8)
    assert back.timed and back.name == p.stem


def test_kitti_without_times_is_indexed(tmp_path: Path) -> None:
    gt = _gt(10)
    write_trajectory(tmp_path / "a.txt", gt, "kitti")
    back = read_trajectory(tmp_path / "a.txt")
    assert not back.timed
    np.testing.assert_array_equal(back.timestamps, np.arange(10))
    np.testing.assert_allclose(back.T_wc, gt.T_wc, atol=1e-8)


def test_kitti_13_columns_take_the_timestamp(tmp_path: Path) -> None:
    gt = _gt(5)
    rows = [f"{t:.6f} " + " ".join(f"{v:.12f}" for v in T[:3].ravel()) for t, T in zip(gt.timestamps, gt.T_wc)]
    (tmp_path / "k.txt").write_text("\n".join(rows) + "\n")
    back = read_trajectory(tmp_path / "k.txt", "kitti")
    assert back.timed
    np.testing.assert_allclose(back.timestamps, gt.timestamps, atol=1e-6)


def test_nan_rows_survive_kitti_and_are_dropped_from_tum(tmp_path: Path) -> None:
    gt = _gt(8)
    gt.T_wc[[2, 5]] = np.nan
    write_trajectory(tmp_path / "a.kitti", gt)
    back = read_trajectory(tmp_path / "a.kitti")
    assert len(back) == 8 and list(np.nonzero(~back.valid)[0]) == [2, 5]
    write_trajectory(tmp_path / "a.tum", gt)
    assert len(read_trajectory(tmp_path / "a.tum")) == 6
    write_trajectory(tmp_path / "b.tum", gt, drop_invalid=False)
    back = read_trajectory(tmp_path / "b.tum")
    assert len(back) == 8 and int((~back.valid).sum()) == 2


def test_evo_reads_our_files(tmp_path: Path) -> None:
    from evo.tools import file_interface as fi

    gt = _gt(30)
    write_trajectory(tmp_path / "a.tum", gt)
    write_trajectory(tmp_path / "a.kitti", gt)
    write_trajectory(tmp_path / "a.csv", gt)
    t = fi.read_tum_trajectory_file(str(tmp_path / "a.tum"))
    np.testing.assert_allclose(np.stack(t.poses_se3), gt.T_wc, atol=1e-8)
    np.testing.assert_allclose(t.timestamps, gt.timestamps, atol=1e-8)
    k = fi.read_kitti_poses_file(str(tmp_path / "a.kitti"))
    np.testing.assert_allclose(np.stack(k.poses_se3), gt.T_wc, atol=1e-8)
    e = fi.read_euroc_csv_trajectory(str(tmp_path / "a.csv"))
    np.testing.assert_allclose(np.stack(e.poses_se3), gt.T_wc, atol=1e-8)
    np.testing.assert_allclose(e.timestamps, gt.timestamps, atol=1e-6)


def test_euroc_ground_truth_with_extra_columns(tmp_path: Path) -> None:
    """The EuRoC state_groundtruth_estimate0/data.csv layout (17 columns)."""
    text = (
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
        "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
        "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n"
        "1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152,"
        "-0.027876,0.033207,0.800006,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593\n"
        "1403636580843555328,4.688177,-1.786770,0.787350,0.534640,-0.152990,-0.826976,-0.082863,"
        "-0.029272,0.033992,0.804904,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593\n"
    )
    (tmp_path / "data.csv").write_text(text)
    tr = read_trajectory(tmp_path / "data.csv")
    assert len(tr) == 2
    assert tr.timestamps[0] == pytest.approx(1403636580.838555648, abs=1e-6)
    np.testing.assert_allclose(tr.positions[0], [4.688319, -1.786938, 0.783338])
    from scipy.spatial.transform import Rotation

    q = np.array([-0.153029, -0.827383, -0.082152, 0.534108])
    np.testing.assert_allclose(tr.T_wc[0, :3, :3], Rotation.from_quat(q / np.linalg.norm(q)).as_matrix(), atol=1e-12)


GOOD_TUM = "0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    "text,fmt,match",
    [
        ("0.0 0 0 0 0 0 0 1\n0.1 1 0 abc 0 0 0 1\n", "tum", "line 2: pose row is not numeric"),
        ("0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 1\n", "tum", "line 2: expected 8 columns"),
        ("# c\n0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 2\n", "tum", "line 3: quaternion is not unit"),
        ("0.0 0 0 0 0 0 0 1\n0.0 1 0 0 0 0 0 1\n", "tum", "line 2: timestamps are not strictly increasing"),
        ("0.2 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n", "tum", "line 2: timestamps are not strictly increasing"),
        ("0.0 inf 0 0 0 0 0 1\n", "tum", "line 1: pose row contains inf"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n", "kitti", "line 2: not a rigid pose"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", "kitti", "line 2: expected 12 columns"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n-1 0 0 0 0 1 0 0 0 0 1 0\n", "kitti", "line 2: not a rigid pose"),
        ("#h\n1,0,0,0,1,0,0,0\n2,0,0,0,0.5,0,0,0\n", "euroc", "line 3: quaternion is not unit"),
        ("# only comments\n\n", "tum", "no pose rows"),
        ("0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n", "euroc", "line 1: space-separated values"),  # was "no pose rows"
    ],
)
def test_bad_files_name_file_and_line(tmp_path: Path, text: str, fmt: str, match: str) -> None:
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as ei:
        read_trajectory(p, fmt)
    assert str(p) in str(ei.value)


def test_missing_and_undetectable_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        read_trajectory(tmp_path / "nope.tum")
    with pytest.raises(InputError, match="is not a regular file"):
        read_trajectory("/dev/null")
    (tmp_path / "x.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="cannot tell the trajectory format"):
        read_trajectory(tmp_path / "x.txt")
    (tmp_path / "ok.txt").write_text(GOOD_TUM)
    with pytest.raises(UserError, match="unknown trajectory format"):
        read_trajectory(tmp_path / "ok.txt", "bogus")
    with pytest.raises(InputError, match="has 1 timestamps but"):
        (tmp_path / "t.txt").write_text("0.0\n")
        (tmp_path / "k.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n")
        read_trajectory(tmp_path / "k.txt", times=tmp_path / "t.txt")


def test_shared_kitti_clip_reads(kitti_clip: Path) -> None:
    tr = read_trajectory(kitti_clip / "poses.txt", times=kitti_clip / "times.txt")
    assert len(tr) == 51 and tr.timed and tr.valid.all()
    assert tr.path_length() == pytest.approx(59.86, abs=0.01)


def test_extension_wins_and_commas_in_tum_are_refused(tmp_path: Path) -> None:
    """A comma-separated ``x.tum`` was read as EuRoC (ns times, scalar-first quaternion)."""
    p = tmp_path / "x.tum"
    p.write_text("0.0,0,0,0,0,0,0,1\n0.1,1,0,0,0,0,0,1\n")
    assert detect_format(p) == "tum"
    with pytest.raises(InputError, match="line 1: comma-separated values, but TUM rows") as ei:
        read_trajectory(p)
    assert str(p) in str(ei.value)
    assert len(read_trajectory(p, "euroc")) == 2  # the format given wins


def test_bom_is_dropped_and_binary_is_one_line(tmp_path: Path) -> None:
    """A UTF-8 byte-order mark made line 1 "not numeric"; a binary file raised UnicodeDecodeError."""
    (tmp_path / "bom.tum").write_bytes(b"\xef\xbb\xbf" + GOOD_TUM.encode())
    assert len(read_trajectory(tmp_path / "bom.tum")) == 2
    (tmp_path / "bom.txt").write_bytes(b"\xef\xbb\xbf" + GOOD_TUM.encode())  # detection reads it too
    assert detect_format(tmp_path / "bom.txt") == "tum"
    (tmp_path / "k.kitti").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n")
    (tmp_path / "times.txt").write_bytes(b"\xef\xbb\xbf0.0\n0.1\n")
    assert read_trajectory(tmp_path / "k.kitti", times=tmp_path / "times.txt").timestamps[1] == 0.1
    for name in ("bin.tum", "bin.txt"):
        (tmp_path / name).write_bytes(b"\x7fELF\x02\x01\x01\x00" + bytes(range(256)))
        with pytest.raises(InputError, match="is not UTF-8 text") as ei:
            read_trajectory(tmp_path / name)
        assert str(tmp_path / name) in str(ei.value) and "\n" not in str(ei.value)


def test_directory_is_named_as_one(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="is a directory, not a trajectory file"):
        read_trajectory(tmp_path)
    with pytest.raises(InputError, match="is a directory"):
        detect_format(tmp_path)


def test_a_times_file_of_another_length_names_the_pose_file(tmp_path):
    """Audit of session 20: ``eval-traj X.kitti GT --est-times T`` said "the sequence has 12
    frames" where there is no sequence, only X.kitti's rows."""
    import numpy as np
    import pytest

    from ecsv_recon.errors import InputError
    from ecsv_recon.traj.io import Trajectory, read_trajectory, write_trajectory

    T = np.repeat(np.eye(4)[None], 4, axis=0)
    write_trajectory(tmp_path / "est.kitti", Trajectory(np.arange(4.0), T, timed=False), "kitti")
    (tmp_path / "t3.txt").write_text("0.0\n0.1\n0.2\n")
    with pytest.raises(InputError, match=r"t3.txt: has 3 timestamps but .*est.kitti has 4 pose rows"):
        read_trajectory(tmp_path / "est.kitti", "kitti", tmp_path / "t3.txt")
