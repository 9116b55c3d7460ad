"""``compact-sgbm`` (SGBM + learned residual refinement): interface, SGBM identity at
initialisation, gradients, determinism, weights round trip, training hook."""

from __future__ import annotations

import json

import pytest
import torch

from ecsv_recon.depth import BACKBONES, SHIPPED_COMPACT_SGBM, build_backbone, load_backbone, save_weights
from ecsv_recon.depth.refine import RefineConfig, SGBMRefineNet
from ecsv_recon.depth.sgbm import SGBMStereo
from ecsv_recon.depth.train import TrainConfig, train_backbone


def _shifted_pair(h: int, w: int, shift: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A textured left image and its right view with constant disparity ``shift`` px."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 1, h // 2 + 1, (w + shift) // 2 + 2, generator=g)
    big = torch.nn.functional.interpolate(base, scale_factor=2, mode="bilinear", align_corners=False)
    big = big[..., :h, : w + shift].repeat(1, 3, 1, 1)
    left = big[..., :w].contiguous()  # left[x] = big[x] = right[x - shift]
    right = big[..., shift: shift + w].contiguous()
    return left, right


@pytest.fixture(scope="module")
def net() -> SGBMRefineNet:
    torch.manual_seed(0)
    return SGBMRefineNet()


def test_registered():
    spec = BACKBONES["compact-sgbm"]
    assert spec.learned and spec.shipped_weights == SHIPPED_COMPACT_SGBM
    assert isinstance(build_backbone("compact-sgbm"), SGBMRefineNet)


@pytest.mark.parametrize("hw", [(37, 53), (64, 96)])
def test_any_size_positive(net, hw):
    h, w = hw
    left, right = torch.rand(2, 3, h, w), torch.rand(2, 3, h, w)
    with torch.no_grad():
        d = net(left, right)
    assert d.shape == (2, 1, h, w)
    assert torch.isfinite(d).all() and (d >= 1e-3).all()
    assert net.max_disparity == 192.0


def test_local_offsets_bounded(net):
    torch.manual_seed(4)
    m = SGBMRefineNet()
    with torch.no_grad():
        m.head.bias.copy_(torch.tensor([9.0] + [0.0] * 8))  # all weight on the most negative offset
        left, right = _shifted_pair(64, 128, 9)
        d = m(left, right)
        s = m.sgbm(left, right)
    big = s >= 3.0
    diff = (d - s)[big]
    assert float(diff.min()) > -2.0 - 1e-3 and float(diff.max()) < 0.0  # within -K * step = -2 px
    assert float(diff.mean()) < -1.9


def test_untrained_equals_sgbm_and_recovers_shift(net):
    left, right = _shifted_pair(64, 128, 9)
    with torch.no_grad():
        d = net(left, right)
        s = SGBMStereo()(left, right)
    big = s >= 1.0
    assert torch.allclose(d[big], s[big], atol=1e-2)  # zero-initialised head: softplus_4(d0) + 1e-3
    core = d[0, 0, 8:-8, 24:-8]
    assert abs(float(core.median()) - 9.0) < 0.25


@pytest.mark.parametrize("offsets", [4, 0])
def test_gradient_reaches_every_parameter_and_batch_independent(offsets):
    torch.manual_seed(1)
    m = SGBMRefineNet(RefineConfig(local_offsets=offsets))
    with torch.no_grad():  # leave the zero init so that every layer gets gradient
        m.head.weight.normal_(0, 0.01)
    left, right = _shifted_pair(48, 96, 5, seed=2)
    left2, right2 = _shifted_pair(48, 96, 11, seed=3)
    m.zero_grad()
    m(left, right).mean().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().sum()) > 0, name
    with torch.no_grad():
        m.train()
        a = m(left, right)
        m.eval()
        b = m(left, right)
        both = m(torch.cat([left, left2]), torch.cat([right, right2]))
    assert torch.equal(a, b)  # no normalisation layers, deterministic
    assert torch.allclose(both[:1], a, atol=1e-5)


@pytest.mark.parametrize("offsets", [4, 0])
def test_weights_round_trip(tmp_path, offsets):
    torch.manual_seed(2)
    m = SGBMRefineNet(RefineConfig(channels=(8, 8, 16, 16), local_offsets=offsets))
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0, 0.05)
    path = tmp_path / "w.pt"
    save_weights(m, path, meta={"x": 1}, half=False)
    back = load_backbone("compact-sgbm", weights=path)
    assert back.config.channels == (8, 8, 16, 16) and back.config.local_offsets == offsets
    left, right = _shifted_pair(32, 64, 4)
    with torch.no_grad():
        assert torch.allclose(back(left, right), m(left, right), atol=1e-5)


def test_training_hook_writes_compact_sgbm_weights(tmp_path):
    cfg = TrainConfig(steps=2, seed=3, batch=1, crop=(96, 64), pairs=2, initial_pairs=2, val_pairs=1,
                      val_every=2, ckpt_every=1, num_threads=None, arch="compact-sgbm")
    rec = train_backbone(tmp_path / "w.pt", cfg, tmp_path / "data")
    assert rec["arch"] == "compact-sgbm" and rec["steps_done"] == 2
    assert json.loads((tmp_path / "w.json").read_text())["arch"] == "compact-sgbm"
    m = load_backbone("compact-sgbm", weights=tmp_path / "w.pt")
    assert isinstance(m, SGBMRefineNet)
