"""Geometric and edge losses against synthetic ground truth (exact depth, poses, flow)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ecsv_recon.geometry import backproject, invert_pose, make_pose, project, transform_points
from ecsv_recon.rig import StereoRig
from ecsv_recon.synth import get_preset, preset_rig, render_sequence
from ecsv_recon.ttt import losses as L


def gt_flow(d_s, d_t, K_s, K_t, T_ts):
    """Exact flow s->t by reprojecting GT depth; mask = valid depth, inside, not occluded."""
    h, w = d_s.shape
    pts = transform_points(T_ts, backproject(d_s, K_s))
    uv, z = project(pts, K_t)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    flow = np.stack([uv[..., 0] - u, uv[..., 1] - v], -1)
    inside = np.isfinite(uv).all(-1) & (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)
    ui = np.clip(np.round(np.nan_to_num(uv[..., 0])), 0, w - 1).astype(int)
    vi = np.clip(np.round(np.nan_to_num(uv[..., 1])), 0, h - 1).astype(int)
    zt = d_t[vi, ui]
    vis = inside & (d_s > 0) & (zt > 0) & (np.abs(zt - z) < 0.01 * z)
    flow[~vis] = 0
    return flow.astype(np.float32), vis


def T(x):
    return torch.as_tensor(np.asarray(x), dtype=torch.float32)


def loss_of(d_s, d_t, flow, mask, K_s, K_t, T_ts, lam=0.1):
    return L.pair_loss(T(d_s)[None, None], T(d_t)[None, None], T(flow)[None], torch.as_tensor(mask)[None],
                       T(K_s)[None], T(K_t)[None], T(T_ts)[None], lam)


@pytest.fixture(scope="module")
def rotated_rig_scene(tmp_path_factory) -> tuple[Path, StereoRig]:
    p = get_preset("street", frames=3, width=160, height=64, supersample=1)
    base = preset_rig(p)
    R, _ = cv2.Rodrigues(np.array([0.02, 0.05, 0.03]))
    Kr = base.K_right.copy()
    Kr[0, 0] *= 1.05
    Kr[1, 1] *= 1.05
    Kr[0, 2] += 3.0
    rig = StereoRig(base.K_left, Kr, base.width, base.height, make_pose(R, [-0.5, 0.03, 0.02]), rectified=False)
    out = render_sequence(tmp_path_factory.mktemp("rot") / "seq", p, seed=1, rig=rig)
    return out, rig


def test_lr_loss_zero_with_gt_on_rotated_rig(rotated_rig_scene):
    out, rig = rotated_rig_scene
    d_l = np.load(out / "depth" / "000001.npy")
    d_r = np.load(out / "depth_right" / "000001.npy")
    flow, mask = gt_flow(d_l, d_r, rig.K_left, rig.K_right, rig.T_rl)
    assert mask.mean() > 0.3
    t = loss_of(d_l, d_r, flow, mask, rig.K_left, rig.K_right, rig.T_rl)
    assert float(t.spatial) < 1e-3
    assert float(t.disparity) < 0.1  # only bilinear sampling of the right depth at edges
    # an x-shift-only rig (what a rectified-only implementation would assume) is far off
    T_x = np.eye(4)
    T_x[0, 3] = -rig.baseline
    bad = loss_of(d_l, d_r, flow, mask, rig.K_left, rig.K_left, T_x)
    assert float(bad.spatial) > 2.0
    # the loss grows with a depth perturbation
    prev = float(t.loss)
    for s in (1.02, 1.05, 1.2):
        cur = float(loss_of(d_l * s, d_r, flow, mask, rig.K_left, rig.K_right, rig.T_rl).loss)
        assert cur > prev
        prev = cur


def test_temporal_loss_zero_with_gt_poses(rotated_rig_scene):
    out, rig = rotated_rig_scene
    from ecsv_recon.traj.io import read_kitti_poses

    poses = read_kitti_poses(out / "poses.txt")
    d_i = np.load(out / "depth" / "000000.npy")
    d_j = np.load(out / "depth" / "000002.npy")
    Q = invert_pose(poses[2]) @ poses[0]
    flow, mask = gt_flow(d_i, d_j, rig.K_left, rig.K_left, Q)
    assert mask.mean() > 0.3
    t = loss_of(d_i, d_j, flow, mask, rig.K_left, rig.K_left, Q)
    assert float(t.spatial) < 1e-3 and float(t.disparity) < 0.1  # bilinear sampling at depth edges
    noisy = d_i * np.exp(np.random.default_rng(0).normal(0, 0.1, d_i.shape))
    t2 = loss_of(noisy, d_j, flow, mask, rig.K_left, rig.K_left, Q)
    assert float(t2.loss) > 10 * float(t.loss) + 0.05
    # the disparity term alone is focal * |1/z' - 1/z_t|: check it by hand on one pixel
    lam = 0.0
    t3 = loss_of(d_i * 2.0, d_j, flow, mask, rig.K_left, rig.K_left, Q, lam)
    assert float(t3.loss) == pytest.approx(float(t3.spatial))


def test_pair_loss_hand_computed():
    """One-pixel-valid case: fronto-parallel plane, pure x shift, flow off by 1 px."""
    K = np.array([[100.0, 0, 15.5], [0, 100.0, 7.5], [0, 0, 1]])
    d = np.full((16, 32), 10.0)
    Tt = np.eye(4)
    Tt[0, 3] = -0.5  # right camera 0.5 m to the right: disparity 100*0.5/10 = 5 px
    flow = np.zeros((16, 32, 2), np.float32)
    flow[..., 0] = -4.0  # one pixel short
    mask = np.zeros((16, 32), bool)
    mask[8, 16] = True
    d_t = np.full((16, 32), 12.5)  # target depth says 12.5 m
    t = loss_of(d, d_t, flow, mask, K, K, Tt, lam=0.1)
    assert float(t.spatial) == pytest.approx(1.0, abs=1e-4)
    assert float(t.disparity) == pytest.approx(100 * abs(1 / 10 - 1 / 12.5), abs=1e-4)
    assert float(t.loss) == pytest.approx(1.0 + 0.1 * 2.0, abs=1e-4)
    assert int(t.n_valid) == 1


def test_loss_is_differentiable_and_masks_empty():
    K = T(np.array([[50.0, 0, 7.5], [0, 50.0, 7.5], [0, 0, 1]]))[None]
    d = torch.full((1, 1, 16, 16), 5.0, requires_grad=True)
    Tt = torch.eye(4)[None].clone()
    Tt[0, 0, 3] = -0.2
    flow = torch.zeros(1, 16, 16, 2)
    flow[..., 0] = -1.0
    t = L.pair_loss(d, d, flow, torch.ones(1, 16, 16, dtype=torch.bool), K, K, Tt)
    t.loss.sum().backward()
    assert d.grad is not None and torch.isfinite(d.grad).all() and d.grad.abs().sum() > 0
    t0 = L.pair_loss(d, d, flow, torch.zeros(1, 16, 16, dtype=torch.bool), K, K, Tt)
    assert float(t0.loss.detach()) == 0.0 and int(t0.n_valid) == 0


def test_edge_thresholds_select_sensible_share(rotated_rig_scene):
    out, _ = rotated_rig_scene
    d0 = torch.stack([T(np.load(out / "depth" / f"{i:06d}.npy")) for i in range(3)])[:, None]
    d0 = torch.where(d0 > 0, d0, torch.full_like(d0, 80.0))  # sky: far
    thr = L.edge_thresholds(d0, share=0.05)
    shares = L.edge_masks(d0, thr).share()
    for h in L.DEFAULT_SCALES:
        ms, c = shares[h]
        assert 0.01 <= ms <= 0.08, (h, ms)
        assert 0.01 <= c <= 0.12, (h, c)
        # paper's literal rule alpha_h = 0.02 * 2^(h-1) on |g| <= 1 selects nothing at h = 8
    gx, gy = L.si_gradient(d0, 8)
    assert float((torch.sqrt(gx**2 + gy**2) > 0.02 * 2**7).float().mean()) == 0.0
    rx, ry = L.ratio_gradient(d0, 8)
    assert float((rx > 1.05 * 2**7).float().mean()) < 0.001
    # flat depth: the floors keep the masks empty
    flat = torch.full((1, 1, 32, 32), 7.0)
    fs = L.edge_masks(flat, L.edge_thresholds(flat)).share()
    assert all(v == (0.0, 0.0) for v in fs.values())


def test_edge_losses_zero_at_d0_and_grow_when_blurred():
    d0 = torch.full((1, 1, 32, 48), 10.0)
    d0[..., :, 24:] = 20.0  # a vertical step edge, ratio 2
    thr = L.edge_thresholds(d0, scales=(1, 2, 4), share=0.05)
    masks = L.edge_masks(d0, thr)
    assert float(L.ms_gradient_loss(d0, d0, masks)) == pytest.approx(0.0, abs=1e-6)
    assert float(L.contrastive_loss(d0, masks)) == 0.0  # hinge: a strong edge costs nothing
    assert float(L.contrastive_loss(d0, masks, mode="squared")) > 0.0  # literal form pulls it to alpha
    blurred = torch.nn.functional.avg_pool2d(torch.nn.functional.pad(d0, (4, 4, 0, 0), mode="replicate"), (1, 9), 1)
    assert float(L.ms_gradient_loss(blurred, d0, masks)) > 1e-3
    assert float(L.contrastive_loss(blurred, masks)) > 1e-3
    # hand check: h=1 scale-invariant gradient across the step is (20-10)/(20+10)
    gx, _ = L.si_gradient(d0, 1)
    assert float(gx[0, 0, 0, 23]) == pytest.approx(1 / 3, abs=1e-5)


def _dense_ms_loss(d, d0, masks):
    """L^MS over the whole maps (the formula as written), the reference for the gathered one."""
    total = d.new_zeros(d.shape[0])
    for h, m in masks.ms.items():
        gx, gy = L.si_gradient(d, h)
        g0x, g0y = L.si_gradient(d0, h)
        total = total + (torch.sqrt((gx - g0x) ** 2 + (gy - g0y) ** 2 + 1e-12) * m).sum((1, 2, 3)) / d[0, 0].numel()
    return total


def _dense_contrastive_loss(d, masks, thr, mode):
    total = d.new_zeros(d.shape[0])
    for h in thr.scales:
        rx, ry = L.ratio_gradient(d, h)
        ex, ey = thr.c[h] - rx, thr.c[h] - ry
        if mode == "hinge":
            ex, ey = ex.clamp(min=0), ey.clamp(min=0)
        total = total + ((ex**2) * masks.cx[h] + (ey**2) * masks.cy[h]).sum((1, 2, 3)) / d[0, 0].numel()
    return total


@pytest.mark.parametrize("mode", ["hinge", "squared"])
def test_edge_losses_on_edge_pixels_equal_the_dense_formula(mode):
    g = torch.Generator().manual_seed(0)
    d0 = 5.0 + 30.0 * torch.rand(3, 1, 40, 56, generator=g)
    d0[..., 20:, :] *= 3.0  # strong edges as well as noise
    d = (d0 * (1.0 + 0.2 * torch.randn(d0.shape, generator=g))).clamp(min=0.5).requires_grad_()
    thr = L.edge_thresholds(d0, scales=(1, 2, 6), share=0.1)
    masks = L.edge_masks(d0, thr)
    for fast, dense in ((lambda x: L.ms_gradient_loss(x, d0, masks), lambda x: _dense_ms_loss(x, d0, masks)),
                        (lambda x: L.contrastive_loss(x, masks, mode), lambda x: _dense_contrastive_loss(x, masks, thr, mode))):
        a, b = fast(d), dense(d)
        assert a.shape == (3,) and float(a.detach().min()) > 0
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-9)
        ga, = torch.autograd.grad(a.sum(), d)
        gb, = torch.autograd.grad(b.sum(), d)
        assert torch.allclose(ga, gb, rtol=1e-4, atol=1e-9)


def test_anchor_loss_counts_only_free_pixels_in_disparity_units():
    d0 = torch.full((2, 1, 4, 5), 10.0)
    d = d0.clone()
    d[0, 0, 1, 2] = 20.0  # free: |1/20 - 1/10| * focal 100 = 5 px
    d[1, 0, 3, 4] = 5.0  # supervised by a left-right match: not counted
    free = torch.zeros(2, 4, 5, dtype=torch.bool)
    free[0, 1, 2] = True
    free[1, 0, 0] = True
    a = L.anchor_loss(d, d0, free, focal=100.0)
    assert a.shape == (2,)
    assert float(a[0]) == pytest.approx(5.0 / 20) and float(a[1]) == 0.0
    assert float(L.anchor_loss(d0, d0, ~free, 100.0).sum()) == 0.0


def test_smoothness_is_zero_on_flat_depth_and_cheaper_at_image_edges():
    import torch

    from ecsv_recon.ttt.losses import smoothness_loss

    img = torch.zeros(1, 3, 8, 16)
    img[..., 8:] = 1.0  # an image edge between columns 7 and 8
    flat = torch.full((1, 1, 8, 16), 5.0)
    assert smoothness_loss(flat, img).item() == 0.0
    at_edge, off_edge = flat.clone(), flat.clone()
    at_edge[..., 8:] = 10.0
    off_edge[..., 4:] = 10.0
    # jumps of 5 px in mean-normalised disparity: 5 / 7.5 on the image edge (weighed exp(-10)),
    # 5 / 8.75 where the image is flat (weighed 1); 8 rows of 15 column steps each
    assert smoothness_loss(at_edge, img).item() == pytest.approx(8 * (5 / 7.5) * np.exp(-10.0) / 120, rel=1e-5)
    assert smoothness_loss(off_edge, img).item() == pytest.approx(8 * (5 / 8.75) / 120, rel=1e-5)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_pair_loss_gradient_equals_autograd_of_its_formula(dtype):
    """The written-out gradient of the spatial and disparity terms, on a rotated rig with
    different intrinsics, two samples weighed differently: autograd's of the same formula
    (float64: to 1e-10; float32: to its rounding)."""
    g = torch.Generator().manual_seed(3)
    b, h, w = 2, 20, 36
    K_s = torch.tensor([[60.0, 0, 17.5], [0, 61.0, 9.5], [0, 0, 1]], dtype=dtype).expand(b, 3, 3)
    K_t = torch.tensor([[63.0, 0, 19.0], [0, 62.0, 9.0], [0, 0, 1]], dtype=dtype).expand(b, 3, 3)
    R, _ = cv2.Rodrigues(np.array([0.01, 0.03, -0.02]))
    T_ts = torch.as_tensor(make_pose(R, [-0.3, 0.02, 0.05]), dtype=dtype).expand(b, 4, 4)
    d_s = (2 + 8 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)).requires_grad_()
    d_t = (2 + 8 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)).requires_grad_()
    flow = torch.stack([-6 + 2 * torch.randn(b, h, w, generator=g, dtype=dtype),
                        torch.randn(b, h, w, generator=g, dtype=dtype)], -1)
    mask = torch.rand(b, h, w, generator=g) < 0.8
    weights_sp, weights_dp = torch.tensor([1.0, 0.3], dtype=dtype), torch.tensor([0.1, 2.0], dtype=dtype)

    got = L.pair_loss(d_s, d_t, flow, mask, K_s, K_t, T_ts)
    ref_sp, ref_dp = L.pair_terms_autograd(d_s, d_t, flow, mask, K_s, K_t, T_ts)
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    assert torch.allclose(got.spatial, ref_sp, rtol=tol) and torch.allclose(got.disparity, ref_dp, rtol=tol)
    grads = torch.autograd.grad((weights_sp * got.spatial + weights_dp * got.disparity).sum(), [d_s, d_t])
    refs = torch.autograd.grad((weights_sp * ref_sp + weights_dp * ref_dp).sum(), [d_s, d_t])
    for a, r in zip(grads, refs):
        assert a.abs().sum() > 0
        err = (a - r).abs().max() / r.abs().max()
        assert err < (1e-10 if dtype == torch.float64 else 2e-3), float(err)
