"""Depth from the processing size onto the plate's own pixel grid, guided by the source image.

Joint bilateral upsampling (Kopf et al. 2007) with a first-order (planar) model: each source
pixel takes a weighted mean of the inverse depth that the low-resolution pixels around it
predict at its position, weighted by distance (Gaussian, ``sigma_space`` low-res pixels) and
by how alike the source pixel's intensity is to the low-res pixel's (Gaussian,
``sigma_range`` in [0, 1] intensity), so a depth edge follows the image edge beside it
instead of being smeared across it. A low-res pixel predicts its inverse depth plus its
slope times the offset; the slopes are the smaller of the forward and backward differences
(minmod, 0 where they differ in sign; the one difference there is at the border or beside a
pixel without depth), so a plane is reproduced
exactly whatever the image texture, while a step gives slope 0 on its sides; the result is
clipped to the range of the inverse depths around it, as the slopes extrapolate several
pixels and are exact only on a plane. With the
plain zero-order mean (``first_order=False``, Kopf's original) the intensity weights shift
every plane's samples towards like-coloured neighbours and print the texture into the depth
("texture copying"). Inverse depth is used (disparity is what the network measures and what
is linear along a plane in image space). Missing depth (0) takes no part, and a source pixel
whose nearest low-res pixel has none stays 0 (holes keep their outline).

Stereo guide (:func:`stereo_inverse_depth`, the export's default): SGBM run on the source-size
pair gives an inverse depth per source pixel where it found a match, with edges at the source
resolution. There the range weight is mostly (``stereo_weight``, 0.75) how close the low-res
neighbour's inverse depth is to SGBM's (Gaussian, ``sigma_stereo`` relative, 0.03) and the
rest the intensity weight, so the step lands where the stereo match puts it; where SGBM found
none, the intensity weight alone. SGBM only chooses among the neighbours' depths: the values
stay those of the processing-size depth (docs/depth_ttt.md, session 18).

Pixel centres: low-res pixel ``(u, v)`` sits at source coordinates ``((u + 0.5) / s - 0.5)``
with ``s`` the low/high scale per axis, the convention of :mod:`ecsv_recon.geometry`.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from ..io.images import to_gray


RANGE_WEIGHT_FLOOR = 1e-6
"""Added to every intensity weight: a source pixel unlike all its low-res neighbours (a
one-pixel highlight or wire, averaged away at the low resolution) takes their spatially
weighted depth instead of none."""


STEREO_WEIGHT = 0.75
"""Share of the range weight that compares depths with the stereo guide, where it has one
(1 gave sharper synthetic edges but more flicker on the real KITTI clip; docs/depth_ttt.md)."""
STEREO_SIGMA = 0.03
"""Relative inverse-depth difference (Gaussian sigma) of the stereo part of the range weight."""
STEREO_GUIDE_BUDGET = 1.5e9
"""Most pixels x disparities SGBM matches for the stereo guide (about 5 s on one core; a
1080p plate with a 720 px range); beyond, SGBM runs on the pair scaled down to fit, and its
inverse depth is brought back to the source grid by nearest neighbour."""


def stereo_inverse_depth(left: np.ndarray, right: np.ndarray, focal_px: float, baseline_m: float,
                         max_inverse_depth: float) -> np.ndarray:
    """SGBM inverse depth ``(H, W)`` float32 (1/m, 0 where SGBM found no match) of a rectified
    source-size pair ``left``, ``right`` ``(H, W[, 3])`` (8 / 16 bit or float in [0, 1]) whose
    left camera has focal ``focal_px`` and baseline ``baseline_m``. The disparity range covers
    ``max_inverse_depth`` (1/m, the processing-size depth's nearest) with a 25 % margin."""
    from ..depth.sgbm import SGBMStereo

    h, w = left.shape[:2]
    f_b = float(focal_px) * float(baseline_m)
    needed = max(16.0, 1.25 * float(max_inverse_depth) * f_b)
    scale = min(1.0, float(np.sqrt(STEREO_GUIDE_BUDGET / (w * h * needed))))  # pixels and range both shrink
    sw, sh = max(16, round(w * scale)), max(8, round(h * scale))
    grey = [(_unit_gray(im) * 255.0 + 0.5).astype(np.uint8) for im in (left, right)]
    if (sw, sh) != (w, h):
        grey = [cv2.resize(g, (sw, sh), interpolation=cv2.INTER_AREA) for g in grey]
    sx = sw / w
    raw = SGBMStereo(max_disparity=int(np.ceil(needed * sx)), block_size=5).raw_disparity_numpy(*grey)
    inv = np.where(np.isfinite(raw) & (raw > 0.5), raw / (sx * f_b), 0.0).astype(np.float32)
    if (sw, sh) != (w, h):
        inv = cv2.resize(inv, (w, h), interpolation=cv2.INTER_NEAREST)
    return inv


def export_upsample(depth: np.ndarray, left: np.ndarray, right: np.ndarray, focal_px: float, baseline_m: float,
                    confidence: np.ndarray | None = None, stereo_guide: bool = True, **settings
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """The depth export's upsampling: processing-size ``depth`` ``(h, w)`` (metres, 0 = none)
    and its ``confidence`` onto the grid of the rectified source-size pair ``left``, ``right``
    (left camera focal ``focal_px``, baseline ``baseline_m``), :func:`joint_bilateral_upsample`
    guided by the left image and, with ``stereo_guide``, by :func:`stereo_inverse_depth`
    (``settings``: other arguments of :func:`joint_bilateral_upsample`, for benchmarks)."""
    grey = _unit_gray(left)  # once for both guides (a grey float image passes through _unit_gray as is)
    stereo = None
    if stereo_guide and np.any(depth > 0):
        stereo = stereo_inverse_depth(grey, right, focal_px, baseline_m, 1.0 / float(depth[depth > 0].min()))
    return joint_bilateral_upsample(depth, grey, confidence=confidence, stereo=stereo, **settings)


def _unit_gray(guide: np.ndarray) -> np.ndarray:
    """Grey ``(H, W)`` float32 in [0, 1] of an 8- or 16-bit (or [0, 1] float) grey / RGB image."""
    img = guide if guide.dtype in (np.uint8, np.uint16) else guide.astype(np.float32)
    grey = to_gray(img)  # the same luma weights for every depth
    scale = float(np.iinfo(guide.dtype).max) if np.issubdtype(guide.dtype, np.integer) else 1.0
    return (np.asarray(grey, np.float32) / np.float32(scale)).astype(np.float32)


def _positions(n_hi: int, n_lo: int) -> np.ndarray:
    """Low-res coordinate of each of ``n_hi`` high-res pixel centres (pixel-centre convention)."""
    return (np.arange(n_hi, dtype=np.float32) + 0.5) * (n_lo / n_hi) - 0.5


def limited_slopes(inv: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minmod slopes ``(d/dx, d/dy)`` of ``inv`` ``(h, w)`` per pixel: the smaller of the forward
    and backward differences when both have the same sign, else 0; where only one of the two
    exists (the image border, a neighbour without depth, ``ok`` 0) that one difference."""
    valid = ok > 0
    return _row_slopes(inv, valid), _row_slopes(inv.T, valid.T).T


def _row_slopes(inv: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """:func:`limited_slopes` along the rows (``d/dx``)."""
    fwd, has_fwd = np.zeros_like(inv), np.zeros_like(valid)
    fwd[:, :-1] = inv[:, 1:] - inv[:, :-1]
    has_fwd[:, :-1] = valid[:, 1:] & valid[:, :-1]  # both ends have depth
    bwd, has_bwd = np.zeros_like(inv), np.zeros_like(valid)
    bwd[:, 1:], has_bwd[:, 1:] = fwd[:, :-1], has_fwd[:, :-1]
    both = np.where(fwd * bwd > 0, np.sign(fwd) * np.minimum(np.abs(fwd), np.abs(bwd)), 0.0)
    return np.where(has_fwd & has_bwd, both, np.where(has_fwd, fwd, np.where(has_bwd, bwd, 0.0))).astype(np.float32)


def joint_bilateral_upsample(depth: np.ndarray, guide: np.ndarray, sigma_space: float = 1.5,
                             sigma_range: float = 0.04, radius: int = 4,
                             confidence: np.ndarray | None = None, first_order: bool = True,
                             threads: int | None = None, stereo: np.ndarray | None = None,
                             stereo_weight: float = STEREO_WEIGHT, sigma_stereo: float = STEREO_SIGMA
                             ) -> tuple[np.ndarray, np.ndarray | None]:
    """Depth ``(h, w)`` (metres, 0 = none) onto the grid of ``guide`` ``(H, W)`` / ``(H, W, 3)`` (uint8,
    uint16, or float in [0, 1]).

    Args:
        sigma_space: spatial Gaussian in low-res pixels; ``radius``: neighbours taken on each
            side (the window is ``2 * radius`` low-res pixels wide). The wider the Gaussian,
            the farther an image edge beside a depth edge (a rim of another colour along a
            silhouette) can pull part of the step to itself, a second edge; 1.5 is the widest
            of those measured that beat bilinear on boundary accuracy on every clip
            (docs/depth_ttt.md).
        sigma_range: intensity Gaussian (guide in [0, 1]).
        confidence: optional ``(h, w)`` in [0, 1]; resampled with the same weights (zero order).
        first_order: each neighbour predicts along its minmod slope (default); False: the
            plain weighted mean of the neighbours.
        threads: bands of rows computed at once (default: the CPU count, at most 8).
        stereo: optional ``(H, W)`` inverse depth on the guide's grid (1/m, 0 = none;
            :func:`stereo_inverse_depth`): where it has a value, ``stereo_weight`` of the range
            weight is the Gaussian (``sigma_stereo``, relative) of a neighbour's inverse depth
            against it, the rest the intensity weight.
    Returns:
        ``(depth (H, W) float32, confidence (H, W) float32 or None)``.
    """
    h, w = depth.shape
    gh = _unit_gray(guide)
    H, W = gh.shape
    g_lo = cv2.resize(gh, (w, h), interpolation=cv2.INTER_AREA)
    inv = np.where(np.isfinite(depth) & (depth > 0), 1.0 / np.maximum(depth, 1e-12), 0.0).astype(np.float32)
    ok = (inv > 0).astype(np.float32)
    planes = [g_lo, ok, inv]
    bounds = None
    if first_order:
        planes += list(limited_slopes(inv, ok))
        # the output stays within the inverse depths around it: the slopes extrapolate up to
        # `radius` pixels, exact on a plane but not on noise or a curved surface
        kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
        bounds = (cv2.erode(np.where(ok > 0, inv, np.inf).astype(np.float32), kernel, borderType=cv2.BORDER_REPLICATE),
                  cv2.dilate(inv, kernel, borderType=cv2.BORDER_REPLICATE))
    if confidence is not None:
        planes.append(np.asarray(confidence, np.float32))
    if stereo is not None and stereo.shape != (H, W):
        raise ValueError(f"stereo guide {stereo.shape[1]}x{stereo.shape[0]} is not the guide's {W}x{H}")
    stereo_rows = None if stereo is None else (np.asarray(stereo, np.float32), float(stereo_weight), float(sigma_stereo))
    ys, xs = _positions(H, h), _positions(W, w)
    out = np.zeros((H, W), np.float32)
    conf = np.zeros((H, W), np.float32) if confidence is not None else None

    def band(r0: int, r1: int) -> None:
        """Rows ``[r0, r1)`` of ``out`` (and ``conf``)."""
        st = None if stereo_rows is None else (stereo_rows[0][r0:r1], *stereo_rows[1:])
        o, c = _upsample_rows(planes, gh[r0:r1], ys[r0:r1], xs, sigma_space, sigma_range, radius, first_order,
                              confidence is not None, bounds, st)
        out[r0:r1] = o
        if conf is not None:
            conf[r0:r1] = c

    rows_per_band = max(1, (1 << 16) // max(W, 1))  # ~64k pixels: a band's arrays stay in cache
    starts = range(0, H, rows_per_band)
    n_threads = threads or min(os.cpu_count() or 1, 8)
    if n_threads > 1 and len(starts) > 1:
        with ThreadPoolExecutor(n_threads) as pool:  # numpy releases the GIL on whole-array steps
            list(pool.map(lambda r0: band(r0, min(r0 + rows_per_band, H)), starts))
    else:
        for r0 in starts:
            band(r0, min(r0 + rows_per_band, H))
    return out, conf


def _upsample_rows(planes: list[np.ndarray], gh: np.ndarray, ys: np.ndarray, xs: np.ndarray, sigma_space: float,
                   sigma_range: float, radius: int, first_order: bool, with_confidence: bool,
                   bounds: tuple[np.ndarray, np.ndarray] | None = None,
                   stereo: tuple[np.ndarray, float, float] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`joint_bilateral_upsample` of the high-res rows at low-res positions ``ys`` (guide
    rows ``gh``); ``planes``: low-res guide, validity, inverse depth, [slopes x, y], [confidence];
    ``bounds``: low-res ``(min, max)`` of the valid inverse depth around each pixel, which the
    result is clipped to (at the nearest low-res pixel); ``stereo``: the stereo guide's rows,
    its weight and relative sigma."""
    h, w = planes[0].shape
    y0, x0 = np.floor(ys).astype(np.int64), np.floor(xs).astype(np.int64)
    shape = gh.shape
    num, den = np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    cnum = np.zeros(shape, np.float32) if with_confidence else None
    inv_range = np.float32(-0.5 / sigma_range**2)
    if stereo is not None:
        s_inv, s_weight, s_sigma = stereo
        s_share = (s_weight * (s_inv > 0)).astype(np.float32)  # of the range weight, per pixel
        s_scale = (1.0 / (s_sigma * np.maximum(s_inv, 1e-12))).astype(np.float32)
    for dy in range(-radius + 1, radius + 1):
        qy = np.clip(y0 + dy, 0, h - 1)
        off_y = (ys - qy).astype(np.float32)
        wy = np.exp(-0.5 * (off_y / sigma_space) ** 2).astype(np.float32)
        rows = [np.take(p, qy, axis=0) for p in planes]  # (rows, w): each row's low-res row
        for dx in range(-radius + 1, radius + 1):
            qx = np.clip(x0 + dx, 0, w - 1)
            off_x = (xs - qx).astype(np.float32)
            wx = np.exp(-0.5 * (off_x / sigma_space) ** 2).astype(np.float32)
            nb = [r[:, qx] for r in rows]  # (rows, W): the low-res neighbour of every high-res pixel
            wgt = np.square(gh - nb[0])
            wgt *= inv_range
            cv2.exp(wgt, wgt)  # SIMD, ~2.5x numpy's exp
            wgt += RANGE_WEIGHT_FLOOR
            if stereo is not None:  # (1 - a) * intensity weight + a * stereo weight
                dep = (nb[2] - s_inv) * s_scale
                dep *= dep
                dep *= np.float32(-0.5)
                cv2.exp(dep, dep)
                dep += RANGE_WEIGHT_FLOOR
                dep -= wgt
                dep *= s_share
                wgt += dep
            wgt *= nb[1]
            wgt *= wy[:, None] * wx[None, :]
            value = nb[2]
            if first_order:
                value += nb[3] * off_x[None, :]
                value += nb[4] * off_y[:, None]
            value *= wgt
            num += value
            den += wgt
            if cnum is not None:
                cnum += wgt * nb[-1]
    nearest = np.ix_(np.clip(np.floor(ys + 0.5), 0, h - 1).astype(np.int64),
                     np.clip(np.floor(xs + 0.5), 0, w - 1).astype(np.int64))
    den[planes[1][nearest] == 0] = 0.0  # a hole stays a hole
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_hi = np.where(den > 1e-12, num / den, 0.0)
        if bounds is not None:
            inv_hi = np.where(den > 1e-12, np.clip(inv_hi, bounds[0][nearest], bounds[1][nearest]), 0.0)
        out = np.where(inv_hi > 0, 1.0 / inv_hi, 0.0).astype(np.float32)
        conf = None if cnum is None else np.where(den > 1e-12, cnum / den, 0.0).astype(np.float32)
    return out, conf


def bilinear_upsample(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Plain bilinear resize of inverse depth to ``size = (W, H)`` (the baseline the joint
    bilateral upsampling is measured against); 0 where no depth."""
    inv = np.where(np.isfinite(depth) & (depth > 0), 1.0 / np.maximum(depth, 1e-12), 0.0).astype(np.float32)
    up = cv2.resize(inv, size, interpolation=cv2.INTER_LINEAR)
    ok = cv2.resize((inv > 0).astype(np.float32), size, interpolation=cv2.INTER_LINEAR) > 0.999
    with np.errstate(divide="ignore"):
        return np.where(ok & (up > 0), 1.0 / up, 0.0).astype(np.float32)
