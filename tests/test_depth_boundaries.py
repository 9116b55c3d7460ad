"""Depth-boundary errors (iBims-1 style) against known answers, and the edge-aware upsampling
of exported depth beating a plain bilinear one on a scene with a depth edge at an image edge."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ecsv_recon.export.upsample import bilinear_upsample, joint_bilateral_upsample
from ecsv_recon.metrics.depth import boundary_errors, depth_boundaries


def _step(w: int = 160, h: int = 120, col: int = 80, near: float = 5.0, far: float = 10.0) -> np.ndarray:
    d = np.full((h, w), far, np.float32)
    d[:, col:] = near
    return d


def test_boundaries_of_a_step_and_its_errors():
    gt = _step()
    cols = np.unique(np.nonzero(depth_boundaries(gt))[1])
    assert cols.tolist() == [79]
    assert boundary_errors(gt, gt) == {"boundary_completeness_px": 0.0, "boundary_accuracy_px": 0.0}
    shifted = _step(col=83)  # the edge 3 px to the right
    e = boundary_errors(shifted, gt)
    assert e["boundary_completeness_px"] == pytest.approx(3.0) and e["boundary_accuracy_px"] == pytest.approx(3.0)
    far_off = _step(col=120)  # 41 px away: counted as lost (truncated at 10 px), not as a placed edge
    e = boundary_errors(far_off, gt)
    assert e["boundary_completeness_px"] == 10.0 and np.isnan(e["boundary_accuracy_px"])
    e = boundary_errors(np.full_like(gt, 7.0), gt)
    assert e["boundary_completeness_px"] == 10.0 and np.isnan(e["boundary_accuracy_px"])


def test_blur_costs_completeness_and_small_steps_are_no_edges():
    gt = _step()
    e1 = boundary_errors(cv2.GaussianBlur(gt, (0, 0), 1.0), gt)["boundary_completeness_px"]
    e6 = boundary_errors(cv2.GaussianBlur(gt, (0, 0), 6.0), gt)["boundary_completeness_px"]
    assert e1 <= 1.0 < e6
    assert not depth_boundaries(_step(near=9.9)).any()  # a 1 % step is not a depth edge


def test_joint_bilateral_upsampling_keeps_the_edge_where_the_image_has_it():
    """Depth at 1/4 size with its edge between low-res pixels; the image edge is exact."""
    W, H, col = 160, 120, 82  # not a multiple of 4: the low-res step falls inside a pixel
    gt = _step(W, H, col)
    image = np.where(np.arange(W)[None, :] >= col, 200, 60).astype(np.uint8).repeat(H, 0)
    lo = cv2.resize(gt, (W // 4, H // 4), interpolation=cv2.INTER_AREA)
    jbu, _ = joint_bilateral_upsample(lo, image)
    bil = bilinear_upsample(lo, (W, H))
    assert jbu.shape == bil.shape == (H, W)
    e_j, e_b = boundary_errors(jbu, gt), boundary_errors(bil, gt)
    assert e_j["boundary_completeness_px"] <= 1.0 < e_b["boundary_completeness_px"]
    wrong = lambda d: float((np.abs(d - gt) / gt > 0.1).mean())  # noqa: E731
    assert wrong(jbu) < 0.5 * wrong(bil)
    # flat areas: the same depth as the input
    assert np.allclose(jbu[:, :60], 10.0, rtol=1e-4) and np.allclose(jbu[:, 100:], 5.0, rtol=1e-4)


def test_upsampling_carries_holes_and_confidence():
    lo = np.full((30, 40), 4.0, np.float32)
    lo[:, :10] = 0.0  # no depth on the left quarter
    conf = np.where(lo > 0, 0.9, 0.0).astype(np.float32)
    up, c = joint_bilateral_upsample(lo, np.full((120, 160), 128, np.uint8), confidence=conf)
    assert np.allclose(up[:, 48:], 4.0, rtol=1e-5) and (up[:, :30] == 0).all()
    assert np.allclose(c[:, 48:], 0.9, atol=1e-5) and c.min() >= 0


def test_upsampling_keeps_a_textured_plane_flat():
    """A slanted plane under a blocky texture: the first-order model reproduces it; the plain
    weighted mean prints the texture into the depth (texture copying)."""
    W, H, w, h = 320, 240, 120, 90
    rng = np.random.default_rng(0)
    image = cv2.resize((rng.random((24, 32)) * 255).astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
    plane = lambda x, y: 0.2 + 0.004 * x / W * w + 0.003 * y / H * h  # noqa: E731  inverse depth
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    lo = 1.0 / plane((xs + 0.5) * W / w - 0.5, (ys + 0.5) * H / h - 0.5)
    Y, X = np.mgrid[0:H, 0:W].astype(np.float32)
    truth = 1.0 / plane(X, Y)
    inner = (slice(2, -2), slice(2, -2))  # outside the outermost low-res centres the depth is held, not extrapolated
    err = lambda d: float(np.abs(d[inner] / truth[inner] - 1).max())  # noqa: E731
    assert err(joint_bilateral_upsample(lo, image)[0]) < 1e-5
    assert err(joint_bilateral_upsample(lo, image, first_order=False)[0]) > 1e-3


def test_upsampling_gives_depth_to_a_pixel_unlike_its_neighbours():
    """A one-pixel bright line on a dark image is averaged away at the low resolution; its
    pixels still get the depth around them (they got none when every intensity weight underflowed)."""
    image = np.full((120, 160), 20, np.uint8)
    image[:, 81] = 250
    up, _ = joint_bilateral_upsample(np.full((30, 40), 3.0, np.float32), image)
    assert np.allclose(up, 3.0, rtol=1e-5)


def test_upsampling_stays_within_the_depth_around_it():
    """Noise is no plane: the slopes' extrapolation is clipped to the neighbours' range, so
    no pixel comes out nearer or farther than the depth around it (nor as a hole)."""
    rng = np.random.default_rng(1)
    lo = (2.0 + rng.random((45, 60))).astype(np.float32)
    up, _ = joint_bilateral_upsample(lo, (rng.random((180, 240)) * 255).astype(np.uint8))
    assert up.min() >= 2.0 - 1e-5 and up.max() <= 3.0 + 1e-5


def test_upsampling_reads_a_16_bit_guide_at_its_own_scale():
    """A 16-bit plate guides as its 8-bit version does (it was read as 257x the contrast)."""
    rng = np.random.default_rng(2)
    lo = (2.0 + rng.random((30, 40))).astype(np.float32)
    image8 = (rng.random((120, 160, 3)) * 255).astype(np.uint8)
    up8, _ = joint_bilateral_upsample(lo, image8)
    up16, _ = joint_bilateral_upsample(lo, image8.astype(np.uint16) * 257)
    assert np.abs(up16 / up8 - 1).max() < 0.02


def test_upsampling_puts_no_second_edge_at_an_image_edge_beside_the_depth_edge():
    """A foreground whose first 8 px have another colour (a rim along its silhouette): the depth
    edge stays one edge at the silhouette, and the rim's inner image edge, 2 low-res pixels
    away, does not pull part of the step to itself (it did with a spatial sigma of 2)."""
    W, H, col, rim = 160, 120, 82, 8
    gt = _step(W, H, col)
    image = np.full((H, W), 60, np.uint8)
    image[:, col:col + rim] = 200  # the foreground's rim; beyond it the foreground has the background's colour
    lo = cv2.resize(gt, (W // 4, H // 4), interpolation=cv2.INTER_AREA)
    up, _ = joint_bilateral_upsample(lo, image)
    assert boundary_errors(up, gt)["boundary_accuracy_px"] <= 1.0
    assert np.allclose(up[:, col:col + rim + 4], 5.0, rtol=0.05)  # the rim and just beyond keep the foreground's depth


def _stereo_step_scene(w: int = 256, h: int = 128, f_b: float = 20.0, d_far: float = 8.0, d_near: float = 24.0):
    """A rectified pair of a textured background (disparity ``d_far`` px) behind a rectangle
    (``d_near`` px) textured alike, so that no image edge marks the depth edge; its GT depth
    ``(h, w)`` (m, ``f_b`` = focal x baseline)."""
    rng = np.random.default_rng(3)
    tex = lambda: cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 64)).astype(np.float32), (0, 0), 1.2)  # noqa: E731
    back, front = tex(), tex()
    x0, x1, y0, y1 = 96, 176, 32, 96
    cols, rows = np.arange(w), np.arange(h)[:, None]
    inside = (rows >= y0) & (rows < y1)
    fg_left = inside & (cols >= x0) & (cols < x1)
    left = np.where(fg_left, front[:, :w], back[:, :w])
    xr_fg = cols + int(d_near)  # the left-image column each right pixel sees on either surface
    xr_bg = cols + int(d_far)
    fg_right = inside & (xr_fg >= x0) & (xr_fg < x1)
    right = np.where(fg_right, front[:, np.clip(xr_fg, 0, w + 63)], back[:, np.clip(xr_bg, 0, w + 63)])
    gt = np.where(fg_left, f_b / d_near, f_b / d_far).astype(np.float32)
    to_u8 = lambda a: np.repeat(np.clip(a, 0, 255).astype(np.uint8)[..., None], 3, 2)  # noqa: E731
    return to_u8(left), to_u8(right), gt, f_b


def test_stereo_guide_puts_the_step_where_the_match_has_it():
    """Where the image shows no depth edge, the image-guided upsampling blurs the step over the
    low-res window; SGBM's matches on the source-size pair place it (export's default)."""
    from ecsv_recon.export.upsample import export_upsample, stereo_inverse_depth

    left, right, gt, f_b = _stereo_step_scene()
    low = cv2.resize(gt, (64, 32), interpolation=cv2.INTER_AREA)  # the step averaged into 4x4 cells
    focal, baseline = 200.0, f_b / 200.0
    stereo = stereo_inverse_depth(left, right, focal, baseline, float(1 / low.min()))
    matched = stereo > 0
    assert matched.mean() > 0.7
    assert np.median(np.abs(stereo[matched] * gt[matched] - 1)) < 0.05  # SGBM's inverse depth, in 1/m
    image_only = joint_bilateral_upsample(low, left)[0]
    guided, _ = export_upsample(low, left, right, focal, baseline)
    near_edge = cv2.dilate(depth_boundaries(gt).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    err = lambda d: float(np.mean(np.abs(d[near_edge] / gt[near_edge] - 1)))  # noqa: E731
    assert err(guided) < 0.7 * err(image_only), (err(guided), err(image_only))  # measured 0.19 vs 0.35
    e_guided, e_image = boundary_errors(guided, gt), boundary_errors(image_only, gt)
    assert e_guided["boundary_completeness_px"] < e_image["boundary_completeness_px"]
    assert e_guided["boundary_accuracy_px"] < e_image["boundary_accuracy_px"]
    # no match anywhere: the image-guided result exactly; a guide of another size is refused
    assert np.array_equal(joint_bilateral_upsample(low, left, stereo=np.zeros_like(gt))[0], image_only)
    assert np.array_equal(export_upsample(low, left, right, focal, baseline, stereo_guide=False)[0], image_only)
    with pytest.raises(ValueError, match="stereo guide"):
        joint_bilateral_upsample(low, left, stereo=np.zeros((10, 10), np.float32))


def test_stereo_guide_of_a_plate_beyond_the_budget_is_matched_scaled_down(monkeypatch):
    """A plate whose pixels x disparities exceed the budget (4K with near objects) is matched
    at a smaller size; the inverse depth comes back on the source grid, in the same units."""
    from ecsv_recon.export import upsample
    from ecsv_recon.export.upsample import stereo_inverse_depth

    left, right, gt, f_b = _stereo_step_scene()
    full = stereo_inverse_depth(left, right, 200.0, f_b / 200.0, float(1 / gt.min()))
    monkeypatch.setattr(upsample, "STEREO_GUIDE_BUDGET", 256 * 128 * 30 / 4)  # half the size per axis
    half = stereo_inverse_depth(left, right, 200.0, f_b / 200.0, float(1 / gt.min()))
    assert half.shape == gt.shape
    assert np.array_equal(half[0::2, 0::2], half[1::2, 1::2])  # matched at 128x64, each value on 2x2 pixels
    assert not np.array_equal(full[0::2, 0::2], full[1::2, 1::2])
    both = (half > 0) & (full > 0) & (cv2.dilate(depth_boundaries(gt).astype(np.uint8), np.ones((9, 9), np.uint8)) == 0)
    assert both.mean() > 0.5
    assert np.median(np.abs(half[both] * gt[both] - 1)) < 0.05  # 1/m of the source camera, not of the scaled one
