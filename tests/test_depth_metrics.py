"""Depth metrics against hand-computed answers and synthetic ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from ecsv_recon.geometry import make_pose
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.metrics.depth import (
    DepthErrorSums, depth_errors, disparity_errors, edge_survival, photometric_error, sequence_temporal_inconsistency,
    temporal_inconsistency, warp_right_to_left,
)
from ecsv_recon.rig import StereoRig


def test_depth_errors_hand():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])
    pred = np.array([[1.1, 3.0], [4.0, 5.0]])  # last pixel has no GT
    e = depth_errors(pred, gt)
    assert e.n == 3 and e.coverage == 1.0
    assert e.abs_rel == pytest.approx((0.1 + 0.5 + 0.0) / 3)
    assert e.rmse == pytest.approx(np.sqrt((0.01 + 1.0) / 3))
    # ratios 1.1, 1.5, 1.0: < 1.25 -> 2/3; < 1.5625 -> 1
    assert e.delta_acc_1 == pytest.approx(2 / 3) and e.delta_exceed_1 == pytest.approx(1 / 3)
    assert e.delta_acc_2 == 1.0 and e.delta_exceed_2 == 0.0
    e2 = depth_errors(np.array([[1.0, 0.0]]), np.array([[1.0, 2.0]]))
    assert e2.coverage == 0.5 and e2.abs_rel == 0.0
    assert depth_errors(pred, gt, max_depth=3.0).n == 2


def test_depth_error_sums_equal_one_call_on_all_frames():
    rng = np.random.default_rng(0)
    gts = [rng.uniform(1, 50, (6, 8)) for _ in range(3)]
    preds = [g * rng.uniform(0.7, 1.4, g.shape) for g in gts]
    gts[1][:, :4] = 0  # a frame with half its GT missing
    preds[2][0] = np.nan
    sums = DepthErrorSums(max_depth=40.0)
    for p, g in zip(preds, gts):
        sums.add(p, g)
    whole = depth_errors(np.concatenate(preds), np.concatenate(gts), max_depth=40.0)
    got = sums.result()
    for k, v in whole.as_dict().items():
        assert getattr(got, k) == pytest.approx(v, rel=1e-12), k
    assert DepthErrorSums().result().n == 0


def test_disparity_errors_hand():
    gt = np.array([10.0, 100.0, 50.0, 0.0])
    pred = np.array([14.0, 104.0, 50.5, 3.0])
    e = disparity_errors(pred, gt)
    assert e.n == 3 and e.epe == pytest.approx((4 + 4 + 0.5) / 3)
    # 4 px error: > 3 and > 5% of 10 -> bad; of 100 -> 4% -> fine
    assert e.d1 == pytest.approx(1 / 3)


def test_photometric_rectified_shift_hand():
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 7.5], [0, 0, 1]])
    rig = StereoRig.rectified_pair(50, 50, 15.5, 7.5, 0.2, 32, 16)
    rng = np.random.default_rng(0)
    right = rng.integers(0, 256, (16, 32), dtype=np.uint8)
    depth = np.full((16, 32), 5.0)  # disparity = 50 * 0.2 / 5 = 2 px
    left = np.zeros_like(right)
    left[:, 2:] = right[:, :-2]
    pe = photometric_error(left, right, depth, rig)
    assert pe.l1 < 1e-6 and pe.coverage == pytest.approx(30 / 32)
    # wrong depth: compare with the hand-computed 1-pixel shift error
    pe2 = photometric_error(left, right, np.full((16, 32), 10.0), rig)  # 1 px disparity
    ref = np.abs(left[:, 1:] / 255.0 - right[:, :-1] / 255.0)
    assert pe2.l1 == pytest.approx(ref.mean(), rel=1e-4)
    assert pe2.l2 == pytest.approx((ref**2).mean(), rel=1e-4)
    assert pe2.coverage == pytest.approx(31 / 32)
    assert K[0, 0] == rig.focal


def test_photometric_on_synthetic_gt_is_small(short_street):
    seq = open_sequence(short_street)
    f = seq.frame(4)
    d = seq.gt_depth(4)
    good = photometric_error(f.left, f.right, d, seq.rig)
    bad = photometric_error(f.left, f.right, d * 1.3, seq.rig)
    assert good.l1 < 0.7 * bad.l1 and good.coverage > 0.5
    warped, valid = warp_right_to_left(f.right, d, seq.rig)
    assert warped.shape == (*d.shape, 3) and valid.dtype == bool


def test_temporal_inconsistency_hand_and_gt(short_street):
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 7.5], [0, 0, 1]])
    T0 = np.eye(4)
    T1 = make_pose(np.eye(3), [0, 0, 1.0])  # camera moves 1 m forward
    d0 = np.full((16, 32), 5.0)
    d1 = np.full((16, 32), 4.0)  # the wall, 1 m nearer: consistent
    m, n = temporal_inconsistency(d0, d1, T0, T1, K)
    assert m == pytest.approx(0.0, abs=1e-6) and n > 200
    m2, _ = temporal_inconsistency(d0, np.full((16, 32), 5.0), T0, T1, K)
    assert m2 == pytest.approx(0.2)  # |4 - 5| / 5
    seq = open_sequence(short_street)
    depths = [seq.gt_depth(i) for i in range(4)]
    gt = sequence_temporal_inconsistency(depths, seq.gt_poses[:4], seq.rig.K_left)
    noisy = [d * np.exp(np.random.default_rng(i).normal(0, 0.05, d.shape)) for i, d in enumerate(depths)]
    bad = sequence_temporal_inconsistency(noisy, seq.gt_poses[:4], seq.rig.K_left)
    assert gt < 0.02 and bad > 2 * gt


def test_edge_survival():
    gt = np.full((10, 20), 10.0)
    gt[:, 10:] = 20.0
    assert edge_survival(gt, gt) == 1.0
    blurred = gt.copy()
    blurred[:, 8:12] = np.linspace(10, 20, 6)[1:-1]
    assert edge_survival(blurred, gt) == 0.0
    assert np.isnan(edge_survival(np.full((4, 4), 3.0), np.full((4, 4), 3.0)))
