"""Issue 14's speed levers of test-time training: a frozen, cached part of the compact net
(``freeze``), bfloat16 autocast (``autocast``) and a fixed step budget (``step_budget``)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from ecsv_recon.depth import build_backbone, right_view_disparity
from ecsv_recon.errors import ConfigError
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.ttt import TTTConfig, run_ttt
from ecsv_recon.ttt.step import FROZEN_MODULES, FrozenInputs, left_disparity, right_disparity
from ecsv_recon.ttt.trainer import budget_plans

SIZE = (104, 32)


def _net() -> torch.nn.Module:
    torch.manual_seed(0)
    return build_backbone("compact").eval()


def _pair(b=2, h=30, w=70):  # not multiples of 8: the padding path
    g = torch.Generator().manual_seed(1)
    return torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)


def _frozen(m, left, right, mode):
    flip = lambda t: torch.flip(t, dims=[-1])  # noqa: E731
    lp, rp = m.pad_pair(left, right)
    ql, qr = m.pad_pair(flip(right), flip(left))
    fl, fr = m.pair_features(lp, rp)
    gl, gr = m.pair_features(ql, qr)
    if mode == "features":
        return FrozenInputs(mode, (fl, fr), (gl, gr))
    return FrozenInputs(mode, (m.upsampled_coarse(lp, rp, fl, fr),), (m.upsampled_coarse(ql, qr, gl, gr),))


@pytest.mark.parametrize("mode", ["features", "coarse"])
def test_split_forward_equals_forward(mode):
    m = _net()
    left, right = _pair()
    with torch.no_grad():
        fz = _frozen(m, left, right, mode)
        assert torch.equal(left_disparity(m, left, right, fz), m(left, right))
        assert torch.equal(right_disparity(m, left, right, fz), right_view_disparity(m, left, right))
        # frames of a step are a selection of the cached ones (another batch: last bits differ)
        sel = fz.select([1])
        assert torch.allclose(left_disparity(m, left[1:], right[1:], sel), m(left[1:], right[1:]), rtol=1e-5, atol=1e-4)


def _seq(short_street):
    return open_sequence(short_street)


def _cfg(**kw):
    base = dict(epochs=2, size=SIZE, lr=1e-3, pairs_per_step=2, seed=0, threads=1)
    base.update(kw)
    return TTTConfig(**base)


def _changed(before: dict, after: dict, prefix: str) -> bool:
    return any(not torch.equal(before[k], after[k]) for k in before if k.startswith(prefix))


@pytest.mark.parametrize("mode", ["features", "coarse"])
def test_freeze_keeps_the_frozen_part_and_trains_the_rest(short_street, tmp_path, mode):
    seq = _seq(short_street)
    m = _net()
    start = {k: v.clone() for k, v in m.state_dict().items()}
    res = run_ttt(seq, seq.gt_poses, m, _cfg(freeze=mode), tmp_path / "run")
    frozen = FROZEN_MODULES[mode]
    for name in frozen:
        assert not _changed(start, res.state_dict, name), name
    assert _changed(start, res.state_dict, "refine")
    assert _changed(start, res.state_dict, "agg_in") == (mode == "features")
    assert all(p.requires_grad for p in m.parameters())  # restored after the run
    assert (tmp_path / "run" / "ttt" / f"frozen-{mode}.npy").is_file()
    assert res.skipped_steps == 0 and res.epochs[-1]["loss"] < res.epochs[0]["loss"]


def test_freeze_and_bf16_are_deterministic_and_differ_from_float32(short_street, tmp_path):
    seq = _seq(short_street)
    runs = [run_ttt(seq, seq.gt_poses, _net(), _cfg(freeze="features", autocast="bf16"), tmp_path / f"r{k}")
            for k in range(2)]
    for k in runs[0].state_dict:
        assert torch.equal(runs[0].state_dict[k], runs[1].state_dict[k])
    fp32 = run_ttt(seq, seq.gt_poses, _net(), _cfg(freeze="features", autocast="none"), tmp_path / "fp32")
    assert _changed(fp32.state_dict, runs[0].state_dict, "refine")


def test_freeze_needs_the_compact_net(short_street, tmp_path):
    class Plain(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(6, 1, 3, padding=1)

        def forward(self, left, right):
            return 8.0 * torch.exp(0.01 * self.conv(torch.cat([left, right], 1)))

    seq = _seq(short_street)
    with pytest.raises(ConfigError, match="freeze"):
        run_ttt(seq, seq.gt_poses, Plain(), _cfg(freeze="features"), tmp_path)


def test_step_budget_cuts_the_steps(short_street, tmp_path):
    seq = _seq(short_street)  # 12 frames, 11 pairs, 2 per step: 6 steps per epoch
    res = run_ttt(seq, seq.gt_poses, _net(), _cfg(epochs=5, step_budget=1.5, freeze="coarse"), tmp_path)
    assert sum(e["steps"] for e in res.epochs) == 18 and [e["steps"] for e in res.epochs] == [6, 6, 6]
    assert budget_plans([[1, 2, 3], [4, 5, 6], [7]], 4) == [[1, 2, 3], [4]]
    assert budget_plans([[1, 2], [3]], 10) == [[1, 2], [3]]


def test_default_epochs_give_short_clips_min_steps(short_street, tmp_path):
    """``epochs`` None: the paper's 20, raised on a short clip to ``min_steps`` optimiser steps
    (the fit of a 12-frame room still improved from 20 to 60 epochs, a street's from 60 to 120);
    a number is exact."""
    assert TTTConfig().epoch_count(11) == 120 and TTTConfig().epoch_count(50) == 27  # 12 and 51 frames
    assert TTTConfig().epoch_count(66) == 20  # 67 frames
    assert TTTConfig(epochs=3).epoch_count(11) == 3 and TTTConfig(epochs=0).epoch_count(11) == 0
    assert TTTConfig(min_steps=0).epoch_count(4) == 20 and TTTConfig().epoch_count(0) == 20
    seq = _seq(short_street)  # 12 frames, 11 pairs, 2 per step: 6 steps per epoch
    res = run_ttt(seq, seq.gt_poses, _net(), _cfg(epochs=None, min_steps=130, freeze="coarse"), tmp_path)
    assert len(res.epochs) == 22 and sum(e["steps"] for e in res.epochs) == 132
    with pytest.raises(ConfigError, match="min_steps"):
        TTTConfig(min_steps=-1).validate()
    # min_steps acts on the default epochs only: runs with a number keep the key they had before it
    assert TTTConfig(epochs=20, min_steps=1).key() == TTTConfig(epochs=20, min_steps=999).key()
    assert TTTConfig(min_steps=1).key() != TTTConfig(min_steps=999).key() != TTTConfig(epochs=20).key()


def test_new_settings_validated_and_off_by_default_keep_the_key():
    for bad in (dict(freeze="all"), dict(autocast="fp16"), dict(step_budget=-1.0), dict(row_crop=0.0),
                dict(row_crop=1.5), dict(row_crop=0.5, freeze="features")):
        with pytest.raises(ConfigError):
            TTTConfig(**bad).validate()
    c = TTTConfig(freeze="none", autocast="none", step_budget=0.0, channels_last=False, parallel_halves=False,
                  edge_source="d0", epochs=20)
    # the key of a run with the levers off is the key of the same settings before they existed
    import hashlib
    from dataclasses import fields

    d = {f.name: getattr(c, f.name) for f in fields(TTTConfig)
         if f.name not in ("device", "threads", "freeze", "autocast", "step_budget", "channels_last", "window",
                           "window_overlap", "w_s", "s_edge_gain", "keyframe_stride", "row_crop", "parallel_halves", "edge_source", "memory_cache_mb",
                           "min_steps")}
    old = hashlib.sha1(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]
    assert c.key() == old
    assert TTTConfig(freeze="features", autocast="none").key() != old
    assert TTTConfig(channels_last=True, autocast="none").key() != old
    assert TTTConfig(window=16, autocast="none").key() != old
    assert TTTConfig(row_crop=0.5, autocast="none").key() != old
    assert TTTConfig(losses=(*TTTConfig.losses, "s"), autocast="none").key() != old
    assert replace(c, memory_cache_mb=0).key() == c.key()  # the same results: the same run
    with pytest.raises(ConfigError, match="memory_cache_mb"):
        TTTConfig(memory_cache_mb=-1).validate()


def test_autocast_auto_resolves_to_a_mode_this_cpu_has():
    from ecsv_recon.ttt.step import resolve_autocast

    cpu = torch.device("cpu")
    assert resolve_autocast("none", cpu) == "none" and resolve_autocast("bf16", cpu) == "bf16"
    native = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert resolve_autocast("auto", cpu) == ("bf16" if native else "none")


def test_channels_last_is_deterministic_and_restores_the_layout(short_street, tmp_path):
    seq = _seq(short_street)
    nets = [_net(), _net()]
    runs = [run_ttt(seq, seq.gt_poses, m, _cfg(channels_last=True, autocast="none"), tmp_path / f"r{k}")
            for k, m in enumerate(nets)]
    for k in runs[0].state_dict:
        assert torch.equal(runs[0].state_dict[k], runs[1].state_dict[k])
    assert all(p.is_contiguous() for p in nets[0].parameters())
    plain = run_ttt(seq, seq.gt_poses, _net(), _cfg(autocast="none"), tmp_path / "plain")
    # another memory layout: other rounding (Adam amplifies it in the weights), the same training
    assert runs[0].epochs[-1]["loss"] == pytest.approx(plain.epochs[-1]["loss"], rel=0.02)
    assert runs[0].epochs[-1]["loss"] < runs[0].epochs[0]["loss"]


def test_a_row_band_scores_its_pixels_as_the_whole_frame_does():
    """pair_loss on rows [y0, y1) with the intrinsics moved up by y0 equals pair_loss on the whole
    frame over the pixels of those rows whose flow target stays inside them."""
    from ecsv_recon.ttt import losses as L
    from ecsv_recon.ttt.step import RigTensors, StepData

    g = torch.Generator().manual_seed(3)
    H, W, y0, y1 = 40, 64, 9, 29
    K = torch.tensor([[[50.0, 0, 31.5], [0, 50.0, 19.5], [0, 0, 1]]])
    rig = RigTensors(K, K.clone(), torch.eye(4)[None], 50.0, 50.0, 0.5)
    src, tgt = 4 + 4 * torch.rand(1, 1, H, W, generator=g), 4 + 4 * torch.rand(1, 1, H, W, generator=g)
    Q = torch.eye(4)[None]
    Q[0, :3, 3] = torch.tensor([0.05, 0.08, -0.2])  # a move with a vertical part
    flow = 3 * torch.randn(1, H, W, 2, generator=g)
    mask = torch.rand(1, H, W, generator=g) > 0.2
    data = StepData(torch.zeros(1, 3, H, W), torch.zeros(1, 3, H, W), t_flow=flow, t_mask=mask, t_Q=Q, d0=src)
    band = data.crop_rows(y0, y1)
    assert band.row0 == y0 and band.left.shape[-2] == y1 - y0 and band.t_mask.shape == (1, y1 - y0, W)
    Kb = rig.from_row(band.row0).K_l
    assert torch.equal(Kb[0, 1, 2], K[0, 1, 2] - y0) and torch.equal(Kb[0, :2, :2], K[0, :2, :2])
    cropped = L.pair_loss(band.d0, tgt[..., y0:y1, :], band.t_flow, band.t_mask, Kb, Kb, Q)
    rows = torch.arange(H)[None, :, None]
    target_v = rows + flow[..., 1]
    keep = mask & (rows >= y0) & (rows < y1) & (target_v >= y0) & (target_v <= y1 - 1)
    whole = L.pair_loss(src, tgt, flow, keep, K, K, Q)
    assert int(cropped.n_valid) == int(whole.n_valid) > 100
    assert torch.allclose(cropped.loss, whole.loss, rtol=1e-5)


def test_row_crop_trains_on_bands_deterministically(short_street, tmp_path):
    from ecsv_recon.ttt.trainer import row_bands

    cfg = _cfg(row_crop=0.5, autocast="none")
    bands = row_bands(cfg, 0, 200)
    assert {y1 - y0 for y0, y1 in bands} == {SIZE[1] // 2}
    assert min(y0 for y0, _ in bands) == 0 and max(y1 for _, y1 in bands) == SIZE[1]  # every row is drawn
    assert row_bands(cfg, 0, 5) == bands[:5] and row_bands(cfg, 1, 5) != bands[:5]
    assert row_bands(_cfg(), 0, 3) == [None] * 3
    seq = _seq(short_street)
    runs = [run_ttt(seq, seq.gt_poses, _net(), cfg, tmp_path / f"r{k}") for k in range(2)]
    for k in runs[0].state_dict:
        assert torch.equal(runs[0].state_dict[k], runs[1].state_dict[k])
    whole = run_ttt(seq, seq.gt_poses, _net(), _cfg(autocast="none"), tmp_path / "whole")
    assert _changed(whole.state_dict, runs[0].state_dict, "refine")
    assert runs[0].skipped_steps == 0 and runs[0].epochs[-1]["loss"] < runs[0].epochs[0]["loss"]


def test_parallel_halves_give_the_batched_gradient_and_are_deterministic(short_street, tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    from ecsv_recon.ttt.step import StepData, split_disparity, split_gradients

    m = _net()
    left, right = _pair(b=3)
    params = list(m.parameters())
    cfg = _cfg(autocast="none")
    target = torch.linspace(2, 9, 3)[:, None, None, None]
    with ThreadPoolExecutor(1) as twin:
        halves = split_disparity(m, cfg, StepData(left, right), twin)
        assert [h.shape[0] for h in halves] == [2, 1]
        loss = ((torch.cat(halves) - target) ** 2).mean()
        grads = split_gradients(torch.autograd.grad(loss, halves), halves, params, twin)
    ((m(left, right) - target) ** 2).mean().backward()
    for p, g in zip(params, grads):  # the same sums in another order: equal to rounding
        assert float((g - p.grad).norm()) <= 1e-5 * float(p.grad.norm()) + 1e-9
    seq = _seq(short_street)
    runs = [run_ttt(seq, seq.gt_poses, _net(), _cfg(parallel_halves=True, autocast="none"), tmp_path / f"r{k}")
            for k in range(2)]
    for k in runs[0].state_dict:
        assert torch.equal(runs[0].state_dict[k], runs[1].state_dict[k])
    plain = run_ttt(seq, seq.gt_poses, _net(), _cfg(autocast="none"), tmp_path / "plain")
    assert runs[0].epochs[-1]["loss"] == pytest.approx(plain.epochs[-1]["loss"], rel=0.02)


def test_memory_cache_keeps_what_fits_and_drops_the_least_recently_used():
    import numpy as np

    from ecsv_recon.ttt.data import MemoryCache

    made = []

    def make(k, n=100):
        made.append(k)
        return (np.zeros(n, np.uint8), np.ones(n, np.uint8))  # 2n bytes

    mem = MemoryCache(500)
    for k in ("a", "b", "a"):
        mem.get(k, lambda k=k: make(k))
    assert made == ["a", "b"] and mem.bytes == 400 and (mem.hits, mem.misses) == (1, 2)
    mem.get("c", lambda: make("c"))  # 600 bytes: "b" is the least recently used
    assert mem.bytes == 400
    mem.get("a", lambda: make("a"))
    mem.get("b", lambda: make("b"))
    assert made == ["a", "b", "c", "b"]
    mem.get("big", lambda: make("big", 300))  # larger than the budget: returned, not kept
    assert mem.bytes <= 500 and "big" not in [k for k in mem._items]
    nothing = MemoryCache(0)
    nothing.get("a", lambda: make("z"))
    nothing.get("a", lambda: make("z"))
    assert made.count("z") == 2 and nothing.bytes == 0
    # torch tensors count too, inside dicts, tuples and objects (the step's edge masks)
    from ecsv_recon.ttt import losses as L

    d0 = 5 + torch.rand(2, 1, 16, 24, generator=torch.Generator().manual_seed(0))
    masks = L.edge_masks(d0, L.edge_thresholds(d0, scales=(1, 2)))
    expect = sum(m.nelement() for part in (masks.ms, masks.cx, masks.cy) for m in part.values()) + sum(
        t.element_size() * t.nelement() for t in (*masks.ms_pixels, *masks.c_pixels))
    tensors = MemoryCache(1 << 20)
    assert tensors.get("edges", lambda: masks) is masks and tensors.bytes == expect > 0
    assert tensors.get("edges", lambda: None) is masks


def test_step_inputs_in_memory_give_the_same_run(short_street, tmp_path):
    seq = _seq(short_street)
    cfgs = {"off": _cfg(memory_cache_mb=0, epochs=3), "tight": _cfg(memory_cache_mb=1, epochs=3),
            "default": _cfg(epochs=3)}
    runs = {k: run_ttt(seq, seq.gt_poses, _net(), c, tmp_path / k) for k, c in cfgs.items()}
    for name in ("tight", "default"):
        for k in runs["off"].state_dict:
            assert torch.equal(runs["off"].state_dict[k], runs[name].state_dict[k]), (name, k)


def test_the_split_loss_gives_the_loss_and_gradient_of_one_pass():
    """split_step_loss (temporal terms here, frame terms on the twin) against step_loss and one
    backward pass: the same loss and parts, the gradient at each network run to rounding."""
    from concurrent.futures import ThreadPoolExecutor

    from ecsv_recon.ttt import losses as L
    from ecsv_recon.ttt.step import RigTensors, StepData, split_step_loss, step_loss

    g = torch.Generator().manual_seed(5)
    H, W = 32, 48
    K = torch.tensor([[[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]]])
    T_rl = torch.eye(4)[None]
    T_rl[0, 0, 3] = -0.5
    rig = RigTensors(K, K.clone(), T_rl, 40.0, 40.0, 0.5)
    d0 = 4 + 4 * torch.rand(2, 1, H, W, generator=g)
    Q = torch.eye(4).repeat(2, 1, 1)
    Q[0, :3, 3], Q[1, :3, 3] = torch.tensor([0.05, 0.0, -0.2]), torch.tensor([-0.05, 0.0, 0.2])
    thr = L.edge_thresholds(d0)
    data = StepData(torch.rand(2, 3, H, W, generator=g), torch.rand(2, 3, H, W, generator=g),
                    lr_flow=-5 * torch.rand(2, H, W, 2, generator=g), lr_mask=torch.rand(2, H, W, generator=g) > 0.2,
                    t_flow=2 * torch.randn(2, H, W, 2, generator=g), t_mask=torch.rand(2, H, W, generator=g) > 0.2,
                    t_Q=Q, d0=d0, edges=L.edge_masks(d0, thr))
    target = 4 + 4 * torch.rand(2, 1, H, W, generator=g)
    cfg = TTTConfig(size=(W, H))
    halves = [(8 + torch.rand(1, 1, H, W, generator=g)).requires_grad_() for _ in range(2)]
    args = (None, cfg, rig, data, [3, 4], [(3, 4)], [3, 4], lambda: target)
    loss, parts = step_loss(*args, torch.cat(halves))
    outer = torch.autograd.grad(loss, halves)
    with ThreadPoolExecutor(1) as twin:
        s_loss, s_parts, s_outer = split_step_loss(*args, halves, twin)
    assert set(parts) == set(s_parts) == set(cfg.losses)
    assert s_loss.item() == pytest.approx(loss.item(), rel=1e-6)
    for k in parts:
        assert s_parts[k].item() == pytest.approx(parts[k].item(), rel=1e-6)
    for a, b in zip(outer, s_outer):
        assert float(a.abs().sum()) > 0 and torch.allclose(a, b, rtol=1e-5, atol=1e-9)


def test_torch_threads_sets_and_restores_the_count():
    from ecsv_recon.ttt.infer import torch_threads

    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    with torch_threads(0):
        assert torch.get_num_threads() == before
    assert torch.get_num_threads() == before
