"""Backbone pretraining: deterministic for a seed, an interrupted run resumes to the same
weights, synthetic pairs are reproducible and carry correct GT disparity."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ecsv_recon.depth import load_backbone
from ecsv_recon.depth.synthdata import SynthStereoSource
from ecsv_recon.depth.train import TrainConfig, augment, train_backbone
from ecsv_recon.progress import NullProgress


def _cfg(**kw) -> TrainConfig:
    base = dict(steps=4, seed=3, batch=1, crop=(96, 64), pairs=2, initial_pairs=2, val_pairs=1,
                val_every=2, ckpt_every=1, num_threads=None)
    base.update(kw)
    return TrainConfig(**base)


class _StopAfter(NullProgress):
    """Simulates Ctrl-C after ``n`` steps."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n, self.done = n, 0

    def advance(self, n: int = 1, **metrics: float) -> None:
        self.done += n
        if self.done >= self.n and metrics:
            raise KeyboardInterrupt


def _weights(path):
    return {k: v.float() for k, v in load_backbone("compact", weights=path).state_dict().items()}


def test_synthetic_pairs_reproducible_with_gt(tmp_path):
    a = SynthStereoSource(5, "train", tmp_path)[0]
    b = SynthStereoSource(5, "train")[0]
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert np.allclose(a.disparity, b.disparity, atol=0.05)  # cache stores float16
    valid = b.disparity > 0
    assert valid.mean() > 0.5
    # GT disparity is f * B / depth: the left pixel matches the right image at x - d
    h, w = b.disparity.shape
    ys, xs = np.nonzero(valid)
    xr = np.round(xs - b.disparity[ys, xs]).astype(int)
    ok = xr >= 0
    diff = np.abs(b.left[ys[ok], xs[ok]].astype(int) - b.right[ys[ok], xr[ok]].astype(int)).mean()
    shifted = np.abs(b.left[ys[ok], xs[ok]].astype(int) - b.right[ys[ok], np.clip(xr[ok] + 7, 0, w - 1)].astype(int)).mean()
    assert diff < 0.5 * shifted
    assert not np.array_equal(SynthStereoSource(5, "val")[0].left, b.left)


def test_augment_scales_disparity_with_width():
    s = SynthStereoSource(5, "train").render(1)
    rng = np.random.default_rng(0)
    l, r, d = augment(s, (256, 96), rng)
    assert l.shape == r.shape == (3, 96, 256) and d.shape == (1, 96, 256)
    assert 0 <= l.min() and l.max() <= 1
    assert d.max() <= s.disparity.max() * 1.2 + 1e-3


def test_training_resumes_to_identical_weights(tmp_path):
    data = tmp_path / "data"
    full = train_backbone(tmp_path / "a" / "w.pt", _cfg(), data)
    assert full["steps_done"] == 4 and len(full["history"]) == 2
    rec = json.loads((tmp_path / "a" / "w.json").read_text())
    assert rec["seed"] == 3 and rec["best_step"] in (2, 4)

    out_b = tmp_path / "b" / "w.pt"
    with pytest.raises(KeyboardInterrupt):
        train_backbone(out_b, _cfg(), data, progress=_StopAfter(3))
    assert (tmp_path / "b" / "w.pt.ckpt").is_file()
    train_backbone(out_b, _cfg(), data)
    wa, wb = _weights(tmp_path / "a" / "w.pt"), _weights(out_b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    ck_a = torch.load(tmp_path / "a" / "w.pt.ckpt", weights_only=False)
    ck_b = torch.load(tmp_path / "b" / "w.pt.ckpt", weights_only=False)
    assert all(torch.equal(ck_a["model"][k], ck_b["model"][k]) for k in ck_a["model"])


def test_convex_upsampling_trains_into_a_loadable_weights_file(tmp_path):
    from ecsv_recon.depth import load_backbone
    from ecsv_recon.errors import UserError

    out = tmp_path / "c.pt"
    train_backbone(out, _cfg(upsample="convex"), tmp_path / "data")
    net = load_backbone("compact", weights=out)
    assert net.config.upsample == "convex"
    assert net.up_mask[-1].weight.abs().sum() > 0  # the head was trained, not left at bilinear
    with pytest.raises(UserError, match="upsample"):
        train_backbone(tmp_path / "d.pt", _cfg(upsample="convex", arch="compact-sgbm"), tmp_path / "data")
