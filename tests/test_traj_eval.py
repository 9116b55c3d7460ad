"""evaluate(): known SE3/Sim3 recovered, known noise gives the known APE, association,
counts of dropped rows, degenerate input, and equality with the evo_ape/evo_rpe commands."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ecsv_recon.errors import UserError
from ecsv_recon.traj.evaluate import evaluate
from ecsv_recon.traj.io import Trajectory, read_trajectory, write_trajectory
from ecsv_recon.traj.synthetic import drive_trajectory, random_rotation, similarity_inverse_applied

EVO_BIN = Path(sys.executable).parent


@pytest.mark.parametrize("angle", [1e-3, 0.3, 3.0])
@pytest.mark.parametrize("t_norm", [0.01, 5.0, 2000.0])
def test_se3_recovered(angle: float, t_norm: float) -> None:
    gt = drive_trajectory(n=120, length_m=80.0, seed=1)
    R = random_rotation(angle, seed=int(angle * 1000))
    t = np.array([0.6, -0.3, 0.74]) / np.linalg.norm([0.6, -0.3, 0.74]) * t_norm
    est = similarity_inverse_applied(gt, R, t, 1.0)
    r = evaluate(est, gt, align="se3")
    np.testing.assert_allclose(r.align_R, R, atol=1e-9)
    np.testing.assert_allclose(r.align_t, t, atol=1e-9 * max(1.0, t_norm))
    assert r.align_scale == 1.0
    assert r.ape_trans_m.rmse < 1e-8 * max(1.0, t_norm)
    assert r.ape_rot_deg.max < 1e-5
    assert r.rpe_trans_m.max < 1e-8 * max(1.0, t_norm)


@pytest.mark.parametrize("scale", [0.01, 0.7, 1.0, 40.0])
def test_sim3_recovered(scale: float) -> None:
    gt = drive_trajectory(n=120, length_m=80.0, seed=2)
    R = random_rotation(1.2, seed=7)
    t = np.array([3.0, -1.0, 12.0])
    est = similarity_inverse_applied(gt, R, t, scale)
    r = evaluate(est, gt, align="sim3")
    np.testing.assert_allclose(r.align_scale, scale, rtol=1e-9)
    np.testing.assert_allclose(r.align_R, R, atol=1e-9)
    np.testing.assert_allclose(r.align_t, t, atol=1e-8)
    assert r.ape_trans_m.rmse < 1e-8
    # KITTI-type errors are computed on the scale-corrected estimate
    assert r.kitti_short.t_rel_pct < 1e-6
    # a scale of 100x or more either way is most likely a unit mix-up (mm against m), and said so
    assert any("different units" in n for n in r.notes) == (scale == 0.01)
    # SE3 alone cannot fix the scale: the error is large
    if abs(scale - 1.0) > 0.1:
        assert evaluate(est, gt, align="se3").ape_trans_m.rmse > 1.0


def test_origin_and_none_alignment() -> None:
    gt = drive_trajectory(n=50, length_m=30.0, seed=4)
    R = random_rotation(0.4, seed=1)
    t = np.array([1.0, 2.0, 3.0])
    est = similarity_inverse_applied(gt, R, t, 1.0)
    r = evaluate(est, gt, align="origin")
    np.testing.assert_allclose(r.align_R, R, atol=1e-9)
    np.testing.assert_allclose(r.align_t, t, atol=1e-9)
    assert r.ape_trans_m.rmse < 1e-9
    r0 = evaluate(est, gt, align="none")
    np.testing.assert_array_equal(r0.align_R, np.eye(3))
    expected = np.linalg.norm(est.positions - gt.positions, axis=1)
    np.testing.assert_allclose(r0.ape_trans_m.rmse, np.sqrt(np.mean(expected**2)), rtol=1e-12)


@pytest.mark.parametrize("sigma", [0.01, 0.2])
def test_known_noise_gives_known_ape(sigma: float) -> None:
    """Isotropic N(0, sigma^2) per axis: APE rmse -> sigma * sqrt(3) (minus 6 dof of the fit)."""
    n = 2000
    gt = drive_trajectory(n=n, length_m=500.0, seed=5)
    est = Trajectory(gt.timestamps, gt.T_wc.copy())
    est.T_wc[:, :3, 3] += np.random.default_rng(0).normal(0.0, sigma, (n, 3))
    r = evaluate(est, gt, align="se3")
    expected = sigma * np.sqrt(3.0 * (n - 2) / n)
    assert r.ape_trans_m.rmse == pytest.approx(expected, rel=0.03)
    # RPE over 1 frame differences two independent noises: sqrt(2) * sigma * sqrt(3)
    assert r.rpe_trans_m.rmse == pytest.approx(sigma * np.sqrt(6.0), rel=0.04)


def test_timestamp_association_with_offsets() -> None:
    """GT at 100 Hz; estimate at 20 Hz with +-4 ms jitter, one lost frame, an extra row."""
    gt = drive_trajectory(n=1000, length_m=100.0, rate_hz=100.0, seed=6)
    idx = np.arange(0, 1000, 5)
    rng = np.random.default_rng(1)
    t_est = gt.timestamps[idx] + rng.uniform(-0.004, 0.004, idx.size)
    est = Trajectory(t_est, gt.T_wc[idx].copy())
    est.T_wc[10] = np.nan  # a frame without pose
    extra = Trajectory(np.r_[est.timestamps, 50.0], np.concatenate([est.T_wc, gt.T_wc[-1:]]))
    r = evaluate(extra, gt, align="se3")
    assert r.association == "timestamp"
    assert r.n_matched == idx.size - 1
    assert r.est_without_pose == 1 and r.est_unmatched == 1
    assert r.gt_unmatched == 1000 - (idx.size - 1)
    assert r.ape_trans_m.rmse < 1e-9  # matched to the exact GT rows
    np.testing.assert_allclose(r.timestamps, gt.timestamps[np.delete(idx, 10)])
    # a constant clock offset is undone by time_offset
    shifted = Trajectory(t_est + 20.5, gt.T_wc[idx].copy())
    with pytest.raises(UserError, match="match"):
        evaluate(shifted, gt)
    r2 = evaluate(shifted, gt, time_offset=-20.5)
    assert r2.n_matched == idx.size and r2.ape_trans_m.rmse < 1e-9
    # a tighter max_time_diff loses the jittered matches
    r3 = evaluate(est, gt, max_time_diff=0.001)
    assert r3.n_matched < idx.size / 2


def test_index_association_counts_and_nan_rows() -> None:
    gt = drive_trajectory(n=40, length_m=30.0, seed=8)
    est = Trajectory.from_poses(gt.T_wc[:35].copy())  # no timestamps: by index
    est.T_wc[[3, 4]] = np.nan
    g2 = Trajectory(gt.timestamps, gt.T_wc.copy())
    g2.T_wc[20] = np.nan
    r = evaluate(est, g2, associate="index")  # "auto" refuses: one has timestamps, the other not
    assert r.association == "index"
    assert r.n_matched == 35 - 2 - 1
    assert (r.est_without_pose, r.est_unmatched) == (2, 1)
    assert (r.gt_without_pose, r.gt_unmatched) == (1, 40 - 1 - 32)
    assert r.ape_trans_m.rmse < 1e-9
    assert any("index" in n for n in r.notes)


def test_degenerate_inputs_are_clear_errors() -> None:
    gt = drive_trajectory(n=10, length_m=10.0, seed=9)
    one = gt.subset(np.array([0]))
    with pytest.raises(UserError, match="need at least 2"):
        evaluate(one, gt)
    line = Trajectory(gt.timestamps, gt.T_wc.copy())
    line.T_wc[:, :3, 3] = np.outer(np.arange(10), [0, 0, 1.0])  # collinear positions
    with pytest.raises(UserError, match="degenerate") as info:
        evaluate(line, gt, align="se3")
    # the library names its parameter, never a CLI flag (the CLI words its own: test_traj_cli)
    assert str(info.value).endswith("use align='origin' or align='none'") and "--" not in str(info.value)
    assert evaluate(line, gt, align="origin").n_matched == 10
    still = Trajectory(gt.timestamps, np.tile(np.eye(4), (10, 1, 1)))
    with pytest.raises(UserError, match="degenerate"):
        evaluate(still, gt, align="sim3")
    for bad in (dict(align="xyz"), dict(associate="nearest"), dict(rpe_delta_frames=0)):
        with pytest.raises(UserError):
            evaluate(gt, gt, **bad)


def test_rpe_per_metres_and_to_dict_is_json() -> None:
    gt = drive_trajectory(n=200, length_m=100.0, seed=10)
    est = Trajectory(gt.timestamps, gt.T_wc.copy())
    est.T_wc[:, :3, 3] *= 1.02
    r = evaluate(est, gt, align="none", rpe_delta_m=10.0, rpe_delta_frames=5)
    # every 10 m segment is 2 % too long: translation error 0.2 m
    assert r.rpe_trans_m_per_delta_m.mean == pytest.approx(0.2, rel=0.06)
    assert r.rpe_trans_m.mean == pytest.approx(0.02 * 5 * 100.0 / 199, rel=0.02)
    d = json.loads(json.dumps(r.to_dict()))
    assert d["counts"]["matched"] == 200 and d["rpe"]["delta_m"] == 10.0
    # a distance longer than the whole path: no RPE and a note (evo's FilterException escaped)
    far = evaluate(est, gt, align="none", rpe_delta_m=150.0)
    assert far.rpe_trans_m_per_delta_m is None and any("150.0 m apart" in n for n in far.notes)


# ------------------------------------------------------------------ against the evo CLI


def _evo(tool: str, args: list[str], tmp_path: Path) -> dict:
    exe = EVO_BIN / tool
    if not exe.exists():
        pytest.skip(f"{tool} not installed next to the interpreter")
    zp = tmp_path / f"{tool}_{len(list(tmp_path.iterdir()))}.zip"
    env = dict(os.environ, HOME=str(tmp_path), MPLBACKEND="Agg")
    subprocess.run([str(exe), *args, "--save_results", str(zp), "--no_warnings"],
                   check=True, capture_output=True, env=env, cwd=tmp_path, timeout=120)
    with zipfile.ZipFile(zp) as z:
        return json.loads(z.read("stats.json"))


def _noisy_copy(gt: Trajectory, sigma: float, seed: int, dt: float = 0.0) -> Trajectory:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    est = Trajectory(gt.timestamps + dt, gt.T_wc.copy(), gt.timed)
    est.T_wc[:, :3, 3] += rng.normal(0, sigma, (len(gt), 3))
    dR = Rotation.from_rotvec(rng.normal(0, 0.01, (len(gt), 3))).as_matrix()
    est.T_wc[:, :3, :3] = est.T_wc[:, :3, :3] @ dR
    return est


def _close(ours, evo_stats: dict) -> None:
    for k in ("rmse", "mean", "median", "std", "min", "max"):
        assert getattr(ours, k) == pytest.approx(evo_stats[k], rel=1e-6, abs=1e-9), k


def test_equals_evo_ape_kitti_on_shared_clip(tmp_path: Path, kitti_clip: Path) -> None:
    gt = read_trajectory(kitti_clip / "poses.txt")
    est = _noisy_copy(gt, 0.05, seed=11)
    write_trajectory(tmp_path / "est.kitti", est)
    ours = evaluate(read_trajectory(tmp_path / "est.kitti"), gt, align="se3")
    _close(ours.ape_trans_m, _evo("evo_ape", ["kitti", str(kitti_clip / "poses.txt"), "est.kitti", "-a"], tmp_path))
    ours = evaluate(read_trajectory(tmp_path / "est.kitti"), gt, align="sim3")
    _close(ours.ape_trans_m, _evo("evo_ape", ["kitti", str(kitti_clip / "poses.txt"), "est.kitti", "-as"], tmp_path))


def _tum_pair(tmp_path: Path) -> tuple[Trajectory, Trajectory]:
    gt = drive_trajectory(n=150, length_m=90.0, seed=12)
    est = _noisy_copy(gt, 0.1, seed=13, dt=0.004)
    est = est.subset(np.r_[0:60, 70:150])  # a gap
    write_trajectory(tmp_path / "gt.tum", gt)
    write_trajectory(tmp_path / "est.tum", est)
    return read_trajectory(tmp_path / "est.tum"), read_trajectory(tmp_path / "gt.tum")


def test_equals_evo_ape_and_rpe_tum(tmp_path: Path) -> None:
    e, g = _tum_pair(tmp_path)
    r = evaluate(e, g, align="se3", rpe_delta_frames=3)
    assert r.n_matched == 140
    _close(r.ape_trans_m, _evo("evo_ape", ["tum", "gt.tum", "est.tum", "-a"], tmp_path))
    _close(r.rpe_trans_m, _evo("evo_rpe", ["tum", "gt.tum", "est.tum", "-a", "-d", "3", "-u", "f"], tmp_path))


@pytest.mark.slow
def test_equals_evo_rotation_errors_tum(tmp_path: Path) -> None:
    e, g = _tum_pair(tmp_path)
    r = evaluate(e, g, align="sim3", rpe_delta_frames=3, rpe_delta_m=10.0)
    _close(r.ape_rot_deg, _evo("evo_ape", ["tum", "gt.tum", "est.tum", "-as", "-r", "angle_deg"], tmp_path))
    _close(r.rpe_rot_deg,
           _evo("evo_rpe", ["tum", "gt.tum", "est.tum", "-as", "-d", "3", "-u", "f", "-r", "angle_deg"], tmp_path))
    _close(r.rpe_trans_m_per_delta_m,
           _evo("evo_rpe", ["tum", "gt.tum", "est.tum", "-as", "-d", "10", "-u", "m"], tmp_path))


def test_straight_drive_rotation_error_is_the_orientations_not_the_noise_roll() -> None:
    """GT on a straight line, an estimate with exact orientations and 5 mm of position noise:
    the position fit picks a roll about the line from the noise (degrees); the reported
    rotation APE is the orientations' error (0 here), with a note; the translation APE is
    the position fit's."""
    from ecsv_recon.geometry import make_pose

    n = 30
    rng = np.random.default_rng(0)
    T = np.stack([make_pose(np.eye(3), [0.01 * np.sin(i), 0.0, 0.5 * i]) for i in range(n)])
    gt = Trajectory(np.arange(n) * 0.1, T, True, "gt")
    noisy = T.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.005, (n, 3))
    est = Trajectory(gt.timestamps, noisy, True, "est")
    r = evaluate(est, gt, align="se3")
    R_al = r.align_R
    roll = np.degrees(np.arccos(np.clip((np.trace(R_al) - 1) / 2, -1, 1)))
    assert roll > 1.0  # the position fit's own rotation: noise
    assert r.ape_rot_deg.rmse == pytest.approx(roll, rel=1e-9)  # evo's figure: the alignment's rotation
    assert r.ape_rot_line_deg.max < 0.05 * roll  # the second, line-corrected figure
    assert r.to_dict()["ape_rotation_line_corrected_deg"]["max"] == r.ape_rot_line_deg.max
    assert any("close to a line" in n for n in r.notes)
    assert r.ape_trans_m.rmse < 0.01
    curved = drive_trajectory(n=120, length_m=80.0, seed=1)  # not a line: no turn, no note
    rc = evaluate(curved, curved, align="se3")
    assert not any("close to a line" in n for n in rc.notes) and rc.ape_rot_line_deg is None
    assert rc.to_dict()["ape_rotation_line_corrected_deg"] is None


