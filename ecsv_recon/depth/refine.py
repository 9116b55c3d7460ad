"""``compact-sgbm``: OpenCV SGBM disparity refined by a small learned residual U-Net.

SGBM (:class:`~ecsv_recon.depth.sgbm.SGBMStereo`, no gradient) gives an initial left
disparity ``d0`` and its validity (pixels SGBM itself kept, before hole filling). A U-Net
sees ``[left, right warped to left by d0, |warp error|, d0 / 64, validity]`` and outputs a
residual ``r``; the result is ``softplus_4(d0 + r) + 1e-3`` (softplus with beta 4: the
identity within 0.5 % for ``d >= 1 px``). The last layer starts at zero, so an untrained
net returns SGBM's disparity.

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
from .sgbm import SGBMStereo, _to_grey_u8, fill_invalid

DISP_SCALE = 64.0  # d0 is fed to the net as d0 / DISP_SCALE


@dataclass(frozen=True)
class RefineConfig:
    """Architecture hyper-parameters (stored in the weights file)."""

    channels: tuple[int, int, int, int] = (16, 24, 32, 48)  # full, 1/2, 1/4, 1/8 resolution
    sgbm_max_disparity: int = 192
    sgbm_block_size: int = 5

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))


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
        self.enc0 = nn.Sequential(_conv(self.IN_CHANNELS, c0), _conv(c0, c0))
        self.enc1 = nn.Sequential(_conv(c0, c1, stride=2), _conv(c1, c1))
        self.enc2 = nn.Sequential(_conv(c1, c2, stride=2), _conv(c2, c2))
        self.enc3 = nn.Sequential(_conv(c2, c3, stride=2), _conv(c3, c3, dilation=2), _conv(c3, c3, dilation=4))
        self.dec2 = nn.Sequential(_conv(c3 + c2, c2), _conv(c2, c2))
        self.dec1 = nn.Sequential(_conv(c2 + c1, c1), _conv(c1, c1))
        self.dec0 = nn.Sequential(_conv(c1 + c0, c0), _conv(c0, c0))
        self.head = nn.Conv2d(c0, 1, 3, 1, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    # ------------------------------------------------------------------ SGBM part (no grad)

    @torch.no_grad()
    def sgbm_init(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SGBM left disparity (filled, pixels, ``>= 1e-3``) and validity mask (1 where SGBM
        kept the pixel), both ``(B, 1, H, W)``, on ``left``'s device and dtype."""
        _check_pair(left, right)
        ds, vs = [], []
        m = self.sgbm
        pad = m.num_disparities
        import cv2

        for l, r in zip(left, right):
            lg, rg = _to_grey_u8(l), _to_grey_u8(r)
            lp = cv2.copyMakeBorder(lg, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            rp = cv2.copyMakeBorder(rg, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            raw = m._matcher.compute(lp, rp)[:, pad:].astype(np.float32) / 16.0
            valid = raw > 0
            ds.append(np.maximum(fill_invalid(raw, valid), DISP_EPS).astype(np.float32))
            vs.append(valid.astype(np.float32))
        d0 = torch.from_numpy(np.stack(ds)[:, None]).to(device=left.device, dtype=left.dtype)
        v0 = torch.from_numpy(np.stack(vs)[:, None]).to(device=left.device, dtype=left.dtype)
        return d0, v0

    # ------------------------------------------------------------------ learned part

    def refine(self, left: torch.Tensor, right: torch.Tensor, d0: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Refined disparity ``(B, 1, H, W)`` (pixels) from the pair and SGBM's ``d0``,
        ``valid`` (all ``(B, ., H, W)``, ``H, W`` multiples of 8). Differentiable w.r.t. the
        parameters (and the images through the warp)."""
        warped, inside = warp_right_to_left(right, d0)
        err = (warped - left).abs().mean(1, keepdim=True) * inside
        x = torch.cat([left - 0.45, warped - 0.45, err, d0 / DISP_SCALE, valid * inside], 1)
        e0 = self.enc0(x)
        e1 = self.enc1(e0)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        up = lambda t, ref: F.interpolate(t, size=ref.shape[-2:], mode="bilinear", align_corners=False)  # noqa: E731
        y = self.dec2(torch.cat([up(e3, e2), e2], 1))
        y = self.dec1(torch.cat([up(y, e1), e1], 1))
        y = self.dec0(torch.cat([up(y, e0), e0], 1))
        res = self.head(y)
        return F.softplus(d0 + res, beta=4.0) + DISP_EPS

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
