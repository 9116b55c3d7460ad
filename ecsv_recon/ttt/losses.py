"""The test-time-training losses in torch: the paper's L^LR, L^T (geometric), L^MS, L^C
(edges), and the project's D^0 anchor L^A.

Convention
----------
- Tensors are ``(B, C, H, W)``; depth is z-depth in metres, ``(B, 1, H, W)``.
- Pixel centres at integer coordinates: pixel ``(u, v)`` (column, row) is the point
  ``[u, v, 1]`` that ``K`` maps camera coordinates to (as :mod:`ecsv_recon.geometry`).
  Bilinear sampling uses ``grid_sample(align_corners=True)`` with
  ``x_norm = 2u / (W - 1) - 1``, which is exact for that convention.
- ``T_ts`` (``(B, 4, 4)``) maps points of the *source* camera into the *target* camera:
  for the stereo pair it is the rig's ``T_rl`` (a general ``[R|t]``, not only an x
  shift); for a temporal pair ``(i, j)`` it is ``Q_ij = inv(T_wc[j]) @ T_wc[i]``.
- Flow ``(B, H, W, 2)`` in pixels at the source's pixel centres; valid masks
  ``(B, H, W)`` bool are the forward-backward-consistent pixels (:mod:`.flow`).

Geometric loss of a pair (paper Eqs. spatial/disparity/loss_leftright)::

    c(x)   = D_s(x) K_s^-1 x                      (lift)
    c'(x)  = T_ts c(x)                             (move to the target camera)
    p(x)   = pi(K_t c'(x))                         (depth-reprojected pixel)
    f(x)   = x + F_st(x)                           (flow-displaced pixel)
    L_sp   = || p(x) - f(x) ||_2
    L_disp = u_s | 1 / z'(x) - 1 / D_t(f(x)) |     (u_s = K_s[0, 0], D_t sampled bilinearly)
    L_pair = mean over valid x of (L_sp + lambda * L_disp)

Valid ``x``: in the flow mask, ``z'(x) > 0`` and ``D_t(f(x)) > 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..depth.compact import edge_weighted_gradients
from .config import DEFAULT_SCALES


def _check(t: torch.Tensor, name: str, ndim: int, channels: int | None = None) -> None:
    if t.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dims, got shape {tuple(t.shape)}")
    if channels is not None and t.shape[1] != channels:
        raise ValueError(f"{name} must have {channels} channel(s), got shape {tuple(t.shape)}")


def pixel_grid(h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """``(H, W, 2)`` pixel-centre coordinates ``(u, v)``."""
    v, u = torch.meshgrid(
        torch.arange(h, device=device, dtype=dtype), torch.arange(w, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([u, v], dim=-1)


def reproject(depth: torch.Tensor, K_s: torch.Tensor, K_t: torch.Tensor, T_ts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth-reprojected pixels of a source depth map in a target camera.

    Args:
        depth: ``(B, 1, H, W)`` source z-depth (metres).
        K_s, K_t: ``(B, 3, 3)`` source / target intrinsics (pixels).
        T_ts: ``(B, 4, 4)`` target-from-source transform.

    Returns:
        ``p`` ``(B, H, W, 2)`` target pixel coordinates and ``z`` ``(B, H, W)`` target
        z-depth. Where ``z <= 0`` the pixel is meaningless (callers mask it).
    """
    _check(depth, "depth", 4, 1)
    b, _, h, w = depth.shape
    grid = pixel_grid(h, w, depth.device, depth.dtype)
    ones = torch.ones_like(grid[..., :1])
    x = torch.cat([grid, ones], dim=-1).reshape(1, h * w, 3)  # (1, HW, 3)
    rays = x @ torch.linalg.inv(K_s).transpose(1, 2)  # (B, HW, 3)
    pts = rays * depth.reshape(b, h * w, 1)
    pts_t = pts @ T_ts[:, :3, :3].transpose(1, 2) + T_ts[:, None, :3, 3]
    z = pts_t[..., 2]
    uvw = pts_t @ K_t.transpose(1, 2)
    z_safe = torch.where(z.abs() > 1e-6, z, torch.full_like(z, 1e-6))
    p = uvw[..., :2] / z_safe[..., None]
    return p.reshape(b, h, w, 2), z.reshape(b, h, w)