def test_rotation_ape_is_evos_on_both_sides_of_the_straight_path_threshold() -> None:
    """The main rotation APE is the alignment's (evo's) whether or not the path counts as
    straight: it was replaced by the line-corrected value below a 5 % spread and jumped there."""
    from scipy.spatial.transform import Rotation

    from ecsv_recon.traj.evaluate import LINE_SPREAD_RATIO

    n, rng = 60, np.random.default_rng(0)
    noise = rng.normal(0, 0.5, (n, 3))
    dR = Rotation.from_rotvec(rng.normal(0, np.radians(0.3), (n, 3))).as_matrix()
    for ratio in (0.97 * LINE_SPREAD_RATIO, 1.03 * LINE_SPREAD_RATIO):
        z = np.arange(n, dtype=float)
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, 2, 3] = z
        T[:, 0, 3] = np.sin(z / n * 2 * np.pi)
        P = T[:, :3, 3]
        sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
        T[:, 0, 3] *= ratio / (sv[1] / sv[0])  # set the spread ratio
        E = T.copy()
        E[:, :3, 3] += noise
        E[:, :3, :3] = E[:, :3, :3] @ dR
        t = np.arange(n) * 0.1
        r = evaluate(Trajectory(t, E), Trajectory(t, T))
        evo_style = np.degrees(Rotation.from_matrix(
            np.einsum("ij,njk->nik", r.align_R, E[:, :3, :3]).transpose(0, 2, 1) @ T[:, :3, :3]).magnitude())
        np.testing.assert_allclose(r.ape_rot_deg.rmse, np.sqrt(np.mean(evo_style**2)), rtol=1e-9)
        assert (r.ape_rot_line_deg is not None) == (ratio < LINE_SPREAD_RATIO)


