"""Issue 14's speed levers of test-time training: a frozen, cached part of the compact net
(``freeze``), bfloat16 autocast (``autocast``) and a fixed step budget (``step_budget``)."""

from __future__ import annotations

import json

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


def test_new_settings_validated_and_off_by_default_keep_the_key():
    for bad in (dict(freeze="all"), dict(autocast="fp16"), dict(step_budget=-1.0)):
        with pytest.raises(ConfigError):
            TTTConfig(**bad).validate()
    c = TTTConfig(freeze="none", autocast="none", step_budget=0.0, channels_last=False)
    # the key of a run with the levers off is the key of the same settings before they existed
    import hashlib
    from dataclasses import fields

    d = {f.name: getattr(c, f.name) for f in fields(TTTConfig)
         if f.name not in ("device", "threads", "freeze", "autocast", "step_budget", "channels_last", "window",
                           "window_overlap", "w_s", "s_edge_gain", "keyframe_stride")}
    old = hashlib.sha1(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]
    assert c.key() == old
    assert TTTConfig(freeze="features", autocast="none").key() != old
    assert TTTConfig(channels_last=True, autocast="none").key() != old
    assert TTTConfig(window=16, autocast="none").key() != old
    assert TTTConfig(losses=(*TTTConfig.losses, "s"), autocast="none").key() != old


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
