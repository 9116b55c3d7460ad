"""Depth from the processing size onto the plate's own pixel grid, guided by the source image.

Joint bilateral upsampling (Kopf et al. 2007): each source pixel takes a weighted mean of
the inverse depth of the low-resolution pixels around its position, weighted by distance
(Gaussian, ``sigma_space`` low-res pixels) and by how alike the source pixel's intensity is
to the low-res pixel's (Gaussian, ``sigma_range`` in [0, 1] intensity), so a depth edge
follows the image edge beside it instead of being smeared across it. Inverse depth is
averaged (disparity is what the network measures and what blends linearly along a plane in
image space). Missing depth (0) takes no part; a pixel with no valid neighbour stays 0.

Pixel centres: low-res pixel ``(u, v)`` sits at source coordinates ``((u + 0.5) / s - 0.5)``
with ``s`` the low/high scale per axis, the convention of :mod:`ecsv_recon.geometry`.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..io.images import to_gray


def _positions(n_hi: int, n_lo: int) -> np.ndarray:
    """Low-res coordinate of each of ``n_hi`` high-res pixel centres (pixel-centre convention)."""
    return (np.arange(n_hi, dtype=np.float32) + 0.5) * (n_lo / n_hi) - 0.5


def joint_bilateral_upsample(depth: np.ndarray, guide: np.ndarray, sigma_space: float = 1.0,
                             sigma_range: float = 0.04, radius: int = 2,
                             confidence: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Depth ``(h, w)`` (metres, 0 = none) onto the grid of ``guide`` ``(H, W)`` / ``(H, W, 3)`` uint8.

    Args:
        sigma_space: spatial Gaussian in low-res pixels; ``radius``: neighbours taken on each
            side (the window is ``2 * radius`` low-res pixels wide).
        sigma_range: intensity Gaussian (guide in [0, 1]).
        confidence: optional ``(h, w)`` in [0, 1]; resampled with the same weights.
    Returns:
        ``(depth (H, W) float32, confidence (H, W) float32 or None)``.
    """
    h, w = depth.shape
    gh = to_gray(guide).astype(np.float32) / 255.0
    H, W = gh.shape
    g_lo = cv2.resize(gh, (w, h), interpolation=cv2.INTER_AREA)
    inv = np.where(np.isfinite(depth) & (depth > 0), 1.0 / np.maximum(depth, 1e-12), 0.0).astype(np.float32)
    ok = (inv > 0).astype(np.float32)
    ys, xs = _positions(H, h), _positions(W, w)
    y0, x0 = np.floor(ys).astype(np.int64), np.floor(xs).astype(np.int64)
    num = np.zeros((H, W), np.float32)
    den = np.zeros((H, W), np.float32)
    cnum = np.zeros((H, W), np.float32) if confidence is not None else None
    for dy in range(-radius + 1, radius + 1):
        qy = np.clip(y0 + dy, 0, h - 1)
        wy = np.exp(-0.5 * ((ys - qy) / sigma_space) ** 2).astype(np.float32)
        for dx in range(-radius + 1, radius + 1):
            qx = np.clip(x0 + dx, 0, w - 1)
            wx = np.exp(-0.5 * ((xs - qx) / sigma_space) ** 2).astype(np.float32)
            q = np.ix_(qy, qx)  # the low-res neighbour of every high-res pixel
            wgt = wy[:, None] * wx[None, :] * np.exp(-0.5 * ((gh - g_lo[q]) / sigma_range) ** 2) * ok[q]
            num += wgt * inv[q]
            den += wgt
            if cnum is not None:
                cnum += wgt * confidence[q]
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_hi = np.where(den > 1e-12, num / den, 0.0)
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