def test_auto_association_refuses_rows_it_cannot_pair() -> None:
    """'auto' matched by row index when one side had no timestamps or the counts differed
    (240 rows vs 300: APE 25 m, exit 0); now a clear error, and equal untimed counts stay allowed."""
    from ecsv_recon.traj.evaluate import AssociationError

    gt = drive_trajectory(n=40, length_m=30.0, seed=8)
    untimed = Trajectory.from_poses(gt.T_wc[:30].copy(), name="est")
    with pytest.raises(AssociationError, match="'est' has no timestamps but") as ei:
        evaluate(untimed, gt)
    assert ei.value.untimed == ["est"] and "associate='index'" in str(ei.value)
    with pytest.raises(AssociationError, match="different row counts"):
        evaluate(untimed, Trajectory.from_poses(gt.T_wc.copy()))
    r = evaluate(Trajectory.from_poses(gt.T_wc.copy()), Trajectory.from_poses(gt.T_wc.copy()))
    assert r.association == "index" and any("row index" in n for n in r.notes)


def test_timestamp_association_is_one_to_one() -> None:
    """A tolerance above half the frame interval let two estimate rows share one GT pose
    (300 matched, 299 distinct GT rows, gt_unmatched 0): each pose now matches once."""
    gt = drive_trajectory(n=50, length_m=40.0, rate_hz=10.0, seed=3)
    est = Trajectory(gt.timestamps.copy(), gt.T_wc.copy())
    r = evaluate(est, gt, max_time_diff=0.2, time_offset=0.1)
    assert len(np.unique(r.gt_matched.timestamps)) == len(np.unique(r.est_aligned.timestamps)) == r.n_matched
    assert r.n_matched == 49 and r.gt_unmatched == 1 and r.est_unmatched == 1
    assert r.n_matched + r.gt_unmatched == r.n_gt and any("matched once" in n for n in r.notes)
    # GT row 49 keeps its nearest partner (est 48, 0 s away), not est 49 (0.1 s away)
    np.testing.assert_allclose(r.gt_matched.timestamps - r.est_aligned.timestamps, 0.1, atol=1e-9)


