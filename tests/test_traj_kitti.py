"""KITTI devkit relative errors on trajectories with a known constant drift."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ecsv_recon.traj.evaluate import evaluate
from ecsv_recon.traj.io import Trajectory, read_trajectory
from ecsv_recon.traj.kitti import KITTI_LENGTHS_M, kitti_relative_errors, segment_errors, short_segment_errors
from ecsv_recon.traj.synthetic import drive_trajectory, random_rotation, rot_y, straight_line


def _scaled(gt: Trajectory, factor: float) -> Trajectory:
    """Scale drift: every distance ``factor`` times too long (about the first pose)."""
    est = Trajectory(gt.timestamps, gt.T_wc.copy(), gt.timed, "scaled")
    est.T_wc[:, :3, 3] = gt.positions[0] + (gt.positions - gt.positions[0]) * factor
    return est


def test_one_percent_scale_drift_gives_one_percent() -> None:
    spacing = 0.05
    gt = straight_line(1000.0, spacing)  # 20001 poses
    k = kitti_relative_errors(gt.T_wc, _scaled(gt, 1.01).T_wc)
    # devkit: the segment ends at the first pose *beyond* L, so it is up to one spacing longer
    assert k.t_rel_pct == pytest.approx(1.0, abs=1.0 * spacing / 100.0 + 1e-9)
    assert k.r_rel_deg_per_100m == pytest.approx(0.0, abs=1e-6)
    # every start frame in steps of 10 and every length that fits
    assert k.n_segments == sum(len(range(0, int((1000 - L) / spacing), 10)) for L in KITTI_LENGTHS_M)
    for L, (n, t, r) in k.per_length.items():
        assert t == pytest.approx(1.0, abs=spacing / L + 1e-9)


def test_known_yaw_rate_gives_known_r_rel() -> None:
    """Orientation drifting by 1 deg per 100 m of path (positions exact): r_rel = 1 deg/100 m."""
    spacing = 0.05
    gt = straight_line(900.0, spacing)
    rate = np.radians(1.0) / 100.0  # rad per metre
    s = np.arange(len(gt)) * spacing
    est = Trajectory(gt.timestamps, gt.T_wc.copy())
    est.T_wc[:, :3, :3] = gt.T_wc[:, :3, :3] @ rot_y(rate * s)
    k = kitti_relative_errors(gt.T_wc, est.T_wc)
    assert k.r_rel_deg_per_100m == pytest.approx(1.0, abs=spacing / 100.0 + 1e-9)
    assert k.r_rel_deg_per_m == pytest.approx(0.01, rel=1e-3)


def test_curved_drive_scale_drift_and_invariance() -> None:
    gt = drive_trajectory(n=3000, length_m=1200.0, curvature=0.002, seed=3)
    est = _scaled(gt, 1.02)
    k = kitti_relative_errors(gt.T_wc, est.T_wc)
    # the error is 2 % of the chord; chords of S-curves are at most a few % shorter than arcs
    assert 1.9 < k.t_rel_pct <= 2.0 + 1e-9
    assert k.r_rel_deg_per_100m == pytest.approx(0.0, abs=1e-6)
    # a rigid change of the estimate's world frame changes nothing
    G = np.eye(4)
    G[:3, :3] = random_rotation(2.0, seed=1)
    G[:3, 3] = [100.0, -5.0, 30.0]
    k2 = kitti_relative_errors(gt.T_wc, G @ est.T_wc)
    assert k2.t_rel_pct == pytest.approx(k.t_rel_pct, rel=1e-9)
    assert k2.n_segments == k.n_segments


def test_segments_match_a_literal_devkit_loop() -> None:
    """Our vectorised loop against a line-by-line transcription of calcSequenceErrors."""
    gt = drive_trajectory(n=400, length_m=300.0, seed=5)
    rng = np.random.default_rng(0)
    est = gt.T_wc.copy()
    est[:, :3, 3] += np.cumsum(rng.normal(0, 0.02, (400, 3)), axis=0)
    est[:, :3, :3] = est[:, :3, :3] @ rot_y(np.cumsum(rng.normal(0, 1e-3, 400)))
    lengths = (50.0, 100.0, 200.0)
    dist = [0.0]
    for i in range(1, 400):
        dist.append(dist[-1] + float(np.linalg.norm(gt.T_wc[i, :3, 3] - gt.T_wc[i - 1, :3, 3])))
    ref = []
    for first in range(0, 400, 10):
        for L in lengths:
            last = next((i for i in range(first, 400) if dist[i] > dist[first] + L), -1)
            if last == -1:
                continue
            dg = np.linalg.inv(gt.T_wc[first]) @ gt.T_wc[last]
            de = np.linalg.inv(est[first]) @ est[last]
            E = np.linalg.inv(de) @ dg
            d = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
            ref.append((first, L, np.linalg.norm(E[:3, 3]) / L, np.arccos(max(min(d, 1.0), -1.0)) / L))
    ours = segment_errors(gt.T_wc, est, lengths, 10)
    assert [(a, b) for a, b, _, _ in ours] == [(a, b) for a, b, _, _ in ref]
    np.testing.assert_allclose([o[2:] for o in ours], [r[2:] for r in ref], rtol=1e-7, atol=1e-12)


def test_shared_clip_is_too_short_for_kitti_and_uses_short_segments(kitti_clip: Path) -> None:
    gt = read_trajectory(kitti_clip / "poses.txt", times=kitti_clip / "times.txt")
    assert gt.path_length() < 100.0
    est = _scaled(gt, 1.01)
    r = evaluate(est, gt, align="se3")
    assert r.kitti.n_segments == 0 and r.kitti.t_rel_pct is None
    assert any("shorter than 100 m" in n for n in r.notes)
    assert "NOT the KITTI benchmark" in r.kitti_short.label
    assert r.kitti_short.n_segments > 50
    # 1 % scale drift: the error of each segment is 1 % of its chord; at 1.2 m per frame
    # the devkit rule (end at the first frame beyond L) makes 10 m segments up to 12 % longer
    p = gt.positions
    dist = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    expected = []
    for f in range(len(p)):
        for L in (10.0, 20.0, 30.0, 40.0, 50.0):
            later = np.nonzero(dist > dist[f] + L)[0]
            if later.size:
                expected.append(0.01 * np.linalg.norm(p[later[0]] - p[f]) / L)
    assert r.kitti_short.n_segments == len(expected)
    assert r.kitti_short.t_rel_pct == pytest.approx(100.0 * np.mean(expected), rel=1e-9)
    assert 1.0 < r.kitti_short.t_rel_pct < 1.06
    assert r.kitti_short.r_rel_deg_per_100m < 1e-4  # acos resolution near 0 (~1e-8 rad)
    # Sim3 alignment corrects the scale first
    assert evaluate(est, gt, align="sim3").kitti_short.t_rel_pct < 1e-6
    short = short_segment_errors(gt.T_wc, est.T_wc)
    assert short.to_dict()["per_length"]["50"]["n_segments"] >= 1