def sample_bilinear(img: torch.Tensor, pix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``img`` ``(B, C, H, W)`` at pixel coordinates ``pix`` ``(B, H', W', 2)``.

    Returns the samples ``(B, C, H', W')`` and ``inside`` ``(B, H', W')`` (True where
    the point lies within the pixel-centre hull ``[0, W-1] x [0, H-1]``).
    """
    _check(img, "img", 4)
    h, w = img.shape[-2:]
    u, v = pix[..., 0], pix[..., 1]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & torch.isfinite(u) & torch.isfinite(v)
    gx = 2.0 * u / max(w - 1, 1) - 1.0
    gy = 2.0 * v / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], dim=-1)
    grid = torch.where(torch.isfinite(grid), grid, torch.full_like(grid, -2.0))
    out = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out, inside


@dataclass
class PairTerms:
    """Per-sample results of :func:`pair_loss` (each ``(B,)``)."""

    loss: torch.Tensor
    spatial: torch.Tensor
    disparity: torch.Tensor
    n_valid: torch.Tensor


def pair_loss(
    depth_s: torch.Tensor,
    depth_t: torch.Tensor,
    flow: torch.Tensor,
    mask: torch.Tensor,
    K_s: torch.Tensor,
    K_t: torch.Tensor,
    T_ts: torch.Tensor,
    lam: float = 0.1,
) -> PairTerms:
    """Geometric consistency loss of source view ``s`` against target view ``t``.

    Args:
        depth_s, depth_t: ``(B, 1, H, W)`` z-depth of source and target views (metres).
        flow: ``(B, H, W, 2)`` optical flow ``s -> t`` (pixels).
        mask: ``(B, H, W)`` bool, consistent-flow pixels of the source.
        K_s, K_t: ``(B, 3, 3)``; ``T_ts``: ``(B, 4, 4)`` target-from-source.
        lam: weight of the disparity term (paper: 0.1).

    Returns:
        :class:`PairTerms`; ``loss = mean_valid(spatial + lam * disparity)`` (0 where no
        pixel is valid).
    """
    _check(flow, "flow", 4)
    _check(mask, "mask", 3)
    b, _, h, w = depth_s.shape
    p, z = reproject(depth_s, K_s, K_t, T_ts)
    f = pixel_grid(h, w, depth_s.device, depth_s.dtype)[None] + flow
    zt, inside = sample_bilinear(depth_t, f)
    zt = zt[:, 0]
    valid = mask & inside & (z > 1e-6) & (zt > 1e-6) & torch.isfinite(p).all(-1)
    validf = valid.to(depth_s.dtype)
    n = validf.sum(dim=(1, 2))
    spatial = torch.linalg.norm(torch.where(valid[..., None], p - f, torch.zeros_like(p)), dim=-1)
    z_safe = torch.where(valid, z, torch.ones_like(z))
    zt_safe = torch.where(valid, zt, torch.ones_like(zt))
    focal = K_s[:, 0, 0].reshape(b, 1, 1)
    disp = focal * (1.0 / z_safe - 1.0 / zt_safe).abs()
    denom = n.clamp(min=1.0)
    sp = (spatial * validf).sum(dim=(1, 2)) / denom
    dp = (disp * validf).sum(dim=(1, 2)) / denom
    return PairTerms(sp + lam * dp, sp, dp, n)


# ----------------------------------------------------------------------------- edges
def si_gradient(d: torch.Tensor, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale-invariant gradient ``g_h`` (paper Eq. graddef) of ``(B, 1, H, W)`` maps.

    Returns ``(gx, gy)``, each ``(B, 1, H-h, W-h)``: ``(I(x+h) - I(x)) / (|I(x+h)| + |I(x)|)``
    along columns and rows, on the top-left ``(H-h, W-h)`` crop where both exist.
    """
    H, W = d.shape[-2:]
    c = d[..., : H - h, : W - h]
    return _si_step(d[..., : H - h, h:], c), _si_step(d[..., h:, : W - h], c)


def _si_step(neighbour: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """``(I(x+h) - I(x)) / (|I(x+h)| + |I(x)|)`` of matching neighbour and centre values."""
    return (neighbour - centre) / (neighbour.abs() + centre.abs() + 1e-6)


def ratio_gradient(d: torch.Tensor, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ratio gradient ``g^r_h`` = ``max/min`` of neighbours ``h`` apart (>= 1), ``(B,1,H-h,W-h)`` each.

    Depth is clamped to ``>= 1e-3`` m first so the ratio stays finite.
    """
    H, W = d.shape[-2:]
    c = d[..., : H - h, : W - h]
    return _ratio_step(d[..., : H - h, h:], c), _ratio_step(d[..., h:, : W - h], c)


def _ratio_step(neighbour: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """``max / min`` of matching neighbour and centre depths, each clamped to ``>= 1e-3`` m."""
    neighbour, centre = neighbour.clamp(min=1e-3), centre.clamp(min=1e-3)
    return torch.maximum(neighbour, centre) / torch.minimum(neighbour, centre)


@dataclass(frozen=True)
class EdgeThresholds:
    """Per-scale edge thresholds, chosen once per sequence from ``D^0`` (see :func:`edge_thresholds`).

    ``ms[h]``: threshold on ``|g_h[D^0]|`` (vector norm) for L^MS;
    ``c[h]``: threshold on each component of ``g^r_h[D^0]`` for L^C.
    """

    scales: tuple[int, ...]
    ms: dict[int, float]
    c: dict[int, float]


def edge_thresholds(
    d0: torch.Tensor,
    scales: tuple[int, ...] = DEFAULT_SCALES,
    share: float = 0.05,
    ms_floor: float = 0.02,
    c_floor: float = 1.05,
) -> EdgeThresholds:
    """Global (whole-sequence) per-scale thresholds: the ``1 - share`` quantile, with a floor.

    This is the project's reading of the paper's alpha (NOTES point 4): at each scale ``h``
    the threshold is set so that about ``share`` of the pixels of the sequence's initial
    depth maps count as edges, but never below ``ms_floor`` (a 4 % depth jump for L^MS)
    or ``c_floor`` (ratio 1.05 for L^C), so flat depth yields no edges. The paper's
    literal ``alpha * 2^(h-1)`` rule exceeds the range of ``|g|`` (<= 1) at ``h = 8``
    and would select no pixel there.

    Args:
        d0: ``(N, 1, H, W)`` initial depth maps (metres).
    """
    ms, c = {}, {}
    g = torch.Generator().manual_seed(0)
    for h in scales:
        gx, gy = si_gradient(d0, h)
        mag = torch.sqrt(gx**2 + gy**2).flatten()
        rx, ry = ratio_gradient(d0, h)
        rat = torch.cat([rx.flatten(), ry.flatten()])
        ms[h] = max(ms_floor, float(_quantile(mag, 1.0 - share, g)))
        c[h] = max(c_floor, float(_quantile(rat, 1.0 - share / 2, g)))
    return EdgeThresholds(tuple(scales), ms, c)


def _quantile(x: torch.Tensor, q: float, g: torch.Generator) -> torch.Tensor:
    x = x[torch.isfinite(x)]
    if x.numel() == 0:
        return torch.tensor(float("inf"))
    if x.numel() > 4_000_000:  # torch.quantile's size limit: a fixed random subsample
        x = x[torch.randint(0, x.numel(), (4_000_000,), generator=g)]
    return torch.quantile(x.double(), q)


@dataclass
class EdgeMasks:
    """Edge masks of one or more frames from ``D^0`` (bool, per scale).

    ``ms[h]``: ``(B, 1, H-h, W-h)``; ``cx[h]``, ``cy[h]``: same shape, per component.
    """

    ms: dict[int, torch.Tensor]
    cx: dict[int, torch.Tensor]
    cy: dict[int, torch.Tensor]

    def select(self, idx: list[int]) -> "EdgeMasks":
        return EdgeMasks(
            {h: m[idx] for h, m in self.ms.items()},
            {h: m[idx] for h, m in self.cx.items()},
            {h: m[idx] for h, m in self.cy.items()},
        )

    def to(self, device) -> "EdgeMasks":
        return EdgeMasks(
            {h: m.to(device) for h, m in self.ms.items()},
            {h: m.to(device) for h, m in self.cx.items()},
            {h: m.to(device) for h, m in self.cy.items()},
        )

    def share(self) -> dict[int, tuple[float, float]]:
        """Selected share of pixels per scale: ``(L^MS mask, L^C mask x-or-y)``."""
        return {
            h: (float(self.ms[h].float().mean()), float((self.cx[h] | self.cy[h]).float().mean()))
            for h in self.ms
        }


def edge_masks(d0: torch.Tensor, thr: EdgeThresholds) -> EdgeMasks:
    """Edge masks of ``d0`` ``(B, 1, H, W)`` with thresholds ``thr`` (paper Eq. edgemask on D^0)."""
    ms, cx, cy = {}, {}, {}
    with torch.no_grad():
        for h in thr.scales:
            gx, gy = si_gradient(d0, h)
            ms[h] = torch.sqrt(gx**2 + gy**2) >= thr.ms[h]
            rx, ry = ratio_gradient(d0, h)
            cx[h] = rx >= thr.c[h]
            cy[h] = ry >= thr.c[h]
    return EdgeMasks(ms, cx, cy)


def _masked_neighbours(d: torch.Tensor, m: torch.Tensor, h: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pixels of ``d`` ``(B, 1, H, W)`` where ``m`` ``(B, 1, H-h, W-h)`` is set, with their
    neighbours ``h`` to the right and ``h`` below: ``(batch index, centre, right, below)``, each
    ``(n,)``. Gathering only the edge pixels (a few percent) keeps the forward and backward
    pass of the edge losses small."""
    _, _, H, W = d.shape
    b, _, y, x = m.nonzero(as_tuple=True)
    centre = (b * H + y) * W + x
    flat = d.reshape(-1)
    return b, flat[centre], flat[centre + h], flat[centre + h * W]


def _per_sample_sum(values: torch.Tensor, batch: torch.Tensor, b: int) -> torch.Tensor:
    return values.new_zeros(b).index_add(0, batch, values)


def ms_gradient_loss(d: torch.Tensor, d0: torch.Tensor, masks: EdgeMasks) -> torch.Tensor:
    """L^MS (paper Eq. msgl): ``sum_h sum_{masked} ||g_h[D^0] - g_h[D]||_2``, divided by ``H*W``.

    Args:
        d: ``(B, 1, H, W)`` current depth; ``d0``: frozen initial depth (same shape).
    Returns:
        ``(B,)``. The division by ``H*W`` (not in the paper) makes the value independent of
        the resolution; it is a constant factor.
    """
    b, _, H, W = d.shape
    total = d.new_zeros(b)
    for h, m in masks.ms.items():
        bi, c, rx, dy = _masked_neighbours(d, m, h)
        with torch.no_grad():
            _, c0, rx0, dy0 = _masked_neighbours(d0, m, h)
            g0x, g0y = _si_step(rx0, c0), _si_step(dy0, c0)
        gx, gy = _si_step(rx, c), _si_step(dy, c)
        diff = torch.sqrt((gx - g0x) ** 2 + (gy - g0y) ** 2 + 1e-12)
        total = total + _per_sample_sum(diff, bi, b) / (H * W)
    return total


def contrastive_loss(d: torch.Tensor, masks: EdgeMasks, thr: EdgeThresholds, mode: str = "hinge") -> torch.Tensor:
    """L^C (paper Eq. cl): at pixels where ``g^r_h[D^0] >= alpha_h``, penalise ``g^r_h[D]``.

    ``mode="squared"``: the paper's literal ``(alpha_h - g^r_h[D])^2``, which also pulls
    edges *stronger* than ``alpha_h`` down to it. ``mode="hinge"`` (default):
    ``max(0, alpha_h - g^r_h[D])^2``, the paper's stated intent ("we only need to ensure
    that an edge remains present"). Mean over the ``H*W`` pixels, summed over scales;
    the ratio gradient as :func:`ratio_gradient` (depth clamped to ``>= 1e-3`` m).

    Returns ``(B,)``.
    """
    if mode not in ("hinge", "squared"):
        raise ValueError(f"contrastive mode must be 'hinge' or 'squared', not {mode!r}")
    b, _, H, W = d.shape
    total = d.new_zeros(b)
    for h in thr.scales:
        for m, along_x in ((masks.cx[h], True), (masks.cy[h], False)):
            bi, c, rx, dy = _masked_neighbours(d, m, h)
            e = thr.c[h] - _ratio_step(rx if along_x else dy, c)
            if mode == "hinge":
                e = e.clamp(min=0)
            total = total + _per_sample_sum(e**2, bi, b) / (H * W)
    return total


def anchor_loss(d: torch.Tensor, d0: torch.Tensor, free: torch.Tensor, focal: float) -> torch.Tensor:
    """L^A (the project's addition, not in the paper): hold the depth at ``D^0`` where no
    left-right match supervises it, as ``focal * |1/D - 1/D^0|`` (a disparity in pixels)
    summed over the ``free`` pixels and divided by ``H*W``.

    Without it the network, shared by all pixels, drifts where L^LR has no match (near
    objects whose disparity the flow misses, occlusions) while it fits the rest.

    Args:
        d: ``(B, 1, H, W)`` current depth; ``d0``: frozen initial depth (same shape);
        free: ``(B, H, W)`` bool, the pixels without a left-right match; focal: pixels.
    Returns:
        ``(B,)``.
    """
    _, _, H, W = d.shape
    gap = (1.0 / d - 1.0 / d0).abs()[:, 0]
    return focal * torch.where(free, gap, torch.zeros_like(gap)).sum(dim=(1, 2)) / (H * W)


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor, edge_gain: float = 10.0) -> torch.Tensor:
    """L^S (not in the paper): edge-aware smoothness of the mean-normalised disparity
    (Godard et al. 2017), ``mean(|d_x*| exp(-g |I_x|) + |d_y*| exp(-g |I_y|))`` with
    ``d* = d / mean(d)`` and ``I_x``, ``I_y`` the colour gradients (mean over channels):
    depth may change where the image does, and is held flat where it does not.

    Args:
        disp: ``(B, 1, H, W)`` disparity (pixels); image: ``(B, 3, H, W)`` left image in [0, 1];
        edge_gain: ``g``, how sharply image edges release the smoothing.
    Returns:
        ``(B,)``.
    """
    d = disp / disp.mean(dim=(2, 3), keepdim=True).clamp_min(1e-6)
    wx, wy = edge_weighted_gradients(d, image, edge_gain)
    return wx.mean(dim=(1, 2, 3)) + wy.mean(dim=(1, 2, 3))


def as_batch(mat: np.ndarray, b: int, device, dtype=torch.float32) -> torch.Tensor:
    """A numpy ``(3,3)``/``(4,4)`` matrix or ``(B, n, n)`` stack as a ``(B, n, n)`` tensor."""
    t = torch.as_tensor(np.asarray(mat), dtype=dtype, device=device)
    if t.dim() == 2:
        t = t.expand(b, *t.shape)
    return t
