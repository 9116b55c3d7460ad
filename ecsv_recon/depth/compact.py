"""The project's compact stereo network: 2D correlation at 1/4, 2D aggregation, soft-argmin,
upsampling to full resolution (bilinear, or convex with learned weights), 16-channel
refinement at full resolution. Small enough (~0.4M parameters) that test-time
training runs on a CPU.

Convention
----------
- Inputs ``left``, ``right``: ``(B, 3, H, W)`` float in ``[0, 1]`` (grey replicated to 3
  channels), a rectified pair, any ``H, W`` (padded internally to a multiple of 8 at the
  bottom / right with edge values, cropped back).
- Output: ``(B, 1, H, W)`` disparity of the **left** view in pixels at the input
  resolution, ``d = x_left - x_right > 0`` (strictly positive: ``softplus + 1e-3``), so
  ``D = f * B / d`` is finite. ``max_disparity`` = 4 * ``disparities`` pixels (192 px).
- No normalisation layers and no dropout: train and eval mode compute the same function,
  batch size 1 is fine and the forward pass is deterministic.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

DISP_EPS = 1e-3  # smallest disparity the network returns (pixels)


@dataclass(frozen=True)
class CompactConfig:
    """Architecture hyper-parameters (stored in the weights file)."""

    feat_channels: int = 32
    disparities: int = 48  # candidates at 1/4 resolution -> 4 * 48 = 192 px at input res
    agg_channels: int = 64
    agg_low_channels: int = 96
    refine_channels: int = 16
    upsample: str = "bilinear"
    """How the 1/4-resolution disparity reaches full resolution before the refinement:
    ``bilinear``, or ``convex`` (each full-resolution pixel a learned convex combination of
    its 3x3 coarse neighbours, as RAFT upsamples flow; :func:`convex_upsample`), which can
    place a depth step anywhere inside a coarse pixel instead of ramping across 8 pixels."""


UPSAMPLE_MODES = ("bilinear", "convex")
UP = 4  # full resolution / the resolution of the cost volume


def bilinear_prior_logits() -> torch.Tensor:
    """``(1, 9 * UP * UP, 1, 1)`` logits whose softmax over the 9 neighbours is bilinear
    interpolation (``align_corners=False``, edges replicated): index ``n * UP * UP + sy * UP + sx``,
    neighbour ``n = 3 (dy + 1) + (dx + 1)``, sub-pixel ``(sy, sx)``. With them, zero extra
    logits make :func:`convex_upsample` equal ``F.interpolate(..., mode="bilinear")``."""
    w1 = torch.zeros(3, UP)  # [neighbour offset + 1, sub-pixel]
    for k in range(UP):
        o = (k + 0.5) / UP - 0.5  # sub-pixel centre relative to its coarse pixel's centre
        if o < 0:
            w1[0, k], w1[1, k] = -o, 1 + o
        else:
            w1[1, k], w1[2, k] = 1 - o, o
    w = w1[:, None, :, None] * w1[None, :, None, :]  # (dy, dx, sy, sx)
    return torch.log(w.clamp(min=1e-30)).reshape(1, 9 * UP * UP, 1, 1)


def convex_upsample(coarse: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """``(B, 1, h, w)`` coarse field -> ``(B, 1, UP h, UP w)``: each fine pixel the softmax-weighted
    mean of its coarse pixel's 3x3 neighbourhood (edges replicated), ``logits``
    ``(B, 9 * UP * UP, h, w)`` indexed as in :func:`bilinear_prior_logits`. The values are not
    rescaled (multiply a disparity by ``UP`` for fine pixels)."""
    b, _, h, w = coarse.shape
    weights = torch.softmax(logits.view(b, 9, UP, UP, h, w), dim=1)
    nb = F.unfold(F.pad(coarse, (1, 1, 1, 1), mode="replicate"), 3).view(b, 9, 1, 1, h, w)
    fine = (weights * nb).sum(1)  # (B, UP, UP, h, w)
    return fine.permute(0, 3, 1, 4, 2).reshape(b, 1, UP * h, UP * w)


def _conv(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1, act: bool = True) -> nn.Module:
    pad = dilation * (k - 1) // 2
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation)]
    if act:
        layers.append(nn.LeakyReLU(0.1, inplace=True))
    return nn.Sequential(*layers)


class _ResBlock(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.c1 = _conv(c, c)
        self.c2 = _conv(c, c, act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(x + self.c2(self.c1(x)), 0.1)


class FeatureNet(nn.Module):
    """``(B, 3, H, W)`` -> ``(B, C, H/4, W/4)`` unit-length feature vectors."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            _conv(3, 24, 5, stride=2),
            _conv(24, c, 3, stride=2),
            _ResBlock(c),
            _ResBlock(c),
            _conv(c, c, act=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def correlation_volume(fl: torch.Tensor, fr: torch.Tensor, disparities: int, block: int = 128) -> torch.Tensor:
    """Cosine correlation ``C[b, d, y, x] = <fl[:, :, y, x], fr[:, :, y, x - d]>``.

    Each image row is one batched matrix product of the left features of ``block`` columns
    against the right features they can match (``block + disparities - 1`` columns), and the
    ``disparities`` diagonals are gathered from it: a few large operations instead of one small
    product per candidate (the same values to rounding; memory ``B h block (block + disparities)``).

    Args:
        fl, fr: ``(B, C, h, w)`` left / right features.
        disparities: number of candidates ``d = 0 .. disparities - 1``.
    Returns:
        ``(B, disparities, h, w)`` (in the channels-last memory layout); 0 where ``x - d < 0``.
    """
    fl = F.normalize(fl, dim=1)
    fr = F.normalize(fr, dim=1)
    b, c, h, w = fl.shape
    rows_l = fl.permute(0, 2, 3, 1).reshape(b * h, w, c)  # (B h, w, C)
    rows_r = fr.permute(0, 2, 1, 3).reshape(b * h, c, w)  # (B h, C, w)
    cand = torch.arange(disparities, device=fl.device)
    parts = []
    for x0 in range(0, w, block):
        x1 = min(x0 + block, w)
        r0 = max(0, x0 - disparities + 1)  # the first right column a left column of the block can match
        dots = torch.bmm(rows_l[:, x0:x1], rows_r[:, :, r0:x1])  # (B h, x1 - x0, x1 - r0)
        xr = torch.arange(x0, x1, device=fl.device)[:, None] - cand[None, :]  # (x1 - x0, D): x - d
        vals = dots.gather(2, (xr - r0).clamp(min=0)[None].expand(b * h, -1, -1))
        parts.append(vals * (xr >= 0).to(vals.dtype))
    return torch.cat(parts, 1).view(b, h, w, disparities).permute(0, 3, 1, 2)


def edge_weighted_gradients(field: torch.Tensor, image: torch.Tensor,
                            gain: float = 10.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradients of a ``(B, 1, H, W)`` field, held down where its ``(B, 3, H, W)`` image is flat:
    ``|d field / dx| exp(-gain |dI / dx|)`` ``(B, 1, H, W-1)`` and the same along y ``(B, 1, H-1, W)``
    (first differences; the image gradient is the mean over its channels). The edge-aware
    smoothness terms of TTT (L^S) and of backbone training reduce these."""
    dx = (field[..., :, 1:] - field[..., :, :-1]).abs()
    dy = (field[..., 1:, :] - field[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return dx * torch.exp(-gain * ix), dy * torch.exp(-gain * iy)


def warp_right_to_left(right: torch.Tensor, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``right`` at ``x - d`` (bilinear, border padding): the right image in the left view.

    Args:
        right: ``(B, C, H, W)``.
        disparity: ``(B, 1, H, W)`` left-view disparity in pixels.
    Returns:
        warped ``(B, C, H, W)`` and a ``(B, 1, H, W)`` float mask, 1 where ``x - d`` lies
        inside the right image (pixel centres at integer coordinates).
    """
    b, _, h, w = right.shape
    xs = torch.arange(w, dtype=right.dtype, device=right.device).view(1, 1, w).expand(b, h, w)
    ys = torch.arange(h, dtype=right.dtype, device=right.device).view(1, h, 1).expand(b, h, w)
    xr = xs - disparity[:, 0]
    gx = (2.0 * xr + 1.0) / w - 1.0  # align_corners=False: pixel centre u -> (2u+1)/W - 1
    gy = (2.0 * ys + 1.0) / h - 1.0
    grid = torch.stack([gx, gy], -1)
    warped = F.grid_sample(right, grid, mode="bilinear", padding_mode="border", align_corners=False)
    inside = ((xr >= -0.5) & (xr <= w - 0.5)).to(right.dtype).unsqueeze(1)
    return warped, inside


class CompactStereoNet(nn.Module):
    """2D correlation stereo network (see the module docstring for the conventions)."""

    PAD_MULTIPLE = 8

    def __init__(self, config: CompactConfig | None = None) -> None:
        super().__init__()
        cfg = config or CompactConfig()
        self.config = cfg
        self.max_disparity = float(4 * cfg.disparities)
        c, a, al, r, nd = cfg.feat_channels, cfg.agg_channels, cfg.agg_low_channels, cfg.refine_channels, cfg.disparities
        self.features = FeatureNet(c)
        self.agg_in = nn.Sequential(_conv(nd + c, a), _conv(a, a))
        self.agg_down = nn.Sequential(_conv(a, al, stride=2), _conv(al, al))
        self.agg_up = _conv(al, a)
        self.agg_out = nn.Sequential(_conv(a, a), _conv(a, nd, act=False))
        self.cost_gain = nn.Parameter(torch.tensor(10.0))
        if cfg.upsample not in UPSAMPLE_MODES:
            raise ValueError(f"upsample must be one of {UPSAMPLE_MODES}, not {cfg.upsample!r}")
        if cfg.upsample == "convex":
            self._add_convex_head()
        self.refine = nn.Sequential(
            _conv(3 + 1 + 1, r),
            _conv(r, r, dilation=1),
            _conv(r, r, dilation=2),
            _conv(r, r, dilation=4),
            _conv(r, r, dilation=8),
            _conv(r, r, dilation=1),
            _conv(r, 1, act=False),
        )
        self.register_buffer("_candidates", torch.arange(nd, dtype=torch.float32).view(1, nd, 1, 1), persistent=False)

    def _add_convex_head(self) -> None:
        """The convex upsampling's weights, from the aggregated features; it starts as bilinear
        interpolation: the last layer's weights and bias are zero on top of the prior."""
        a = self.config.agg_channels
        self.up_mask = nn.Sequential(_conv(a, a), nn.Conv2d(a, 9 * UP * UP, 1))
        nn.init.zeros_(self.up_mask[-1].weight)
        nn.init.zeros_(self.up_mask[-1].bias)
        self.register_buffer("_up_prior", bilinear_prior_logits(), persistent=False)

    def add_convex_upsampling(self, seed: int = 0) -> None:
        """Switch this net, in place, from bilinear to convex upsampling (:func:`convex_upsample`)
        with a head that starts as bilinear, so its output is unchanged (to float rounding,
        ~1e-5 px) and training can learn to place a depth step inside a coarse pixel. The head's
        first layer is drawn from ``seed`` (the global random state is left as it was). A no-op
        on a net that upsamples convexly already."""
        if self.config.upsample == "convex":
            return
        p = next(self.parameters())
        self.config = replace(self.config, upsample="convex")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self._add_convex_head()
        self.to(device=p.device, dtype=p.dtype)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """``(B,3,H,W)``, ``(B,3,H,W)`` in [0,1] -> ``(B,1,H,W)`` left disparity (pixels, > 0)."""
        return self.forward_with_coarse(left, right)[0]

    def forward_with_coarse(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Like :meth:`forward`, plus the soft-argmin disparity before refinement, upsampled to
        the input resolution (pixels), both ``(B, 1, H, W)``: used for deep supervision."""
        h, w = left.shape[-2:]
        disp, up = self._forward_padded(*self.pad_pair(left, right))
        return disp[..., :h, :w], up[..., :h, :w]

    def pair_features(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The feature maps ``(fl, fr)``, each ``(B, C, H/4, W/4)``, of a pair already padded to
        a multiple of 8 (:meth:`pad_pair`): the input of :meth:`upsampled_coarse`."""
        x = left - 0.45
        y = right - 0.45
        f = self.features(torch.cat([x, y], 0))
        return f[: left.shape[0]], f[left.shape[0]:]

    def pad_pair(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pair padded at the bottom / right to a multiple of 8 (edge values), as :meth:`forward` pads it."""
        _check_pair(left, right)
        h, w = left.shape[-2:]
        m = self.PAD_MULTIPLE
        ph, pw = (-h) % m, (-w) % m
        if ph or pw:
            left = F.pad(left, (0, pw, 0, ph), mode="replicate")
            right = F.pad(right, (0, pw, 0, ph), mode="replicate")
        return left, right

    def upsampled_coarse(self, left: torch.Tensor, right: torch.Tensor, fl: torch.Tensor, fr: torch.Tensor) -> torch.Tensor:
        """The soft-argmin disparity from the features ``fl``, ``fr`` of the padded pair,
        upsampled to the padded input size in input pixels ``(B, 1, H', W')`` (the refinement's
        input; ``left``, ``right``: the padded pair, for the size only)."""
        return self._upsample(*self._coarse_and_context(fl, fr), left.shape[-2:])

    def refine_from_coarse(self, left: torch.Tensor, right: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
        """The refined disparity ``(B, 1, H, W)`` of the (unpadded) pair from the upsampled coarse
        disparity ``up`` of its padded form (:meth:`upsampled_coarse`): what :meth:`forward`
        computes after the aggregation, cropped back to ``H, W``."""
        h, w = left.shape[-2:]
        lp, rp = self.pad_pair(left, right)
        return self._refine(lp, rp, up)[..., :h, :w]

    def forward_from_features(self, left: torch.Tensor, right: torch.Tensor, fl: torch.Tensor,
                              fr: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` with the features ``(fl, fr)`` of the padded pair given (e.g. computed
        once per frame by :meth:`pair_features` of :meth:`pad_pair` and reused while the feature
        encoder is frozen): cost volume, aggregation and refinement only."""
        h, w = left.shape[-2:]
        lp, rp = self.pad_pair(left, right)
        return self._refine(lp, rp, self.upsampled_coarse(lp, rp, fl, fr))[..., :h, :w]

    def _coarse_and_context(self, fl: torch.Tensor, fr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The soft-argmin disparity ``(B, 1, h, w)`` and the aggregated features ``(B, A, h, w)``
        it came from (what the convex upsampling's weights are computed from)."""
        cost = correlation_volume(fl, fr, self.config.disparities)
        a0 = self.agg_in(torch.cat([cost, fl], 1))
        a1 = self.agg_down(a0)
        a1 = F.interpolate(a1, size=a0.shape[-2:], mode="bilinear", align_corners=False)
        a = a0 + self.agg_up(a1)
        logits = self.agg_out(a) + self.cost_gain * cost
        prob = torch.softmax(logits, 1)
        return (prob * self._candidates).sum(1, keepdim=True), a

    def _upsample(self, coarse: torch.Tensor, context: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """The coarse disparity at the padded input ``size`` in input pixels ``(B, 1, H', W')``."""
        if self.config.upsample == "convex":
            return UP * convex_upsample(coarse, self.up_mask(context) + self._up_prior)
        return UP * F.interpolate(coarse, size=size, mode="bilinear", align_corners=False)

    def _forward_padded(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        up = self._upsample(*self._coarse_and_context(*self.pair_features(left, right)), left.shape[-2:])
        return self._refine(left, right, up), up

    def _refine(self, left: torch.Tensor, right: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
        warped, _ = warp_right_to_left(right, up)
        err = (warped - left).abs().mean(1, keepdim=True)
        res = self.refine(torch.cat([left - 0.45, up / self.max_disparity * 4.0, err], 1))
        return F.softplus(up + res) + DISP_EPS

    def describe(self) -> dict:
        """Architecture name and config (stored with the weights)."""
        return {"arch": "compact", "config": asdict(self.config)}


def _check_pair(left: torch.Tensor, right: torch.Tensor) -> None:
    if left.ndim != 4 or left.shape[1] != 3:
        raise ValueError(f"left must be (B, 3, H, W), got {tuple(left.shape)}")
    if right.shape != left.shape:
        raise ValueError(f"right {tuple(right.shape)} must match left {tuple(left.shape)}")