def test_nanosecond_timestamps_get_a_hint() -> None:
    gt = drive_trajectory(n=30, length_m=20.0, seed=4)
    ns = Trajectory(gt.timestamps * 1e9 + 1e18, gt.T_wc.copy(), name="ns")
    with pytest.raises(UserError, match="'ns' look like nanoseconds"):
        evaluate(ns, gt)
    with pytest.raises(UserError, match="look like nanoseconds"):
        evaluate(Trajectory(gt.timestamps * 1e9, gt.T_wc.copy()), gt)  # small ns values: by the time span
    shifted = Trajectory(gt.timestamps + 100.0, gt.T_wc.copy())
    with pytest.raises(UserError) as ei:
        evaluate(shifted, gt)
    assert "nanoseconds" not in str(ei.value)
    assert "do not overlap" in str(ei.value) and "time_offset" in str(ei.value)  # the fix, named


def test_match_error_names_the_paths(tmp_path: Path) -> None:
    gt = drive_trajectory(n=20, length_m=20.0, seed=5)
    write_trajectory(tmp_path / "gt.tum", gt)
    write_trajectory(tmp_path / "shifted.tum", Trajectory(gt.timestamps + 50.0, gt.T_wc))
    with pytest.raises(UserError) as ei:
        evaluate(read_trajectory(tmp_path / "shifted.tum"), read_trajectory(tmp_path / "gt.tum"))
    assert f"'{tmp_path / 'shifted.tum'}'" in str(ei.value) and f"'{tmp_path / 'gt.tum'}'" in str(ei.value)


