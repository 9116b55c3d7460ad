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
    m = SGBMRefineNet(RefineConfig(gate="none"))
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


def test_gate_valid_keeps_sgbm_fill_in_holes():
    torch.manual_seed(4)
    m = SGBMRefineNet(RefineConfig(gate="valid"))
    with torch.no_grad():
        m.head.bias.copy_(torch.tensor([9.0] + [0.0] * 8))  # all weight on the most negative offset
        left, right = _shifted_pair(64, 128, 9)
        left[..., 20:40, 40:70] = 0.5  # a textureless patch: SGBM leaves holes there
        right[..., 20:40, 31:61] = 0.5
        d, d0 = m.forward_with_init(left, right)
        _, valid = m.sgbm_init(left, right)
    hole = valid == 0
    assert hole.any() and (~hole).any()
    big = d0 >= 3.0
    assert torch.allclose(d[hole & big], d0[hole & big], atol=1e-2)  # holes: SGBM's fill, untouched
    corr = (d - d0)[~hole & big]
    assert float(corr.mean()) < -1.5  # matched pixels: the correction acts


@pytest.mark.parametrize("gate", ["none", "valid"])
def test_untrained_is_sgbm_for_every_gate(gate):
    torch.manual_seed(0)
    m = SGBMRefineNet(RefineConfig(gate=gate))
    left, right = _shifted_pair(64, 128, 9, seed=5)
    with torch.no_grad():
        d = m(left, right)
        s = SGBMStereo()(left, right)
    big = s >= 1.0
    assert torch.allclose(d[big], s[big], atol=1e-2)


def test_weights_without_gate_load_as_ungated(tmp_path):
    m = SGBMRefineNet(RefineConfig(channels=(8, 8, 16, 16), gate="none"))
    path = tmp_path / "old.pt"
    save_weights(m, path)
    ck = torch.load(path, weights_only=True)
    del ck["config"]["gate"]  # a file written before the option existed
    torch.save(ck, path)
    assert load_backbone("compact-sgbm", weights=path).config.gate == "none"
    assert SGBMRefineNet().config.gate == "valid"  # the default for new nets


def test_bad_gate_rejected():
    with pytest.raises(ValueError):
        RefineConfig(gate="sometimes")


def test_training_with_real_unlabelled_pairs_and_correction_prior(tmp_path):
    import cv2
    import numpy as np

    from ecsv_recon.depth.train import load_real_pairs
    from ecsv_recon.errors import InputError

    real = tmp_path / "real"
    for side in ("image_l", "image_r"):
        (real / side).mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(2):
        big = cv2.resize(rng.integers(0, 255, (40, 90), dtype=np.uint8), (180, 80), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(real / "image_l" / f"{i:06d}.png"), big[:, 6:166])
        cv2.imwrite(str(real / "image_r" / f"{i:06d}.png"), big[:, :160])
    assert len(load_real_pairs(real)) == 2
    with pytest.raises(InputError):
        load_real_pairs(tmp_path / "nothing")
    cfg = TrainConfig(steps=2, seed=3, batch=1, crop=(96, 64), pairs=2, initial_pairs=2, val_pairs=1,
                      val_every=2, ckpt_every=1, num_threads=None, arch="compact-sgbm", refine={"gate": "valid"},
                      real_dir=str(real), real_weight=1.0, real_batch=1, corr_weight=0.1)
    rec = train_backbone(tmp_path / "w.pt", cfg, tmp_path / "data")
    assert rec["steps_done"] == 2 and rec["config"]["real_weight"] == 1.0
    m = load_backbone("compact-sgbm", weights=tmp_path / "w.pt")
    assert m.config.gate == "valid"


@pytest.fixture(scope="module")
def gt_pairs():
    from ecsv_recon.depth.evaluate import default_pairs_dir, load_gt_pairs

    if not default_pairs_dir().is_dir():
        pytest.skip("GT pairs (../shared/data/stereo_pairs_gt_disparity) not present")
    return {p["name"]: p for p in load_gt_pairs(default_pairs_dir())}


