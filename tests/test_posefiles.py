"""One home for pose files (issue #12): every writer of TUM/KITTI files in the project goes
through ecsv_recon.traj.io, with one quaternion sign and one orthonormalisation, and
write -> read gives the same T_wc within 1e-9 (NaN rows for frames without a pose survive
where the format keeps them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ecsv_recon.export.poses import write_pose_exports
from ecsv_recon.geometry import rotation_error
from ecsv_recon.poses.result import PoseResult, load_pose_result, write_pose_result
from ecsv_recon.traj.io import (Trajectory, format_trajectory, read_kitti_poses, read_trajectory,
                                write_kitti_poses, write_trajectory)


def _poses(n: int = 40, seed: int = 0, scale: float = 1000.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.uniform(-scale, scale, (n, 3))
    return T


def _times(n: int) -> np.ndarray:
    return 1403636579.5 + 0.05 * np.arange(n)


@pytest.mark.parametrize("fmt", ["tum", "kitti", "euroc"])
def test_trajectory_round_trip_1e9(tmp_path: Path, fmt: str):
    T = _poses()
    ts = _times(len(T))
    p = write_trajectory(tmp_path / f"a.{ {'euroc': 'csv'}.get(fmt, fmt)}", Trajectory(ts, T), fmt,
                         times_path=tmp_path / "times.txt" if fmt == "kitti" else None)
    back = read_trajectory(p, fmt, times=tmp_path / "times.txt" if fmt == "kitti" else None)
    np.testing.assert_allclose(back.T_wc, T, atol=1e-9, rtol=0)
    np.testing.assert_allclose(back.timestamps, ts, atol=1e-6 if fmt == "euroc" else 1e-9, rtol=0)


def test_nan_rows_survive_kitti_and_tum_when_kept(tmp_path: Path):
    T = _poses(12)
    T[[0, 5, 11]] = np.nan
    ts = _times(12)
    write_trajectory(tmp_path / "a.kitti", Trajectory(ts, T))
    k = read_trajectory(tmp_path / "a.kitti")
    assert list(np.nonzero(~k.valid)[0]) == [0, 5, 11]
    np.testing.assert_allclose(k.T_wc[k.valid], T[k.valid], atol=1e-9, rtol=0)
    write_trajectory(tmp_path / "b.tum", Trajectory(ts, T), drop_invalid=False)
    t = read_trajectory(tmp_path / "b.tum")
    assert list(np.nonzero(~t.valid)[0]) == [0, 5, 11]
    np.testing.assert_allclose(t.timestamps, ts, atol=1e-9, rtol=0)
    # the default TUM file leaves them out (TUM is associated by timestamp)
    assert len(read_trajectory(write_trajectory(tmp_path / "c.tum", Trajectory(ts, T)))) == 9


def test_every_writer_round_trips(tmp_path: Path):
    """export/poses.py, poses/result.py and the generic-layout writer write the same numbers."""
    n = 15
    T = _poses(n, seed=2)
    ts = _times(n)
    valid = np.ones(n, bool)
    valid[[3, 9]] = False
    T_nan = T.copy()
    T_nan[~valid] = np.nan
    tum, kitti, times = write_pose_exports(tmp_path / "export", T, ts, valid)
    kit = read_trajectory(kitti, "kitti", times=times)
    np.testing.assert_allclose(kit.T_wc[valid], T[valid], atol=1e-9, rtol=0)
    assert list(np.nonzero(~kit.valid)[0]) == [3, 9]
    tu = read_trajectory(tum, "tum")
    np.testing.assert_allclose(tu.T_wc, T[valid], atol=1e-9, rtol=0)
    np.testing.assert_allclose(tu.timestamps, ts[valid], atol=1e-9, rtol=0)
    res = PoseResult("orbslam3", T_nan, valid, ["OK"] * n, [(0, n - 1)])
    paths = write_pose_result(res, tmp_path / "run", ts)
    back = load_pose_result(tmp_path / "run", "orbslam3")
    np.testing.assert_allclose(back.T_wc[valid], T[valid], atol=1e-9, rtol=0)
    assert np.isnan(back.T_wc[~valid]).all()
    np.testing.assert_allclose(read_trajectory(paths["tum"]).T_wc, T[valid], atol=1e-9, rtol=0)
    assert paths["kitti"].read_text() == kitti.read_text()  # one formatter: the same bytes
    write_kitti_poses(tmp_path / "poses.txt", T)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "poses.txt", expected=n), T, atol=1e-9, rtol=0)


def test_one_quaternion_sign_and_one_orthonormalisation(tmp_path: Path):
    T = _poses(30, seed=4)
    # a rotation printed by someone else with few digits: 1e-5 off orthonormal
    T[0, :3, :3] += 1e-5 * np.random.default_rng(1).standard_normal((3, 3))
    assert 1e-6 < rotation_error(T[0, :3, :3]) < 1e-3
    ts = _times(30)
    text = format_trajectory(Trajectory(ts, T), "tum")
    rows = [l.split() for l in text.splitlines() if not l.startswith("#")]
    assert all(float(r[7]) >= 0 for r in rows)  # qw >= 0 in every row
    csv = format_trajectory(Trajectory(ts, T), "euroc")
    assert all(float(l.split(",")[4]) >= 0 for l in csv.splitlines()[1:])
    write_trajectory(tmp_path / "a.tum", Trajectory(ts, T))
    write_trajectory(tmp_path / "a.kitti", Trajectory(ts, T))
    a, b = read_trajectory(tmp_path / "a.tum"), read_trajectory(tmp_path / "a.kitti")
    assert max(rotation_error(R) for R in b.T_wc[:, :3, :3]) < 1e-12  # written orthonormalised
    np.testing.assert_allclose(a.T_wc, b.T_wc, atol=1e-9, rtol=0)  # both formats: the same rotation


def test_kitti_row_count_must_match(tmp_path: Path):
    write_kitti_poses(tmp_path / "p.txt", _poses(5))
    with pytest.raises(Exception, match="has 5 pose rows but the sequence has 4 frames"):
        read_kitti_poses(tmp_path / "p.txt", expected=4)
    with pytest.raises(Exception, match="has 5 pose rows but the sequence has 6 frames"):
        read_kitti_poses(tmp_path / "p.txt", expected=6)


def test_mixed_nan_row_is_an_error(tmp_path: Path):
    (tmp_path / "p.kitti").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 nan 0 1 0 0 0 0 1 0\n")
    with pytest.raises(Exception, match="line 2: pose row mixes nan and numbers"):
        read_trajectory(tmp_path / "p.kitti")


@pytest.mark.parametrize("fmt,text,match", [
    ("kitti", "1 0 0 1e300 0 1 0 0 0 0 1 0\n", "line 1: position out of range"),
    ("tum", "0.0 0 2e9 0 0 0 0 1\n", "line 1: position out of range"),
    # a data row whose timestamp was mangled is not a header line to skip
    ("euroc", "#timestamp,x,y,z,qw,qx,qy,qz\nabc,0,0,0,1,0,0,0\n1000,0,0,0,1,0,0,0\n", "line 2: pose row is not numeric"),
])
def test_out_of_range_and_mangled_rows(tmp_path: Path, fmt: str, text: str, match: str):
    (tmp_path / "p.txt").write_text(text)
    with pytest.raises(Exception, match=match):
        read_trajectory(tmp_path / "p.txt", fmt)


def test_euroc_header_without_hash_is_skipped(tmp_path: Path):
    (tmp_path / "p.csv").write_text("timestamp,x,y,z,qw,qx,qy,qz\n1000,0,0,0,1,0,0,0\n2000,1,0,0,1,0,0,0\n")
    assert len(read_trajectory(tmp_path / "p.csv")) == 2


def _tum_of(seq, path: Path, shift_s: float = 0.0, frames=None) -> None:
    frames = range(len(seq)) if frames is None else frames
    T = np.asarray(seq.gt_poses)[list(frames)]
    t = np.asarray(seq.timestamps, np.float64)[list(frames)] + shift_s
    write_trajectory(path, Trajectory(t, T), "tum")


def test_a_pose_file_matches_frames_within_10_ms_and_never_the_neighbouring_frame(tiny_seq, tmp_path: Path):
    """Audit of session 20: a TUM file 0.06 s late on a 10 Hz clip gave every frame the previous
    frame's pose without a word (the match allowed half a frame interval)."""
    from ecsv_recon.errors import InputError
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.ttt.posesource import load_sequence_poses, match_tolerance

    seq = open_sequence(tiny_seq)
    dt = float(np.median(np.diff(seq.timestamps)))
    assert match_tolerance(np.asarray(seq.timestamps)) == min(0.01, dt / 4)
    _tum_of(seq, tmp_path / "close.tum", shift_s=0.004)
    T, _ = load_sequence_poses(seq, tmp_path / "close.tum")
    np.testing.assert_allclose(T, seq.gt_poses, atol=1e-9)
    _tum_of(seq, tmp_path / "late.tum", shift_s=0.6 * dt)  # nearer the next frame than its own
    with pytest.raises(InputError, match="no pose timestamp .* within .* ms of a frame"):
        load_sequence_poses(seq, tmp_path / "late.tum")


def test_a_13_column_kitti_file_numbered_by_frame_is_read_by_row(tiny_seq, tmp_path: Path):
    """Audit of session 20: a KITTI file whose 13th (first) column is the frame number was
    matched as seconds, giving frame 10 of a 10 Hz clip row 1's pose."""
    from ecsv_recon.errors import InputError
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.ttt.posesource import load_sequence_poses

    seq = open_sequence(tiny_seq)
    assert not np.allclose(seq.timestamps, np.arange(len(seq)))  # else index and time read the same
    rows = [f"{i} " + " ".join(f"{v:.15g}" for v in T[:3].ravel()) for i, T in enumerate(seq.gt_poses)]
    (tmp_path / "idx.kitti").write_text("\n".join(rows) + "\n")
    T, _ = load_sequence_poses(seq, tmp_path / "idx.kitti")
    np.testing.assert_allclose(T, seq.gt_poses, atol=1e-9)
    (tmp_path / "short.kitti").write_text("\n".join(rows[:-1]) + "\n")
    with pytest.raises(InputError, match="numbered by frame"):
        load_sequence_poses(seq, tmp_path / "short.kitti")