@pytest.mark.parametrize("bad", [dict(rpe_delta_m=-5.0), dict(rpe_delta_m=0.0), dict(max_time_diff=-1.0),
                                 dict(max_time_diff=0.0), dict(max_time_diff=float("nan")),
                                 dict(time_offset=float("inf"))])
def test_numeric_parameters_out_of_range(bad: dict) -> None:
    """rpe_delta_m=-5 ended in evo's MetricsException (a traceback); 0 printed "RPE (0 m)"."""
    gt = drive_trajectory(n=20, length_m=20.0, seed=5)
    with pytest.raises(UserError, match=next(iter(bad))):
        evaluate(gt, gt, **bad)


def test_a_degenerate_alignment_names_the_trajectory_on_a_line_and_w2c_poses_get_a_note() -> None:
    """Audit of session 19: a straight GT was reported as the estimate's fault; an estimate
    written world-to-camera gave APE rotation 179 deg on KITTI 06 without a word."""
    gt = drive_trajectory(n=40, length_m=40.0, seed=3)
    line = Trajectory(gt.timestamps, gt.T_wc.copy(), name="straight")
    line.T_wc[:, :3, 3] = np.outer(np.arange(40), [0, 0, 1.0])
    with pytest.raises(UserError, match=r"positions of 'straight' are degenerate"):
        evaluate(gt, line)
    rng = np.random.default_rng(0)
    est = Trajectory(gt.timestamps, gt.T_wc.copy(), name="est")
    est.T_wc[:, :3, 3] += rng.normal(0, 0.05, (40, 3))
    assert not any("inverted" in n for n in evaluate(est, gt).notes)
    w2c = Trajectory(gt.timestamps, np.linalg.inv(est.T_wc), name="w2c")
    note = [n for n in evaluate(w2c, gt).notes if "inverted" in n]
    assert len(note) == 1 and "world-to-camera" in note[0]


