"""``compact-sgbm``: OpenCV SGBM disparity refined by a small learned residual U-Net.

SGBM (:class:`~ecsv_recon.depth.sgbm.SGBMStereo`, no gradient) gives an initial left
disparity ``d0`` and its validity (pixels SGBM itself kept, before hole filling). A small
U-Net (full, 1/2, 1/4, 1/8 resolution, no normalisation) then corrects it, in one of two
modes (:class:`RefineConfig` ``local_offsets``):

- ``local`` (``K = local_offsets > 0``, default ``K = 4``, step 0.5 px): a matching cost
  of high-passed grey images at the ``2K+1`` offsets ``d0 + k * step`` (5x5 box
  aggregated, normalised by its mean over the offsets), with ``d0 / 64`` and the validity,
  goes into the U-Net, which returns ``2K+1`` logits; ``d = d0 + sum softmax(logits -
  gain * cost) * offsets``, so the correction is bounded by ``+-K * step`` (2 px).
- ``residual`` (``K = 0``): the U-Net sees ``[left, right warped to left by d0, |warp
  error|, d0 / 64, validity]`` and regresses an unbounded residual ``r``; ``d = d0 + r``.

Gate (:class:`RefineConfig` ``gate``): ``"valid"`` (default) multiplies the correction by
SGBM's validity and the in-image mask, so SGBM's filled holes keep SGBM's hole fill
exactly; ``"none"`` lets the correction act everywhere.

The output is ``softplus_4(d) + 1e-3`` (softplus with beta 4: the identity within 0.5 %
for ``d >= 1 px``). The last layer (and ``gain``) start at zero, so an untrained net
returns SGBM's disparity (for either gate).

Convention (the backbone interface of :mod:`ecsv_recon.depth`)
--------------------------------------------------------------
- Inputs ``left``, ``right``: ``(B, 3, H, W)`` float in ``[0, 1]``, a rectified pair, any
  ``H, W`` (padded internally to a multiple of 8 with edge values, cropped back).
- Output: ``(B, 1, H, W)`` left-view disparity in pixels, ``>= 1e-3``; differentiable
  w.r.t. the U-Net parameters (not w.r.t. the images through ``d0``: SGBM is computed
  under ``no_grad``), so test-time training fine-tunes the refinement.
- ``max_disparity`` = SGBM's range (192 px) plus what the residual may add; losses ignore
  GT beyond 192 px.
- No normalisation layers: train and eval mode compute the same function; deterministic.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .compact import DISP_EPS, _check_pair, _conv, warp_right_to_left
from .sgbm import SGBMStereo, _to_grey_u8

DISP_SCALE = 64.0  # d0 is fed to the net as d0 / DISP_SCALE
GATES = ("none", "valid")


@dataclass(frozen=True)
class RefineConfig:
    """Architecture hyper-parameters (stored in the weights file)."""

    channels: tuple[int, int, int, int] = (16, 24, 32, 48)  # full, 1/2, 1/4, 1/8 resolution
    sgbm_max_disparity: int = 192
    sgbm_block_size: int = 5
    # K > 0 (default): "local" mode, the U-Net sees a matching cost at 2K+1 offsets
    # d0 + k * offset_step around d0 and returns logits; the output is d0 + the soft-argmin
    # offset (within +-K * offset_step). 0: "residual" mode, the U-Net regresses an
    # unbounded residual from the images.
    local_offsets: int = 4
    offset_step: float = 0.5
    # Where the learned correction may act: "valid" (default) only where SGBM found a match
    # (the correction is multiplied by SGBM's validity and the in-image mask, so SGBM's
    # filled holes stay SGBM's hole fill exactly); "none" everywhere. Weights files
    # written before this option existed carry no "gate" and load as "none".
    gate: str = "valid"

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if self.gate not in GATES:
            raise ValueError(f"gate must be one of {GATES}, got {self.gate!r}")


class SGBMRefineNet(nn.Module):
    """SGBM initialisation + residual U-Net refinement (see the module docstring)."""

    PAD_MULTIPLE = 8
    IN_CHANNELS = 3 + 3 + 1 + 1 + 1

    def __init__(self, config: RefineConfig | dict | None = None) -> None:
        super().__init__()
        if isinstance(config, dict):
            config = RefineConfig(**config)
        cfg = config or RefineConfig()
        self.config = cfg
        self.sgbm = SGBMStereo(cfg.sgbm_max_disparity, cfg.sgbm_block_size)
        self.max_disparity = float(self.sgbm.max_disparity)
        c0, c1, c2, c3 = cfg.channels
        k = cfg.local_offsets
        n_off = 2 * k + 1
        cin = self.IN_CHANNELS if k == 0 else n_off + 1 + 1 + 1
        self.enc0 = nn.Sequential(_conv(cin, c0), _conv(c0, c0))
        self.enc1 = nn.Sequential(_conv(c0, c1, stride=2), _conv(c1, c1))
        self.enc2 = nn.Sequential(_conv(c1, c2, stride=2), _conv(c2, c2))
        self.enc3 = nn.Sequential(_conv(c2, c3, stride=2), _conv(c3, c3, dilation=2), _conv(c3, c3, dilation=4))
        self.dec2 = nn.Sequential(_conv(c3 + c2, c2), _conv(c2, c2))
        self.dec1 = nn.Sequential(_conv(c2 + c1, c1), _conv(c1, c1))
        self.dec0 = nn.Sequential(_conv(c1 + c0, c0), _conv(c0, c0))
        self.head = nn.Conv2d(c0, 1 if k == 0 else n_off, 3, 1, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        if k > 0:
            self.cost_gain = nn.Parameter(torch.tensor(0.0))  # 0: uniform weights -> exactly d0 at init
            self.register_buffer("_offsets", cfg.offset_step * torch.arange(-k, k + 1, dtype=torch.float32).view(1, -1, 1, 1),
                                 persistent=False)

    # ------------------------------------------------------------------ SGBM part (no grad)

    @torch.no_grad()
    def sgbm_init(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SGBM left disparity (filled, pixels, ``>= 1e-3``) and validity mask (1 where SGBM
        kept the pixel), both ``(B, 1, H, W)``, on ``left``'s device and dtype."""
        _check_pair(left, right)
        ds, vs = [], []
        for l, r in zip(left, right):
            d, valid = self.sgbm.filled_disparity_numpy(_to_grey_u8(l), _to_grey_u8(r))
            ds.append(d)
            vs.append(valid.astype(np.float32))
        d0 = torch.from_numpy(np.stack(ds)[:, None]).to(device=left.device, dtype=left.dtype)
        v0 = torch.from_numpy(np.stack(vs)[:, None]).to(device=left.device, dtype=left.dtype)
        return d0, v0

    # ------------------------------------------------------------------ learned part

    def refine(self, left: torch.Tensor, right: torch.Tensor, d0: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Refined disparity ``(B, 1, H, W)`` (pixels) from the pair and SGBM's ``d0``,
        ``valid`` (all ``(B, ., H, W)``, ``H, W`` multiples of 8). Differentiable w.r.t. the
        parameters (and the images through the warp)."""
        if self.config.local_offsets > 0:
            return self._refine_local(left, right, d0, valid)
        warped, inside = warp_right_to_left(right, d0)
        err = (warped - left).abs().mean(1, keepdim=True) * inside
        x = torch.cat([left - 0.45, warped - 0.45, err, d0 / DISP_SCALE, valid * inside], 1)
        res = self.head(self._unet(x))
        if self.config.gate == "valid":
            res = res * (valid * inside)
        return F.softplus(d0 + res, beta=4.0) + DISP_EPS

    def _unet(self, x: torch.Tensor) -> torch.Tensor:
        """Encoder-decoder features ``(B, C, H, W)`` of the stacked inputs ``x``."""
        e0 = self.enc0(x)
        e1 = self.enc1(e0)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        up = lambda t, ref: F.interpolate(t, size=ref.shape[-2:], mode="bilinear", align_corners=False)  # noqa: E731
        y = self.dec2(torch.cat([up(e3, e2), e2], 1))
        y = self.dec1(torch.cat([up(y, e1), e1], 1))
        return self.dec0(torch.cat([up(y, e0), e0], 1))

    def local_cost(self, left: torch.Tensor, right: torch.Tensor, d0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Matching cost at the offsets around ``d0``: ``(B, 2K+1, H, W)``, normalised by its
        mean over the offsets (so it does not depend on contrast), and the in-image mask of
        the centre offset ``(B, 1, H, W)``. The cost is the 5x5 box-filtered absolute
        difference of high-passed grey images (grey minus its 7x7 box mean)."""
        w = torch.tensor([0.299, 0.587, 0.114], dtype=left.dtype, device=left.device).view(1, 3, 1, 1)
        hp = lambda t: (g := (t * w).sum(1, keepdim=True)) - F.avg_pool2d(F.pad(g, (3, 3, 3, 3), mode="replicate"), 7, 1)  # noqa: E731
        gl, gr = hp(left), hp(right)
        costs = []
        inside0 = None
        for off in self._offsets.view(-1):
            warped, inside = warp_right_to_left(gr, d0 + off)
            if inside0 is None or float(off) == 0.0:
                inside0 = inside
            c = (warped - gl).abs()
            costs.append(F.avg_pool2d(F.pad(c, (2, 2, 2, 2), mode="replicate"), 5, 1))
        cost = torch.cat(costs, 1)
        return cost / (cost.mean(1, keepdim=True) + 1e-3), inside0

    def _refine_local(self, left: torch.Tensor, right: torch.Tensor, d0: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        cost, inside = self.local_cost(left, right, d0)
        x = torch.cat([cost - 1.0, d0 / DISP_SCALE, valid * inside, inside], 1)
        logits = self.head(self._unet(x)) - self.cost_gain * cost
        offset = (torch.softmax(logits, 1) * self._offsets).sum(1, keepdim=True)
        if self.config.gate == "valid":
            offset = offset * (valid * inside)
        return F.softplus(d0 + offset, beta=4.0) + DISP_EPS

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """``(B,3,H,W)``, ``(B,3,H,W)`` in [0,1] -> ``(B,1,H,W)`` left disparity (pixels, > 0)."""
        out, _ = self.forward_with_init(left, right)
        return out

    def forward_with_init(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Like :meth:`forward`, plus SGBM's filled disparity ``d0`` ``(B, 1, H, W)`` (no grad)."""
        _check_pair(left, right)
        h, w = left.shape[-2:]
        d0, valid = self.sgbm_init(left, right)
        m = self.PAD_MULTIPLE
        ph, pw = (-h) % m, (-w) % m
        if ph or pw:
            pad = lambda t: F.pad(t, (0, pw, 0, ph), mode="replicate")  # noqa: E731
            left, right, d0p, valid = pad(left), pad(right), pad(d0), pad(valid)
        else:
            d0p = d0
        out = self.refine(left, right, d0p, valid)
        return out[..., :h, :w], d0

    def describe(self) -> dict:
        """Architecture name and config (stored with the weights)."""
        cfg = asdict(self.config)
        cfg["channels"] = list(cfg["channels"])
        return {"arch": "compact-sgbm", "config": cfg}