@pytest.fixture(scope="module")
def shipped_and_sgbm():
    torch.set_num_threads(1)
    return load_backbone("compact-sgbm"), load_backbone("sgbm")  # shipped weights (fails if missing)


@pytest.mark.parametrize("width", [384, 640])
def test_shipped_weights_not_worse_than_sgbm_on_kitti2015(gt_pairs, shipped_and_sgbm, width):
    """Regression guard for ecsv_recon/data/backbone_compact_sgbm.pt (measured: 1.237 vs SGBM
    1.268 px at 384 wide, 0.932 vs 0.940 at 640; docs/backbone.md)."""
    from ecsv_recon.depth.evaluate import evaluate_pair

    net, sgbm = shipped_and_sgbm
    p = gt_pairs["kitti2015_000046"]
    ours = evaluate_pair(net, p["left"], p["right"], p["gt"], p["masks"], width)[0]["all"]
    ref = evaluate_pair(sgbm, p["left"], p["right"], p["gt"], p["masks"], width)[0]["all"]
    margin = 0.01 if width == 384 else 0.0  # at 384 the untrained net (= SGBM) must not pass
    assert ours["epe"] <= ref["epe"] - margin, (ours, ref)
    assert ours["d1"] <= ref["d1"] + 0.002, (ours, ref)  # measured 4.85 vs 4.89 % / 3.16 vs 3.19 %


def test_shipped_weights_not_worse_than_sgbm_on_middlebury_all(gt_pairs, shipped_and_sgbm):
    """Middlebury-Q Motorcycle, all pixels with GT, native size (measured 1.519 vs SGBM 1.524 px)."""
    from ecsv_recon.depth.evaluate import evaluate_pair

    net, sgbm = shipped_and_sgbm
    p = gt_pairs["middlebury2014Q_motorcycle"]
    ours = evaluate_pair(net, p["left"], p["right"], p["gt"], p["masks"])[0]
    ref = evaluate_pair(sgbm, p["left"], p["right"], p["gt"], p["masks"])[0]
    assert ours["all"]["epe"] <= ref["all"]["epe"], (ours, ref)
    assert ours["nonocc"]["epe"] <= ref["nonocc"]["epe"], (ours, ref)
    assert net.config.gate == "valid"


def test_shipped_weights_meet_issue_13_on_the_real_pairs_at_full_size(gt_pairs, shipped_and_sgbm):
    """Issue 13's absolute targets, at the GT's own size: KITTI 2015 EPE <= 0.89 px and D1 <=
    3.1 %, Middlebury-Q EPE <= 1.52 px (measured 0.882 px, 3.09 %, 1.519 px)."""
    from ecsv_recon.depth.evaluate import evaluate_pair

    net, _ = shipped_and_sgbm
    kitti = gt_pairs["kitti2015_000046"]
    k = evaluate_pair(net, kitti["left"], kitti["right"], kitti["gt"], kitti["masks"])[0]["all"]
    assert k["epe"] <= 0.89 and k["d1"] <= 0.031, k
    mb = gt_pairs["middlebury2014Q_motorcycle"]
    m = evaluate_pair(net, mb["left"], mb["right"], mb["gt"], mb["masks"])[0]["all"]
    assert m["epe"] <= 1.52, m


@pytest.mark.parametrize("name", ["sgbm", "compact-sgbm"])
def test_sgbm_backbones_copy_and_pickle(name):
    """The OpenCV matcher inside is rebuilt on copy (TTT benchmarks deepcopy the start weights;
    worker processes pickle them)."""
    import copy
    import pickle

    from ecsv_recon.depth import load_backbone

    m = load_backbone(name)
    g = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, 40, 96, generator=g)
    right = torch.roll(left, -3, dims=-1)
    want = m(left, right)
    for other in (copy.deepcopy(m), pickle.loads(pickle.dumps(m))):
        assert torch.equal(other(left, right), want)
