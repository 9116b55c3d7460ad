"""Stereo backbones: interface, gradients, determinism, weights, quality on held-out synthetic
pairs, SGBM, PSMNet weight handling, evaluation helpers and resumable training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ecsv_recon.depth import (
    BACKBONES,
    SHIPPED_COMPACT,
    build_backbone,
    image_to_tensor,
    load_backbone,
    predict_disparity,
    right_view_disparity,
    save_weights,
)
from ecsv_recon.depth.compact import (
    UP,
    CompactConfig,
    CompactStereoNet,
    bilinear_prior_logits,
    convex_upsample,
    correlation_volume,
    warp_right_to_left,
)
from ecsv_recon.depth.evaluate import read_pfm
from ecsv_recon.depth.synthdata import SynthStereoSource
from ecsv_recon.depth.train import disparity_errors
from ecsv_recon.errors import InputError, UserError

# Measured with the shipped weights (docs/backbone.md): EPE on held-out synthetic val pairs
# 1000 / 1001 is 3.26 / 2.57 px (hard pairs: GT up to 78 px), the constant-median predictor
# 14.4 / 8.9 px (ratio 0.23 / 0.29). Thresholds keep margin.
SHIPPED_EPE_MAX = 4.5
SHIPPED_NAIVE_RATIO = 0.4


@pytest.fixture(scope="module")
def net() -> CompactStereoNet:
    torch.manual_seed(0)
    return CompactStereoNet()


@pytest.fixture(scope="module")
def val_pairs():
    src = SynthStereoSource(seed=0, split="val")
    return [src.render(i) for i in (1000, 1001)]


def test_registry_names():
    assert set(BACKBONES) == {"compact", "compact-sgbm", "psmnet", "sgbm"}
    assert BACKBONES["compact"].shipped_weights == SHIPPED_COMPACT


@pytest.mark.parametrize("hw", [(37, 53), (112, 384), (64, 40)])
def test_compact_any_size_positive(net, hw):
    h, w = hw
    g = torch.Generator().manual_seed(1)
    left, right = torch.rand(2, 3, h, w, generator=g), torch.rand(2, 3, h, w, generator=g)
    with torch.no_grad():
        d = net(left, right)
    assert d.shape == (2, 1, h, w)
    assert torch.isfinite(d).all() and (d > 0).all()
    assert net.max_disparity == 192.0


def test_compact_rejects_bad_shapes(net):
    with pytest.raises(ValueError):
        net(torch.rand(1, 1, 32, 32), torch.rand(1, 1, 32, 32))
    with pytest.raises(ValueError):
        net(torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 40))


def test_gradient_reaches_every_parameter(net):
    left, right = torch.rand(1, 3, 48, 96), torch.rand(1, 3, 48, 96)
    net.zero_grad()
    net(left, right).mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
    nonzero = sum(int(p.grad.abs().sum() > 0) for p in net.parameters())
    assert nonzero == len(list(net.parameters()))


def test_batch1_train_mode_deterministic_and_equal_to_eval(net):
    left, right = torch.rand(1, 3, 56, 88), torch.rand(1, 3, 56, 88)
    outs, grads = [], []
    net.train()
    for _ in range(2):
        net.zero_grad()
        d = net(left, right)
        d.square().mean().backward()
        outs.append(d.detach().clone())
        grads.append(torch.cat([p.grad.flatten() for p in net.parameters()]).clone())
    net.eval()
    with torch.no_grad():
        d_eval = net(left, right)
    assert torch.equal(outs[0], outs[1])
    assert torch.equal(grads[0], grads[1])
    assert torch.allclose(outs[0], d_eval, atol=1e-6)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in net.modules())


def test_correlation_peaks_at_true_shift():
    g = torch.Generator().manual_seed(2)
    fr = torch.randn(1, 8, 5, 40, generator=g)
    shift = 3
    fl = torch.zeros_like(fr)
    fl[..., shift:] = fr[..., :-shift]  # left feature at x equals right feature at x - 3
    c = correlation_volume(fl, fr, 8)
    assert c.shape == (1, 8, 5, 40)
    assert torch.allclose(c[0, shift, :, shift:], torch.ones(5, 40 - shift), atol=1e-5)
    assert (c[0, :, :, 10:].argmax(0) == shift).all()
    assert (c[0, 5, :, :5] == 0).all()


@pytest.mark.parametrize("shape, disparities, block", [((2, 8, 3, 40), 12, 128), ((1, 4, 2, 50), 12, 16),
                                                     ((1, 4, 2, 9), 16, 4)])
def test_correlation_equals_its_formula_in_blocks_and_past_the_width(shape, disparities, block):
    """The batched product per block of columns against the formula, candidate by candidate
    (float64), values and gradients: one block, several, and more candidates than columns."""
    g = torch.Generator().manual_seed(4)
    fl, fr = (torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(2))
    nl, nr = torch.nn.functional.normalize(fl, dim=1), torch.nn.functional.normalize(fr, dim=1)
    w = shape[-1]
    ref = torch.zeros(shape[0], disparities, *shape[2:], dtype=torch.float64)
    for d in range(min(disparities, w)):
        ref[:, d, :, d:] = (nl[..., d:] * nr[..., : w - d]).sum(1)
    got = correlation_volume(fl, fr, disparities, block)
    assert got.shape == ref.shape and torch.allclose(got, ref, atol=1e-12)
    weights = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    g_ref = torch.autograd.grad((ref * weights).sum(), (fl, fr))
    g_got = torch.autograd.grad((got * weights).sum(), (fl, fr))
    assert all(torch.allclose(a, b, atol=1e-12) for a, b in zip(g_ref, g_got))


def test_warp_with_constant_disparity_recovers_left():
    g = torch.Generator().manual_seed(3)
    right = torch.rand(1, 3, 6, 30, generator=g)
    left = torch.zeros_like(right)
    left[..., 4:] = right[..., :-4]
    warped, inside = warp_right_to_left(right, torch.full((1, 1, 6, 30), 4.0))
    assert torch.allclose(warped[..., 4:], left[..., 4:], atol=1e-6)
    assert inside[..., :3].sum() == 0 and inside[..., 4:].min() == 1


def test_convex_upsample_with_the_prior_is_bilinear():
    coarse = torch.rand(2, 1, 5, 7) * 30
    logits = bilinear_prior_logits().expand(2, -1, 5, 7)
    expected = torch.nn.functional.interpolate(coarse, scale_factor=UP, mode="bilinear", align_corners=False)
    assert torch.allclose(convex_upsample(coarse, logits), expected, atol=1e-5)


def test_convex_upsample_can_place_a_step_between_two_fine_pixels():
    # a disparity step 10 -> 40 between coarse columns 1 and 2; bilinear ramps over UP fine pixels
    coarse = torch.tensor([10.0, 10.0, 40.0, 40.0]).view(1, 1, 1, 4).expand(1, 1, 3, 4).contiguous()
    ramp = torch.nn.functional.interpolate(coarse, scale_factor=UP, mode="bilinear", align_corners=False)[0, 0, 4]
    assert ((ramp > 10.5) & (ramp < 39.5)).sum() >= UP  # the blur the option exists for
    logits = torch.full((1, 9, UP, UP, 3, 4), -30.0)
    logits[:, 4] = 0.0  # every fine pixel takes its own coarse pixel: a step at the coarse boundary
    fine = convex_upsample(coarse, logits.view(1, 9 * UP * UP, 3, 4))[0, 0, 4]
    assert torch.allclose(fine, torch.tensor([10.0] * (2 * UP) + [40.0] * (2 * UP)), atol=1e-4)


def test_convex_net_starts_as_the_bilinear_one_and_roundtrips(tmp_path, net):
    convex = CompactStereoNet(CompactConfig(upsample="convex")).eval()
    missing = convex.load_state_dict(net.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("up_mask.") for k in missing)
    left, right = torch.rand(1, 3, 40, 72), torch.rand(1, 3, 40, 72)
    with torch.no_grad():
        assert torch.allclose(convex(left, right), net(left, right), atol=1e-4)
        convex.up_mask[-1].bias.normal_()  # a trained head: no longer bilinear
        moved = convex(left, right)
    assert (moved - net(left, right)).abs().max() > 1e-3
    save_weights(convex, tmp_path / "c.pt", half=False)
    back = load_backbone("compact", weights=tmp_path / "c.pt")
    assert back.config.upsample == "convex"
    with torch.no_grad():
        assert torch.allclose(back(left, right), moved, atol=1e-5)
    with pytest.raises(ValueError, match="upsample"):
        CompactStereoNet(CompactConfig(upsample="nearest"))


def test_save_and_load_roundtrip(tmp_path, net):
    path = tmp_path / "w.pt"
    save_weights(net, path, meta={"note": "test"}, half=False)
    loaded = load_backbone("compact", weights=path)
    left, right = torch.rand(1, 3, 40, 64), torch.rand(1, 3, 40, 64)
    with torch.no_grad():
        assert torch.allclose(loaded(left, right), net.eval()(left, right), atol=1e-5)
    with pytest.raises(InputError):
        load_backbone("psmnet", weights=path)  # arch recorded in the file is 'compact'


def test_shipped_weights_load_and_are_small():
    assert SHIPPED_COMPACT.is_file(), "ecsv_recon/data/backbone_compact.pt must ship"
    assert SHIPPED_COMPACT.stat().st_size < 5_000_000
    model = load_backbone("compact")
    assert not model.training
    assert SHIPPED_COMPACT.with_suffix(".json").is_file()


def test_shipped_net_beats_naive_baseline_on_heldout_synthetic(val_pairs):
    model = load_backbone("compact")
    for s in val_pairs:
        valid = s.disparity > 0
        d = predict_disparity(model, s.left, s.right)
        ours = disparity_errors(d, s.disparity, valid)["epe"]
        naive = disparity_errors(np.full_like(d, np.median(s.disparity[valid])), s.disparity, valid)["epe"]
        assert ours < SHIPPED_EPE_MAX, ours
        assert ours < SHIPPED_NAIVE_RATIO * naive, (ours, naive)


def test_predict_disparity_scales_with_width(val_pairs):
    model = load_backbone("compact")
    s = val_pairs[0]
    full = predict_disparity(model, s.left, s.right)
    half = predict_disparity(model, s.left, s.right, size=(192, 64))
    assert full.shape == (128, 384) and half.shape == (64, 192) and half.dtype == np.float32
    valid = s.disparity > 0
    ratio = np.median(half[valid[::2, ::2]]) / np.median(full[valid])
    assert 0.4 < ratio < 0.6


def test_right_view_disparity_shape_and_grad(net):
    left, right = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48, requires_grad=True)
    d = right_view_disparity(net, left, right)
    assert d.shape == (1, 1, 32, 48) and (d > 0).all()
    d.mean().backward()
    assert right.grad is not None


def test_hole_fill_tells_occlusions_from_mismatches():
    """Background 10 px, a near block at 30 px (columns 50-79). The 20 columns left of it
    (30-49) are occluded in the right view; a textureless hole straddles the block's right
    edge (columns 70-85, rows 12-17). The occluded band takes the background; the hole's
    block part takes the block (its 8-direction median), where a row-wise background fill
    puts the background."""
    from ecsv_recon.depth.sgbm import background_fill, fill_invalid, occluded_pixels

    disp = np.full((30, 120), 10.0, np.float32)
    disp[5:25, 50:80] = 30.0
    valid = np.ones_like(disp, bool)
    valid[5:25, 30:50] = False  # occluded: x - 10 lands behind the block's right-image span [20, 50)
    valid[12:18, 70:86] = False  # mismatched: a textureless patch
    given = np.where(valid, disp, 0.0)
    occluded = occluded_pixels(given, valid, background_fill(given, valid))
    assert occluded[5:25, 30:50].all() and not occluded[12:18, 70:84].any()
    filled = fill_invalid(given, valid)
    assert np.array_equal(filled[5:25, 30:50], disp[5:25, 30:50])
    assert np.array_equal(filled[12:18, 70:80], disp[12:18, 70:80])  # the block
    assert np.array_equal(filled[12:18, 81:86], disp[12:18, 81:86])  # the background beside it
    assert (background_fill(given, valid)[12:18, 70:80] == 10.0).all()
    assert np.array_equal(fill_invalid(disp, np.ones_like(valid)), disp)


def test_sgbm_interface_and_quality(val_pairs):
    sgbm = load_backbone("sgbm")
    assert sum(p.numel() for p in sgbm.parameters()) == 0
    s = val_pairs[0]
    left, right = image_to_tensor(s.left), image_to_tensor(s.right)
    d = sgbm(left, right)
    assert d.shape == (1, 1, 128, 384) and (d > 0).all() and not d.requires_grad
    valid = s.disparity > 0
    epe = disparity_errors(d[0, 0].numpy(), s.disparity, valid)["epe"]
    naive = disparity_errors(np.full_like(s.disparity, np.median(s.disparity[valid])), s.disparity, valid)["epe"]
    assert epe < 0.5 * naive
    with pytest.raises(UserError):
        load_backbone("sgbm", weights=SHIPPED_COMPACT)


def test_psmnet_needs_weights(tmp_path):
    with pytest.raises(UserError, match="weights"):
        load_backbone("psmnet")
    with pytest.raises(InputError):
        load_backbone("psmnet", weights=tmp_path / "missing.tar")
    bad = tmp_path / "bad.tar"
    torch.save({"state_dict": {"module.nope": torch.zeros(1)}}, bad)
    with pytest.raises(InputError, match="do not fit"):
        load_backbone("psmnet", weights=bad)
    with pytest.raises(UserError, match="unknown backbone"):
        load_backbone("leastereo")


def test_psmnet_loads_official_style_checkpoint(tmp_path):
    ref = build_backbone("psmnet")
    state = {f"module.{k}": v for k, v in ref.state_dict().items() if not k.endswith("num_batches_tracked")}
    path = tmp_path / "pretrained_model_KITTI2015.tar"
    torch.save({"epoch": 300, "state_dict": state}, path)
    model = load_backbone("psmnet", weights=path)
    assert abs(sum(p.numel() for p in model.parameters()) - 5.22e6) < 0.01e6
    model.train()
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert bns and not any(m.training for m in bns)


def test_read_pfm_roundtrip(tmp_path):
    img = np.arange(12, dtype=np.float32).reshape(3, 4)
    img[0, 0] = np.inf
    path = tmp_path / "d.pfm"
    with open(path, "wb") as fh:
        fh.write(b"Pf\n4 3\n-1.0\n")
        fh.write(np.flipud(img).astype("<f4").tobytes())
    out = read_pfm(path)
    assert out.shape == (3, 4) and np.isinf(out[0, 0])
    assert np.array_equal(out[1:], img[1:])
    with pytest.raises(InputError):
        read_pfm(tmp_path / "none.pfm")


def test_disparity_errors_known_values():
    gt = np.array([[10.0, 10.0, 100.0, 50.0]], dtype=np.float32)
    pred = np.array([[10.5, 14.0, 104.0, 0.0]], dtype=np.float32)
    valid = np.array([[True, True, True, False]])
    m = disparity_errors(pred, gt, valid)
    assert m["epe"] == pytest.approx((0.5 + 4 + 4) / 3)
    assert m["d1"] == pytest.approx(1 / 3)  # 4 px on 10 is bad; 4 px on 100 is < 5 %
    assert m["bad1"] == pytest.approx(2 / 3)


def test_cli_rejects_bad_train_arguments(tmp_path, capsys):
    from ecsv_recon_cli.main import main

    for args, says in ((["--steps", "0"], "--steps"), (["--threads", "0"], "--threads"),
                       (["--photo-weight", "-1"], "--photo-weight must be >= 0")):
        with pytest.raises(SystemExit) as exc:
            main(["train-backbone", str(tmp_path / "w.pt"), *args])
        assert exc.value.code == 2
        assert says in capsys.readouterr().err
    for out, says in ((tmp_path / "w.txt", "must end in .pt"), (tmp_path / "typo" / "w.pt", "does not exist")):
        with pytest.raises(SystemExit) as exc:
            main(["train-backbone", str(out), "--steps", "1"])
        assert exc.value.code == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "typo").exists()


@pytest.mark.slow
def test_cli_eval_backbone_json(capsys):
    import json

    from ecsv_recon.depth.evaluate import default_pairs_dir
    from ecsv_recon_cli.main import main

    if not default_pairs_dir().is_dir():
        pytest.skip("GT pairs not present")
    main(["eval-backbone", "--backbone", "sgbm", "--synthetic", "0", "--json"])
    rows = json.loads(capsys.readouterr().out)
    kitti = [r for r in rows if r["dataset"] == "kitti2015_000046/all" and r["size"] == "1242x375"][0]
    assert kitti["epe"] < 1.5 and kitti["d1"] < 0.06  # measured 0.89 px, 3.1 %


def test_image_to_tensor_scales_by_dtype_and_refuses_unscaled_floats():
    """Audit of session 20 (the Python API): a 0-255 float or a 16-bit pair was taken as [0, 1]
    floats, and gave disparities 8x and 2000x too large without a word."""
    from ecsv_recon.depth import image_to_tensor

    img = np.full((4, 6, 3), 200, np.uint8)
    ref = image_to_tensor(img)
    assert torch.allclose(image_to_tensor(img.astype(np.uint16) * 257), ref)
    assert torch.allclose(image_to_tensor(img.astype(np.float32) / 255), ref)
    with pytest.raises(ValueError, match=r"\[0, 1\].*pass it as uint8"):
        image_to_tensor(img.astype(np.float32))
    with pytest.raises(TypeError, match="uint8, uint16 or float"):
        image_to_tensor(img.astype(np.int32))


def test_add_convex_upsampling_keeps_the_output_and_the_random_state():
    """TTT's ``upsample: convex`` adds the head to the shipped bilinear net: D^0 must stay D^0."""
    net = load_backbone("compact")
    left, right = torch.rand(1, 3, 40, 64, generator=torch.Generator().manual_seed(1)), torch.rand(1, 3, 40, 64)
    with torch.no_grad():
        before = net(left, right)
    state = torch.random.get_rng_state()
    net.add_convex_upsampling(seed=3)
    assert torch.equal(torch.random.get_rng_state(), state) and net.config.upsample == "convex"
    with torch.no_grad():
        after = net(left, right)
    assert float((after - before).abs().max()) < 1e-3
    other = load_backbone("compact")
    other.add_convex_upsampling(seed=3)
    assert all(torch.equal(a, b) for a, b in zip(net.up_mask.parameters(), other.up_mask.parameters()))
    n = len(list(net.parameters()))
    net.add_convex_upsampling(seed=4)  # already convex: nothing changes
    assert len(list(net.parameters())) == n
