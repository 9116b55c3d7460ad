"""A PSMNet-class network (Chang & Chen, CVPR 2018: spatial pyramid pooling features, a
concatenation cost volume at 1/4, three stacked 3D hourglasses, soft-argmin over 192
disparities), for users with a GPU who bring weights.

The module layout and parameter names follow the authors' "stackhourglass" model, so
their released checkpoints (e.g. ``pretrained_model_KITTI2015.tar``, a dict with
``state_dict`` whose keys start with ``module.``) load with
``load_backbone("psmnet", weights=PATH)``. Written for this project; no code is copied.

Convention: the backbone interface of :mod:`ecsv_recon.depth` (``(B,3,H,W)`` in [0,1] in,
``(B,1,H,W)`` left disparity in pixels out, strictly positive). Inside, images are
normalised with the ImageNet mean / std the checkpoints were trained with and padded at
the bottom / right to a multiple of 16 and at least 256 px (the pyramid pooling uses 64x64
windows at 1/4 resolution), then cropped back.

Batch norm: its running statistics are **frozen** (the batch-norm layers stay in eval mode
even under ``model.train()``), so test-time training at batch size 1 does not corrupt
them; the affine parameters still train.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .compact import DISP_EPS, _check_pair

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def _conv_bn(cin: int, cout: int, k: int, stride: int, pad: int, dilation: int) -> nn.Sequential:
    padding = dilation if dilation > 1 else pad
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, padding, dilation=dilation, bias=False), nn.BatchNorm2d(cout))


def _conv_bn3d(cin: int, cout: int, k: int, stride: int, pad: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, k, stride, pad, bias=False), nn.BatchNorm3d(cout))


class _Residual(nn.Module):
    """Two 3x3 conv+BN with a skip (ReLU only after the first)."""

    def __init__(self, cin: int, cout: int, stride: int, dilation: int, project: bool) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_conv_bn(cin, cout, 3, stride, 1, dilation), nn.ReLU(inplace=True))
        self.conv2 = _conv_bn(cout, cout, 3, 1, 1, dilation)
        self.downsample = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)) if project else None
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + skip


def _stage(cin: int, cout: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
    layers = [_Residual(cin, cout, stride, dilation, project=stride != 1 or cin != cout)]
    layers += [_Residual(cout, cout, 1, dilation, project=False) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class _SPPFeatures(nn.Module):
    """``(B,3,H,W)`` normalised image -> ``(B,32,H/4,W/4)`` features with pyramid pooling."""

    def __init__(self) -> None:
        super().__init__()
        self.firstconv = nn.Sequential(
            _conv_bn(3, 32, 3, 2, 1, 1), nn.ReLU(inplace=True),
            _conv_bn(32, 32, 3, 1, 1, 1), nn.ReLU(inplace=True),
            _conv_bn(32, 32, 3, 1, 1, 1), nn.ReLU(inplace=True),
        )
        self.layer1 = _stage(32, 32, 3, 1, 1)
        self.layer2 = _stage(32, 64, 16, 2, 1)
        self.layer3 = _stage(64, 128, 3, 1, 1)
        self.layer4 = _stage(128, 128, 3, 1, 2)
        for i, win in zip((1, 2, 3, 4), (64, 32, 16, 8)):
            setattr(self, f"branch{i}", nn.Sequential(nn.AvgPool2d(win, win), _conv_bn(128, 32, 1, 1, 0, 1), nn.ReLU(inplace=True)))
        self.lastconv = nn.Sequential(_conv_bn(320, 128, 3, 1, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(128, 32, 1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.layer1(self.firstconv(x))
        raw = self.layer2(x)
        skip = self.layer4(self.layer3(raw))
        size = skip.shape[-2:]
        pooled = [
            F.interpolate(getattr(self, f"branch{i}")(skip), size=size, mode="bilinear", align_corners=False)
            for i in (4, 3, 2, 1)
        ]
        return self.lastconv(torch.cat([raw, skip, *pooled], 1))


class _Hourglass3d(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_conv_bn3d(c, 2 * c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = _conv_bn3d(2 * c, 2 * c, 3, 1, 1)
        self.conv3 = nn.Sequential(_conv_bn3d(2 * c, 2 * c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(_conv_bn3d(2 * c, 2 * c, 3, 1, 1), nn.ReLU(inplace=True))
        self.conv5 = nn.Sequential(nn.ConvTranspose3d(2 * c, 2 * c, 3, 2, 1, output_padding=1, bias=False), nn.BatchNorm3d(2 * c))
        self.conv6 = nn.Sequential(nn.ConvTranspose3d(2 * c, c, 3, 2, 1, output_padding=1, bias=False), nn.BatchNorm3d(c))

    def forward(self, x, presqu, postsqu):
        out = self.conv1(x)
        pre = self.conv2(out)
        pre = F.relu(pre + postsqu) if postsqu is not None else F.relu(pre)
        out = self.conv4(self.conv3(pre))
        up = self.conv5(out)
        post = F.relu(up + presqu) if presqu is not None else F.relu(up + pre)
        return self.conv6(post), pre, post


class PSMNet(nn.Module):
    """PSMNet (stacked hourglass) behind the backbone interface; ``max_disparity`` = 192."""

    PAD_MULTIPLE = 16
    MIN_SIZE = 256

    def __init__(self, max_disparity: int = 192) -> None:
        super().__init__()
        if max_disparity % 4:
            raise ValueError("max_disparity must be a multiple of 4")
        self.max_disparity = float(max_disparity)
        self._nd = int(max_disparity)
        self.feature_extraction = _SPPFeatures()
        self.dres0 = nn.Sequential(_conv_bn3d(64, 32, 3, 1, 1), nn.ReLU(inplace=True), _conv_bn3d(32, 32, 3, 1, 1), nn.ReLU(inplace=True))
        self.dres1 = nn.Sequential(_conv_bn3d(32, 32, 3, 1, 1), nn.ReLU(inplace=True), _conv_bn3d(32, 32, 3, 1, 1))
        self.dres2 = _Hourglass3d(32)
        self.dres3 = _Hourglass3d(32)
        self.dres4 = _Hourglass3d(32)
        for i in (1, 2, 3):
            setattr(self, f"classif{i}", nn.Sequential(_conv_bn3d(32, 32, 3, 1, 1), nn.ReLU(inplace=True),
                                                       nn.Conv3d(32, 1, 3, 1, 1, bias=False)))
        self.register_buffer("_mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_candidates", torch.arange(self._nd, dtype=torch.float32).view(1, -1, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> "PSMNet":
        """Set train mode, but keep every batch-norm layer in eval mode (frozen statistics)."""
        super().train(mode)
        for m in self.modules():
            if isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
                m.eval()
        return self

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """``(B,3,H,W)`` pair in [0,1] -> ``(B,1,H,W)`` left disparity (pixels, > 0)."""
        _check_pair(left, right)
        h, w = left.shape[-2:]
        m = self.PAD_MULTIPLE
        hp = max(self.MIN_SIZE, h + (-h) % m)
        wp = max(self.MIN_SIZE, w + (-w) % m)
        left = (left - self._mean) / self._std
        right = (right - self._mean) / self._std
        if (hp, wp) != (h, w):
            left = F.pad(left, (0, wp - w, 0, hp - h), mode="replicate")
            right = F.pad(right, (0, wp - w, 0, hp - h), mode="replicate")
        fl = self.feature_extraction(left)
        fr = self.feature_extraction(right)
        nd4 = self._nd // 4
        b, c, hh, ww = fl.shape
        cost = fl.new_zeros(b, 2 * c, nd4, hh, ww)
        for d in range(nd4):
            if d == 0:
                cost[:, :c, 0] = fl
                cost[:, c:, 0] = fr
            elif d < ww:
                cost[:, :c, d, :, d:] = fl[..., d:]
                cost[:, c:, d, :, d:] = fr[..., :-d]
        cost0 = self.dres0(cost)
        cost0 = self.dres1(cost0) + cost0
        out1, pre1, post1 = self.dres2(cost0, None, None)
        out1 = out1 + cost0
        out2, _, post2 = self.dres3(out1, pre1, post1)
        out2 = out2 + cost0
        out3, _, _ = self.dres4(out2, pre1, post2)
        out3 = out3 + cost0
        c1 = self.classif1(out1)
        c2 = self.classif2(out2) + c1
        c3 = self.classif3(out3) + c2
        vol = F.interpolate(c3, size=(self._nd, hp, wp), mode="trilinear", align_corners=False)[:, 0]
        disp = (torch.softmax(vol, 1) * self._candidates).sum(1, keepdim=True)
        return disp[..., :h, :w].clamp_min(DISP_EPS)

    def describe(self) -> dict:
        return {"arch": "psmnet", "config": {"max_disparity": self._nd}}
