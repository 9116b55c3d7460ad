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


def ray_maps(K_s: torch.Tensor, K_t: torch.Tensor, T_ts: torch.Tensor, h: int, w: int,
             dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """What a source depth map's reprojection is linear in, per source pixel ``x = [u, v, 1]``.

    With ``R, t = T_ts`` and ``r(x) = R K_s^-1 x``, the target camera sees the point of depth
    ``D`` at ``(U, V, Z) = D * a(x) + c``, ``a(x) = [(K_t r(x))_0, (K_t r(x))_1, r(x)_2]``,
    ``c = [(K_t t)_0, (K_t t)_1, t_2]``, and its pixel is ``(U / Z, V / Z)``.

    Args:
        K_s, K_t: ``(B, 3, 3)``; ``T_ts``: ``(B, 4, 4)`` target-from-source.

    Returns:
        ``a`` ``(B, 3, H, W)`` and ``c`` ``(B, 3)``, in ``dtype``.
    """
    R, t = T_ts[:, :3, :3].to(dtype), T_ts[:, :3, 3].to(dtype)
    r = R @ torch.linalg.inv(K_s.to(dtype))
    Kt = K_t.to(dtype)
    M = torch.cat([Kt[:, :2] @ r, r[:, 2:3]], dim=1)  # (B, 3, 3): rows of a(x) against x
    c = torch.cat([(Kt[:, :2] @ t[..., None])[..., 0], t[:, 2:3]], dim=1)
    u = torch.arange(w, dtype=dtype, device=K_s.device).reshape(1, 1, 1, w)
    v = torch.arange(h, dtype=dtype, device=K_s.device).reshape(1, 1, h, 1)
    a = M[..., 0, None, None] * u + M[..., 1, None, None] * v + M[..., 2, None, None]
    return a, c


def _project(depth: torch.Tensor, a: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(u, v, Z)`` of :func:`ray_maps` for a depth map ``(B, H, W)``, each ``(B, H, W)``; ``u = U / Z``
    with ``|Z| < 1e-6`` replaced by 1e-6."""
    U, V, Z = (torch.addcmul(c[:, k, None, None], depth, a[:, k]) for k in range(3))
    z_safe = torch.where(Z.abs() > 1e-6, Z, torch.full_like(Z, 1e-6))
    return U / z_safe, V / z_safe, Z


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
    a, c = ray_maps(K_s, K_t, T_ts, *depth.shape[-2:], depth.dtype)
    u, v, z = _project(depth[:, 0], a, c)
    return torch.stack([u, v], dim=-1), z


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


class _PairCore(torch.autograd.Function):
    """The spatial and disparity terms of :func:`pair_loss` with their gradient written out
    (about half the time of autograd's many small steps; the same values, the gradient to
    float32 rounding of autograd's: ``tests/test_ttt_losses.py``).

    Inputs: ``depth_s`` ``(B, H, W)``, ``zt`` ``(B, H, W)`` the target depth at the flow-displaced
    pixels, ``a``, ``c`` of :func:`ray_maps`, the flow-displaced pixels ``fu``, ``fv`` ``(B, H, W)``,
    ``mask`` ``(B, H, W)`` bool, ``focal`` ``(B,)``. Returns per sample the mean spatial term, the
    mean disparity term and the count of valid pixels (each ``(B,)``).
    """

    @staticmethod
    def forward(ctx, depth_s, zt, a, c, fu, fv, mask, focal):
        pu, pv, Z = _project(depth_s, a, c)
        valid = mask & (Z > 1e-6) & (zt > 1e-6) & torch.isfinite(pu) & torch.isfinite(pv)
        validf = valid.to(depth_s.dtype)
        n = validf.sum(dim=(1, 2))
        eu = torch.where(valid, pu - fu, 0.0)
        ev = torch.where(valid, pv - fv, 0.0)
        spatial = torch.sqrt(eu * eu + ev * ev)
        inv_z = torch.where(valid, Z, 1.0).reciprocal()
        inv_zt = torch.where(valid, zt, 1.0).reciprocal()
        diff = inv_z - inv_zt
        denom = n.clamp(min=1.0)
        sp = (spatial * validf).sum(dim=(1, 2)) / denom
        dp = (focal[:, None, None] * diff.abs() * validf).sum(dim=(1, 2)) / denom
        ctx.save_for_backward(a, pu, pv, eu, ev, spatial, inv_z, inv_zt, diff, validf, denom, focal)
        ctx.mark_non_differentiable(n)
        return sp, dp, n

    @staticmethod
    def backward(ctx, g_sp, g_dp, _g_n):
        a, pu, pv, eu, ev, spatial, inv_z, inv_zt, diff, validf, denom, focal = ctx.saved_tensors
        au, av, az = a.unbind(1)
        w_sp = (g_sp / denom)[:, None, None] * validf
        w_dp = (g_dp * focal / denom)[:, None, None] * validf * diff.sign()
        # d(u, v)/dD = (a_uv - (u, v) a_z) / Z; the norm's gradient is 0 where it is 0 (as autograd's)
        moving = spatial > 0
        d_spatial = (eu * (au - pu * az) + ev * (av - pv * az)) * inv_z / torch.where(moving, spatial, 1.0)
        g_depth = w_sp * torch.where(moving, d_spatial, 0.0) - w_dp * az * inv_z * inv_z
        g_zt = w_dp * inv_zt * inv_zt
        return g_depth, g_zt, None, None, None, None, None, None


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
    _check(depth_s, "depth_s", 4, 1)
    _check(flow, "flow", 4)
    _check(mask, "mask", 3)
    h, w = depth_s.shape[-2:]
    with torch.no_grad():
        a, c = ray_maps(K_s, K_t, T_ts, h, w, depth_s.dtype)
        f = pixel_grid(h, w, depth_s.device, depth_s.dtype)[None] + flow
    zt, inside = sample_bilinear(depth_t, f)
    focal = K_s[:, 0, 0].to(depth_s.dtype)
    sp, dp, n = _PairCore.apply(depth_s[:, 0], zt[:, 0], a, c, f[..., 0], f[..., 1], mask & inside, focal)
    return PairTerms(sp + lam * dp, sp, dp, n)


def pair_terms_autograd(depth_s: torch.Tensor, depth_t: torch.Tensor, flow: torch.Tensor, mask: torch.Tensor,
                        K_s: torch.Tensor, K_t: torch.Tensor, T_ts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The spatial and disparity terms of :func:`pair_loss` (each ``(B,)``) in plain autograd
    operations, the formula as written: the reference its written-out gradient is tested and
    benchmarked against (``benchmarks/bench_ttt_step.py``). Same arguments as :func:`pair_loss`."""
    b, _, h, w = depth_s.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=depth_s.dtype), torch.arange(w, dtype=depth_s.dtype), indexing="ij")
    grid = torch.stack([u, v], dim=-1)
    x = torch.cat([grid, torch.ones_like(grid[..., :1])], dim=-1).reshape(1, h * w, 3)
    pts = (x @ torch.linalg.inv(K_s).transpose(1, 2)) * depth_s.reshape(b, h * w, 1)
    pts_t = pts @ T_ts[:, :3, :3].transpose(1, 2) + T_ts[:, None, :3, 3]
    z = pts_t[..., 2]
    z_safe = torch.where(z.abs() > 1e-6, z, torch.full_like(z, 1e-6))
    p = ((pts_t @ K_t.transpose(1, 2))[..., :2] / z_safe[..., None]).reshape(b, h, w, 2)
    z = z.reshape(b, h, w)
    f = grid[None] + flow
    zt, inside = sample_bilinear(depth_t, f)
    zt = zt[:, 0]
    valid = mask & inside & (z > 1e-6) & (zt > 1e-6) & torch.isfinite(p).all(-1)
    validf = valid.to(depth_s.dtype)
    n = validf.sum(dim=(1, 2)).clamp(min=1.0)
    spatial = torch.linalg.norm(torch.where(valid[..., None], p - f, torch.zeros_like(p)), dim=-1)
    inv = 1.0 / torch.where(valid, z, torch.ones_like(z)) - 1.0 / torch.where(valid, zt, torch.ones_like(zt))
    disp = K_s[:, 0, 0, None, None] * inv.abs()
    return (spatial * validf).sum(dim=(1, 2)) / n, (disp * validf).sum(dim=(1, 2)) / n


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
    """Edge masks of one or more frames from ``D^0`` (bool, per scale), and where their pixels
    are in the flattened ``(B, 1, H, W)`` map (:func:`edge_masks`).

    ``ms[h]``: ``(B, 1, H-h, W-h)``; ``cx[h]``, ``cy[h]``: same shape, per component.
    ``ms_pixels``: ``(batch, index)`` of every L^MS pixel of every scale, ``(n,)`` and ``(3, n)``
    (the pixel, its neighbour ``h`` to the right, ``h`` below). ``c_pixels``: ``(batch, index,
    alpha)`` of every L^C pixel of every scale and direction, ``(m,)``, ``(2, m)`` (the pixel and
    its neighbour) and ``(m,)`` (its scale's threshold).
    """

    ms: dict[int, torch.Tensor]
    cx: dict[int, torch.Tensor]
    cy: dict[int, torch.Tensor]
    ms_pixels: tuple[torch.Tensor, torch.Tensor]
    c_pixels: tuple[torch.Tensor, torch.Tensor, torch.Tensor]

    def share(self) -> dict[int, tuple[float, float]]:
        """Selected share of pixels per scale: ``(L^MS mask, L^C mask x-or-y)``."""
        return {
            h: (float(self.ms[h].float().mean()), float((self.cx[h] | self.cy[h]).float().mean()))
            for h in self.ms
        }


def _flat_pixels(m: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(batch, index)`` of the set pixels of ``m`` ``(B, 1, H-h, W-h)`` in a flattened ``(B, 1, H, W)`` map."""
    b, _, y, x = m.nonzero(as_tuple=True)
    return b, (b * H + y) * W + x


def edge_masks(d0: torch.Tensor, thr: EdgeThresholds) -> EdgeMasks:
    """Edge masks of ``d0`` ``(B, 1, H, W)`` with thresholds ``thr`` (paper Eq. edgemask on D^0).

    The edge losses gather only these pixels (a few percent), all scales at once, which keeps
    their forward and backward passes small; the gathering plan is made here, beside the step
    (:class:`StepLoader` runs on a background thread)."""
    ms, cx, cy = {}, {}, {}
    H, W = d0.shape[-2:]
    ms_b, ms_i, c_b, c_i, c_alpha = [], [], [], [], []
    with torch.no_grad():
        for h in thr.scales:
            gx, gy = si_gradient(d0, h)
            ms[h] = torch.sqrt(gx**2 + gy**2) >= thr.ms[h]
            rx, ry = ratio_gradient(d0, h)
            cx[h] = rx >= thr.c[h]
            cy[h] = ry >= thr.c[h]
            b, i = _flat_pixels(ms[h], H, W)
            ms_b.append(b)
            ms_i.append(torch.stack([i, i + h, i + h * W]))
            for m, step in ((cx[h], h), (cy[h], h * W)):
                b, i = _flat_pixels(m, H, W)
                c_b.append(b)
                c_i.append(torch.stack([i, i + step]))
                c_alpha.append(torch.full(b.shape, thr.c[h], dtype=d0.dtype, device=d0.device))
    return EdgeMasks(ms, cx, cy, (torch.cat(ms_b), torch.cat(ms_i, 1)),
                     (torch.cat(c_b), torch.cat(c_i, 1), torch.cat(c_alpha)))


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
    batch, index = masks.ms_pixels
    with torch.no_grad():
        c0, rx0, dy0 = d0.reshape(-1)[index]
        g0x, g0y = _si_step(rx0, c0), _si_step(dy0, c0)
    c, rx, dy = d.reshape(-1)[index]
    diff = torch.sqrt((_si_step(rx, c) - g0x) ** 2 + (_si_step(dy, c) - g0y) ** 2 + 1e-12)
    return _per_sample_sum(diff, batch, b) / (H * W)


def contrastive_loss(d: torch.Tensor, masks: EdgeMasks, mode: str = "hinge") -> torch.Tensor:
    """L^C (paper Eq. cl): at pixels where ``g^r_h[D^0] >= alpha_h``, penalise ``g^r_h[D]``.

    ``mode="squared"``: the paper's literal ``(alpha_h - g^r_h[D])^2``, which also pulls
    edges *stronger* than ``alpha_h`` down to it. ``mode="hinge"`` (default):
    ``max(0, alpha_h - g^r_h[D])^2``, the paper's stated intent ("we only need to ensure
    that an edge remains present"). Mean over the ``H*W`` pixels, summed over scales;
    the ratio gradient as :func:`ratio_gradient` (depth clamped to ``>= 1e-3`` m).
    The pixels and their thresholds ``alpha_h`` are those of ``masks`` (:func:`edge_masks`).

    Returns ``(B,)``.
    """
    if mode not in ("hinge", "squared"):
        raise ValueError(f"contrastive mode must be 'hinge' or 'squared', not {mode!r}")
    b, _, H, W = d.shape
    batch, index, alpha = masks.c_pixels
    centre, neighbour = d.reshape(-1)[index]
    e = alpha - _ratio_step(neighbour, centre)
    if mode == "hinge":
        e = e.clamp(min=0)
    return _per_sample_sum(e**2, batch, b) / (H * W)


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
