"""DIS flow, forward-backward masks, pair sampling and the flow cache."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from ecsv_recon.io.readers import open_sequence
from ecsv_recon.ttt.flow import (
    FlowCache, PairFlow, consecutive_pairs, dis_flow_at, fb_consistency, flow_size, hierarchical_pairs, make_pairs,
    parse_size, precompute_flows,
)
from ecsv_recon.errors import ConfigError


def test_pairs():
    assert consecutive_pairs(4) == [(0, 1), (1, 2), (2, 3)]
    assert consecutive_pairs(1) == []
    assert hierarchical_pairs(5) == [(0, 1), (0, 2), (0, 4), (1, 2), (2, 3), (2, 4), (3, 4)]
    hp = hierarchical_pairs(51)
    assert len(hp) == len(set(hp)) and all(i < j for i, j in hp)
    assert (0, 32) in hp and (48, 50) in hp and len(hp) == 50 + 25 + 12 + 6 + 3 + 1
    with pytest.raises(ConfigError):
        make_pairs(5, "random")
    assert parse_size("384x112") == (384, 112)
    with pytest.raises(ConfigError):
        parse_size("384")


def test_fb_consistency_hand():
    h, w = 8, 10
    fab = np.zeros((h, w, 2), np.float32)
    fab[..., 0] = 2.0
    fba = np.zeros((h, w, 2), np.float32)
    fba[..., 0] = -2.0
    fba[:, 5] = [0.0, 0.0]  # break the backward flow at column 5 of b -> column 3 of a fails
    mask, err = fb_consistency(fab, fba)
    assert not mask[:, 8:].any()  # lands outside b
    assert not mask[:, 3].any() and err[0, 3] == pytest.approx(2.0)
    assert mask[:, [0, 1, 2, 6, 7]].all()


def test_dis_flow_on_synthetic_matches_gt(short_street):
    from ecsv_recon.geometry import backproject, project, transform_points

    seq = open_sequence(short_street)
    f = seq.frame(3)
    pf = PairFlow.compute(f.left, f.right)
    d = seq.gt_depth(3)
    uv, _ = project(transform_points(seq.rig.T_rl, backproject(d, seq.rig.K_left)), seq.rig.K_right)
    u = np.arange(d.shape[1])[None]
    gt_du = uv[..., 0] - u
    m = pf.mask_ab & (d > 0) & np.isfinite(gt_du)
    assert m.mean() > 0.4
    err = np.abs(pf.flow_ab[..., 0] - gt_du)[m]
    assert np.median(err) < 1.0
    assert pf.mask_ab.shape == d.shape and pf.flow_ab.dtype == np.float32
    assert np.array_equal(pf.reversed().flow_ab, pf.flow_ba)


def test_cache_reuses_and_keys(tmp_path, tiny_seq):
    seq = open_sequence(tiny_seq)
    a, b = seq.frame(0).left, seq.frame(1).left
    c = FlowCache(tmp_path, (160, 120), "medium", 1.0, "seqA")
    p1 = c.get(c.key_t(0, 1), a, b)
    assert c.misses == 1 and (c.root / "t_000000_000001.npz").is_file()
    c2 = FlowCache(tmp_path, (160, 120), "medium", 1.0, "seqA")
    p2 = c2.get(c2.key_t(0, 1), a, b)
    assert c2.hits == 1 and np.array_equal(p1.flow_ab, p2.flow_ab) and np.array_equal(p1.mask_ba, p2.mask_ba)
    assert "dis-medium-fb1-x2_160x120" in str(c.root)
    c3 = FlowCache(tmp_path, (160, 120), "medium", 1.0, "seqB")  # another sequence: cache dropped
    assert not any(c3.root.glob("*.npz"))
    assert not list(c3.root.glob(".*tmp*"))


def test_sequence_cache_forgets_frames_rewritten_under_the_same_names(tmp_path, tiny_seq):
    """Another clip of the same length ingested into the same run folder writes frames under
    the same names: its flow must not be the old clip's."""
    import os

    from ecsv_recon.ttt.flow import sequence_flow_cache

    clip = tmp_path / "clip"
    shutil.copytree(tiny_seq, clip)
    seq = open_sequence(clip)
    c = sequence_flow_cache(tmp_path / "work", seq, (160, 120))
    c.get(c.key_t(0, 1), seq.frame(0).left, seq.frame(1).left)
    assert sequence_flow_cache(tmp_path / "work", open_sequence(clip), (160, 120)).has(c.key_t(0, 1))  # reused
    frame = seq.source.left_paths[1]
    st = frame.stat()
    os.utime(frame, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # the frame rewritten
    assert not sequence_flow_cache(tmp_path / "work", open_sequence(clip), (160, 120)).has(c.key_t(0, 1))


def test_flow_at_higher_resolution_is_in_working_pixels_and_more_accurate(tmp_path):
    """Flow computed at 2x the working size and averaged down: vectors in working-size
    pixels, and closer to the GT left-right displacement than flow at the working size."""
    from ecsv_recon.synth import get_preset, render_sequence
    from ecsv_recon.ttt.flow import resize_image

    assert flow_size((1241, 376), (384, 112), 2.0) == (768, 224)
    assert flow_size((500, 150), (384, 112), 2.0) == (500, 150)  # capped at the input
    assert flow_size((300, 100), (384, 112), 2.0) == (384, 112)  # never below the working size
    seq = open_sequence(render_sequence(tmp_path / "s", get_preset("street", frames=2, width=512, height=160), seed=4))
    size = (256, 80)
    rig = seq.rig.scaled(*size)
    f = seq.frame(1)
    gt_d = resize_image(seq.gt_depth(1), size)  # area average of depth: close enough away from edges
    gt_du = np.where(gt_d > 0, -rig.focal * rig.baseline / np.maximum(gt_d, 1e-6), np.nan)
    errs = {}
    for scale in (1.0, 2.0):
        pf = PairFlow.compute(f.left, f.right, size=size, scale=scale)
        assert pf.flow_ab.shape == (80, 256, 2)
        m = pf.mask_ab & np.isfinite(gt_du)
        errs[scale] = float(np.median(np.abs(pf.flow_ab[..., 0] - gt_du)[m]))
    assert errs[2.0] < 0.7 * errs[1.0], errs
    # a pure 4-pixel shift at 512 wide is a 2-pixel shift at 256 wide
    img = f.left[:, :-4]
    fl = dis_flow_at(img[:, 4:], img[:, :-4], (254, 80), 2.0)
    assert np.median(fl[10:-10, 20:-20, 0]) == pytest.approx(2.0, abs=0.05)


def test_precompute_flows_fills_and_reuses(tmp_path, tiny_seq):
    seq = open_sequence(tiny_seq)
    c = FlowCache(tmp_path, (80, 60), "medium", 1.0, "s")
    seen = []
    precompute_flows(c, lambda i: (seq.frame(i).left, seq.frame(i).right), len(seq), True, [(0, 1), (1, 2)], seen.append)
    assert c.misses == 6 and [p.name for p in seen][-2:] == ["t_000000_000001.npz", "t_000001_000002.npz"]
    precompute_flows(c, lambda i: (seq.frame(i).left, seq.frame(i).right), len(seq), True, [(0, 1)])
    assert c.misses == 6 and c.hits == 5 and c.load("lr_000002").flow_ab.shape == (60, 80, 2)


def test_stereo_check_rejects_and_completes_left_right_flow(tmp_path):
    """On a row-aligned synthetic pair, checking DIS against SGBM keeps most pixels and
    removes the large flow errors that pass the forward-backward check; taking SGBM's
    matches where it has one covers more pixels with fewer errors. A rotated rig skips it."""
    from ecsv_recon.synth import get_preset, render_sequence
    from ecsv_recon.ttt.flow import resize_image, sequence_flow_cache, stereo_flow

    seq = open_sequence(render_sequence(tmp_path / "s", get_preset("street", frames=3, width=512, height=160), seed=2))
    size = (256, 80)
    rig = seq.rig.scaled(*size)
    f = seq.frame(2)
    pf = PairFlow.compute(f.left, f.right, size=size, scale=2.0)
    checked = stereo_flow(f.left, f.right, pf, size, use_sgbm_matches=False)
    fused = stereo_flow(f.left, f.right, pf, size)
    gt_d = resize_image(seq.gt_depth(2), size)
    gt_u = -rig.focal * rig.baseline / np.maximum(gt_d, 1e-6)
    fb = pf.mask_ab & (gt_d > 0)
    err = np.abs(pf.flow_ab[..., 0] - gt_u)
    both = checked.mask_ab & (gt_d > 0)
    assert both.sum() > 0.85 * fb.sum()
    assert (err[both] > 2).mean() < 0.65 * (err[fb] > 2).mean()  # 0.024 vs 0.044 at seed 2
    np.testing.assert_array_equal(checked.flow_ab, pf.flow_ab)
    m = fused.mask_ab & (gt_d > 0)
    err_fused = np.abs(fused.flow_ab[..., 0] - gt_u)
    assert m.sum() > fb.sum() and (err_fused[m] > 2).mean() < (err[fb] > 2).mean()
    assert np.all(fused.flow_ab[..., 0][fused.mask_ab] <= 0) and fused.mask_ba.mean() > 0.7
    assert sequence_flow_cache(tmp_path, seq, size).stereo_tol == 1.0
    import dataclasses

    from ecsv_recon.geometry import make_pose

    seq.rig = dataclasses.replace(seq.rig, T_rl=make_pose(np.diag([1.0, -1.0, -1.0]) @ np.diag([1.0, -1.0, -1.0]), [-0.3, 0.01, 0]))
    assert not seq.rig.row_aligned and sequence_flow_cache(tmp_path, seq, size).stereo_tol == 0.0


def test_flows_on_threads_equal_one_at_a_time_in_order(tmp_path, tiny_seq, monkeypatch):
    """precompute_flows computes on FLOW_WORKERS threads: the same files, bit for bit, and the
    entries reported in job order, as with one thread (a cached entry among them too)."""
    import ecsv_recon.ttt.flow as flow_mod

    seq = open_sequence(tiny_seq)
    read = lambda i: (seq.frame(i).left, seq.frame(i).right)  # noqa: E731
    pairs = [(0, 1), (1, 2), (2, 3), (0, 2)]
    results = {}
    for workers in (1, 2):
        monkeypatch.setattr(flow_mod, "FLOW_WORKERS", workers)
        c = FlowCache(tmp_path / str(workers), (80, 60), "medium", 1.0, "s")
        c.put(c.key_t(1, 2), read(1)[0], read(2)[0])  # one entry already there
        seen = []
        precompute_flows(c, read, len(seq), True, pairs, seen.append)
        results[workers] = ([p.name for p in seen], {p.name: np.load(p) for p in seen})
        assert c.misses == 1 + len(seq) + len(pairs) - 1 and c.hits == 1
    assert results[1][0] == results[2][0] == [f"lr_{i:06d}.npz" for i in range(len(seq))] + [
        f"t_{i:06d}_{j:06d}.npz" for i, j in pairs]
    for name, a in results[1][1].items():
        b = results[2][1][name]
        assert all(np.array_equal(a[k], b[k]) for k in a.files), name