def test_w2c_poses_of_a_nearly_straight_drive_get_the_note_too() -> None:
    """Audit of session 20: KITTI frames 10-17 written world-to-camera fit as well as the true
    poses after a half turn (APE 0.0182 against 0.0181 m), so no note came, beside 180 deg of
    rotation error."""
    rng = np.random.default_rng(4)
    n = 8
    T = np.repeat(np.eye(4)[None], n, axis=0)
    for i in range(n):
        yaw = 0.002 * i + rng.normal(0, 0.001)
        c, s = np.cos(yaw), np.sin(yaw)
        T[i, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        T[i, :3, 3] = [0.02 * i**2 / n + rng.normal(0, 0.01), rng.normal(0, 0.005), 0.9 * i]
    gt = Trajectory(np.arange(n) * 0.1, T, name="gt")
    est = Trajectory(gt.timestamps, T.copy(), name="est")
    est.T_wc[:, :3, 3] += rng.normal(0, 0.01, (n, 3))
    assert not any("inverted" in m for m in evaluate(est, gt).notes)
    w2c = Trajectory(gt.timestamps, np.linalg.inv(est.T_wc), name="w2c")
    r = evaluate(w2c, gt)
    assert r.ape_rot_deg.rmse > 90
    assert any("inverted" in m and "world-to-camera" in m for m in r.notes)
