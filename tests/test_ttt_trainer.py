"""run_ttt with a tiny differentiable stand-in network: determinism, resume, NaN steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ecsv_recon.io.readers import open_sequence
from ecsv_recon.errors import ConfigError
from ecsv_recon.ttt import TTTConfig, infer_depth, run_ttt
from ecsv_recon.ttt.plan import step_lr, ttt_flow_cache


class StandIn(torch.nn.Module):
    """Disparity = base * exp(small conv of the pair): positive, differentiable."""

    def __init__(self, base: float = 8.0, nan_after: int | None = None) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(6, 1, 3, padding=1)
        torch.nn.init.normal_(self.conv.weight, std=0.05)
        torch.nn.init.zeros_(self.conv.bias)
        self.base = base
        self.calls = 0
        self.nan_after = nan_after

    def forward(self, left, right):
        self.calls += 1
        out = self.base * torch.exp(self.conv(torch.cat([left, right], 1)))
        if self.nan_after is not None and self.calls > self.nan_after:
            out = out * float("nan")
        return out


SIZE = (104, 32)


def cfg(**kw):
    base = dict(epochs=2, size=SIZE, lr=1e-2, pairs_per_step=3, seed=3)
    base.update(kw)
    return TTTConfig(**base)


def test_ttt_runs_deterministic_and_lowers_loss(short_street, tmp_path):
    seq = open_sequence(short_street)
    m1, m2 = StandIn(), StandIn()
    r1 = run_ttt(seq, seq.gt_poses, m1, cfg(epochs=3), tmp_path / "a")
    r2 = run_ttt(seq, seq.gt_poses, m2, cfg(epochs=3), tmp_path / "b")
    assert [e["loss"] for e in r1.epochs] == [e["loss"] for e in r2.epochs]
    for k in r1.state_dict:
        assert torch.equal(r1.state_dict[k], r2.state_dict[k])
    assert r1.epochs[-1]["loss"] < r1.epochs[0]["loss"]
    assert all(e[k] is not None for e in r1.epochs for k in ("lr", "t", "ms", "c", "a"))
    assert r1.skipped_steps == 0 and r1.d0.shape == (12, SIZE[1], SIZE[0])
    assert r1.temporal_pairs == [(i - 1, i) for i in range(1, 12)]
    assert (tmp_path / "a" / "ttt" / "checkpoint.pt").is_file()
    assert any((tmp_path / "a" / "flow").rglob("lr_000000.npz"))
    assert r1.timings["flow_cache_hits"] == 0
    # a second run in the same folder reads every flow from the cache
    r3 = run_ttt(seq, seq.gt_poses, StandIn(), cfg(epochs=0), tmp_path / "a")
    assert r3.timings["flow_cache_hits"] == 12 + 11  # 12 left-right pairs, 11 temporal pairs
    depth, disp = next(infer_depth(m1, seq, SIZE))
    assert depth.shape == (SIZE[1], SIZE[0]) and depth.dtype == np.float32
    rig = seq.rig.scaled(*SIZE)
    assert np.allclose(depth, rig.focal * rig.baseline / disp, rtol=1e-5)


def test_right_view_with_or_without_gradient_gives_the_same_loss(short_street, tmp_path):
    """The right-view target runs on the worker thread without gradient (default) or inline
    with it: the same values, so the first step's loss is identical."""
    seq = open_sequence(short_street)
    one_step = dict(epochs=1, pairs_per_step=11)  # 11 pairs of 12 frames: a single step
    side = run_ttt(seq, seq.gt_poses, StandIn(), cfg(**one_step), tmp_path / "side")
    inline = run_ttt(seq, seq.gt_poses, StandIn(), cfg(right_view_grad=True, **one_step), tmp_path / "inline")
    assert side.epochs[0]["steps"] == 1
    assert side.epochs[0]["lr"] == inline.epochs[0]["lr"] and side.epochs[0]["loss"] == inline.epochs[0]["loss"]


def test_anchor_holds_d0_where_no_left_right_match_supervises(short_street, tmp_path):
    """L^A: after TTT with L^LR, the depth at pixels without a left-right match stays
    closer to D^0 with the anchor than without it."""
    seq = open_sequence(short_street)

    def drift(losses, w_a):
        c = cfg(losses=losses, w_a=w_a, epochs=3)
        model = StandIn()
        res = run_ttt(seq, seq.gt_poses, model, c, tmp_path / "+".join(losses))
        cache = ttt_flow_cache(tmp_path / "+".join(losses), seq, c)
        gaps = []
        for i, (depth, _) in enumerate(infer_depth(model, seq, SIZE)):
            free = ~cache.load(cache.key_lr(i)).mask_ab
            gaps.append(np.abs(1.0 / depth - 1.0 / res.d0[i])[free])
        return float(np.concatenate(gaps).mean())

    assert drift(("lr", "a"), 100.0) < 0.2 * drift(("lr",), 0.0)  # a strong anchor: they hardly move


class ThreadsSeen:
    """A progress sink that records torch's thread count at each step."""

    def __init__(self) -> None:
        self.seen: set[int] = set()

    def start(self, stage, total=None):
        pass

    def advance(self, n=1, **metrics):
        self.seen.add(torch.get_num_threads())

    def end(self):
        pass

    def warn(self, message):
        pass


def test_ttt_sets_its_thread_count_and_restores_it(short_street, tmp_path):
    seq = open_sequence(short_street)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        sink = ThreadsSeen()
        run_ttt(seq, seq.gt_poses, StandIn(), cfg(epochs=1, threads=2), tmp_path, progress=sink)
        assert sink.seen == {2} and torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


class InterruptAt:
    """A progress sink that raises KeyboardInterrupt at the first step of ``epoch``."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def start(self, stage, total=None):
        pass

    def advance(self, n=1, **metrics):
        if metrics.get("epoch") == self.epoch:
            raise KeyboardInterrupt

    def end(self):
        pass

    def warn(self, message):
        pass


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_resume_equals_uninterrupted(short_street, tmp_path, schedule):
    seq = open_sequence(short_street)
    full = run_ttt(seq, seq.gt_poses, StandIn(), cfg(epochs=3, lr_schedule=schedule), tmp_path / "full")
    with pytest.raises(KeyboardInterrupt):
        run_ttt(seq, seq.gt_poses, StandIn(), cfg(epochs=3, lr_schedule=schedule), tmp_path / "part",
                progress=InterruptAt(3))
    ck = torch.load(tmp_path / "part" / "ttt" / "checkpoint.pt", weights_only=False)
    assert ck["epoch"] == 1  # 0-based: epochs 1 and 2 are done
    resumed = run_ttt(seq, seq.gt_poses, StandIn(), cfg(epochs=3, lr_schedule=schedule), tmp_path / "part")
    # the rate of the last step before the interruption is the schedule's at that step
    done, total = sum(e["steps"] for e in ck["history"]), sum(e["steps"] for e in full.epochs)
    assert ck["optim"]["param_groups"][0]["lr"] == pytest.approx(step_lr(cfg(lr_schedule=schedule), done - 1, total))
    assert resumed.resumed_from == 2 and len(resumed.epochs) == 3
    assert resumed.epochs[-1]["loss"] == pytest.approx(full.epochs[-1]["loss"], rel=1e-5)
    for k in full.state_dict:
        assert torch.allclose(resumed.state_dict[k], full.state_dict[k], atol=1e-6)
    # other settings do not resume from this checkpoint
    other = run_ttt(seq, seq.gt_poses, StandIn(), cfg(epochs=3, lam=0.2), tmp_path / "part")
    assert other.resumed_from is None


def test_step_lr_schedules():
    const, cos = cfg(lr=1e-3, lr_warmup=0), cfg(lr=1e-3, lr_schedule="cosine", lr_warmup=0)
    assert [step_lr(const, s, 10) for s in (0, 5, 9)] == [1e-3] * 3
    assert step_lr(cos, 0, 10) == pytest.approx(1e-3)
    assert step_lr(cos, 5, 10) == pytest.approx(0.5e-3)
    assert 0 < step_lr(cos, 9, 10) < 0.03e-3
    assert all(step_lr(cos, s, 10) > step_lr(cos, s + 1, 10) for s in range(9))
    with pytest.raises(ConfigError):
        cfg(lr_schedule="step").validate()
    warm = cfg(lr=1e-3, lr_warmup=4)
    assert [step_lr(warm, s, 10) for s in (0, 1, 3, 4, 9)] == pytest.approx([0.25e-3, 0.5e-3, 1e-3, 1e-3, 1e-3])
    warm_cos = cfg(lr=1e-3, lr_warmup=4, lr_schedule="cosine")
    assert step_lr(warm_cos, 0, 10) == pytest.approx(0.25e-3)
    assert step_lr(warm_cos, 5, 10) == pytest.approx(step_lr(cos, 5, 10))
    with pytest.raises(ConfigError):
        cfg(lr_warmup=-1).validate()


def test_nan_steps_are_skipped_and_never_written(short_street, tmp_path):
    seq = open_sequence(short_street)
    m = StandIn(nan_after=5)  # D^0 uses 3 calls (12 frames, batches of 4); then 2 good calls
    before = {k: v.clone() for k, v in m.state_dict().items()}
    r = run_ttt(seq, seq.gt_poses, m, cfg(epochs=1, losses=("t",)), tmp_path)
    assert r.skipped_steps >= 1
    for v in m.state_dict().values():
        assert torch.isfinite(v).all()
    changed = any(not torch.equal(before[k], v) for k, v in m.state_dict().items())
    assert changed  # the steps before the NaN did update the weights


def test_invalid_poses_excluded_and_config_checked(short_street, tmp_path):
    seq = open_sequence(short_street)
    T = seq.gt_poses.copy()
    T[5] = np.nan
    r = run_ttt(seq, T, StandIn(), cfg(epochs=1, losses=("t", "lr")), tmp_path)
    assert (4, 5) not in r.temporal_pairs and (5, 6) not in r.temporal_pairs and len(r.temporal_pairs) == 9
    assert r.notes == ["2 temporal pair(s) dropped: a frame has no pose"]
    from ecsv_recon.errors import ConfigError, InputError

    with pytest.raises(ConfigError):
        run_ttt(seq, T, StandIn(), cfg(losses=("lr", "xx")), tmp_path)
    with pytest.raises(InputError):
        run_ttt(seq, None, StandIn(), cfg(losses=("t",)), tmp_path)
    r2 = run_ttt(seq, None, StandIn(), cfg(epochs=1, losses=("lr", "c"), pairs="hierarchical"), tmp_path / "x")
    assert r2.epochs[0]["t"] is None and r2.epochs[0]["lr"] is not None


class Oracle(torch.nn.Module):
    """Returns ``scale`` x the GT disparity of whichever frame it is shown (left view, or
    the right view when given the flipped, swapped pair): TTT must pull ``scale`` to 1."""

    def __init__(self, seq, scale: float) -> None:
        super().__init__()
        from ecsv_recon.ttt.data import FrameReader, images_to_tensor as _to_tensor

        self.scale = torch.nn.Parameter(torch.tensor(float(scale)))
        frames = FrameReader(seq, None)
        lefts = np.stack([frames.pair(i)[0] for i in range(len(seq))])
        rights = np.stack([frames.pair(i)[1] for i in range(len(seq))])
        self.lefts = _to_tensor(lefts, "cpu")
        self.rights_flipped = torch.flip(_to_tensor(rights, "cpu"), dims=[-1])
        fB = seq.rig.focal * seq.rig.baseline
        root = seq.root
        dl = np.stack([seq.gt_depth(i) for i in range(len(seq))])
        dr = np.stack([np.load(root / "depth_right" / f"{i:06d}.npy") for i in range(len(seq))])
        to_disp = lambda d, f: torch.from_numpy(np.where(d > 0, f * seq.rig.baseline / np.maximum(d, 1e-6), 0.1).astype(np.float32))[:, None]
        self.disp_l = to_disp(dl, seq.rig.focal)
        self.disp_r_flipped = torch.flip(to_disp(dr, float(seq.rig.K_right[0, 0])), dims=[-1])
        assert fB > 0

    def forward(self, left, right):
        out = []
        for img in left:
            k = int(torch.argmin(((self.lefts - img) ** 2).mean(dim=(1, 2, 3))))
            if float(((self.lefts[k] - img) ** 2).mean()) < 1e-10:
                out.append(self.disp_l[k])
                continue
            k = int(torch.argmin(((self.rights_flipped - img) ** 2).mean(dim=(1, 2, 3))))
            assert float(((self.rights_flipped[k] - img) ** 2).mean()) < 1e-10
            out.append(self.disp_r_flipped[k])
        return self.scale * torch.stack(out)


def _oracle_seq(short_street, n=6):
    seq = open_sequence(short_street)
    seq.source.left_paths, seq.source.right_paths = seq.source.left_paths[:n], seq.source.right_paths[:n]
    seq.timestamps, seq.gt_poses, seq.gt_depth_paths = seq.timestamps[:n], seq.gt_poses[:n], seq.gt_depth_paths[:n]
    return seq, (seq.rig.width, seq.rig.height)


def test_ttt_losses_lowest_at_true_depth(short_street, tmp_path):
    """Trainer wiring (flipped right view, Q_ij, masks): GT depth scores better than GT x 1.25."""
    seq, size = _oracle_seq(short_street, 4)
    cfg = TTTConfig(losses=("lr", "t"), epochs=1, size=size, lr=1e-12)
    exact = run_ttt(seq, seq.gt_poses, Oracle(seq, 1.0), cfg, tmp_path / "a")
    off = run_ttt(seq, seq.gt_poses, Oracle(seq, 1.25), cfg, tmp_path / "a")
    # at 208x64 DIS flow is off by ~0.5 px (median) on these textures: that is the floor
    assert exact.epochs[0]["lr"] < 2.0 and exact.epochs[0]["t"] < 2.0
    assert off.epochs[0]["lr"] > 1.5 * exact.epochs[0]["lr"] and off.epochs[0]["t"] > 1.2 * exact.epochs[0]["t"]


@pytest.mark.slow
def test_ttt_recovers_true_depth_scale(short_street, tmp_path):
    """With GT depth (x 1.25) as the 'network', L^LR and L^T pull the scale back towards 1."""
    seq, size = _oracle_seq(short_street)
    off = Oracle(seq, 1.25)
    run_ttt(seq, seq.gt_poses, off, TTTConfig(losses=("lr", "t"), epochs=12, size=size, lr=1e-2, pairs_per_step=1), tmp_path)
    # the DIS-flow loss is flat within ~0.95..1.0 at this size (GT flow: sharp minimum at 1)
    assert abs(float(off.scale.detach()) - 1.0) < 0.06, float(off.scale.detach())


def test_rigid_flow_agreement_keeps_true_motion_and_drops_movers(short_street):
    """The exact rigid flow of GT depth and GT poses passes; a patch moving on its own
    (flow off by 6 px) and a gross under-estimate of a large motion fail."""
    from ecsv_recon.ttt.losses import pixel_grid, reproject
    from ecsv_recon.ttt.step import rigid_flow_agreement

    seq = open_sequence(short_street)
    d = torch.from_numpy(seq.gt_depth(2))[None, None].float()
    K = torch.from_numpy(seq.rig.K_left).float()[None]
    Q = torch.from_numpy(np.linalg.inv(seq.gt_poses[3]) @ seq.gt_poses[2]).float()[None]
    p, _ = reproject(d, K, K, Q)
    flow = p - pixel_grid(*d.shape[2:])[None]
    ok = rigid_flow_agreement(d, flow, K, Q, 0.3)
    assert ok[0][d[0, 0] > 0].float().mean() > 0.99
    moved = flow.clone()
    moved[:, 10:30, 40:80, 0] += 6.0
    ok2 = rigid_flow_agreement(d, moved, K, Q, 0.3)[0]
    small = torch.linalg.norm(flow[0, 10:30, 40:80], dim=-1) < 10
    assert not ok2[10:30, 40:80][small].any()
    half = rigid_flow_agreement(d, flow * 0.5, K, Q, 0.3)[0]
    big = torch.linalg.norm(flow[0], dim=-1) > 8
    assert not half[big].any()


@pytest.mark.parametrize("every", [True, False])
@pytest.mark.parametrize("per_step", [1, 2, 4])
def test_epoch_plan_covers_every_pair_and_frame(every, per_step):
    from ecsv_recon.ttt.plan import plan_epoch as _plan_epoch

    n, pairs = 11, [(i - 1, i) for i in range(1, 11)]
    config = TTTConfig(pairs_per_step=per_step, frame_losses_every_step=every)
    plan = _plan_epoch(n, pairs, config, np.random.default_rng(0))
    assert sorted(p for _, group, _ in plan for p in group) == pairs  # each pair once per epoch
    assert all(len(group) <= per_step and set(own) <= set(frames) for frames, group, own in plan)
    scored = [f for _, _, own in plan for f in own]
    assert set(scored) == set(range(n))
    if every:  # every frame of every step is scored
        assert all(own == frames for frames, _, own in plan)
    else:  # each frame once per epoch
        assert sorted(scored) == list(range(n))


@pytest.mark.parametrize("scheme", ["consecutive", "hierarchical"])
def test_key_frames_train_every_kth_frame_and_pair_them(scheme):
    from ecsv_recon.ttt.plan import plan_epoch as _plan_epoch
    from ecsv_recon.ttt.plan import ttt_plan

    T = np.repeat(np.eye(4)[None], 11, 0)
    plan = ttt_plan(11, T, TTTConfig(keyframe_stride=3, pairs=scheme))
    assert plan.frames == plan.lr_frames == [0, 3, 6, 9]
    if scheme == "consecutive":
        assert plan.temporal_pairs == [(0, 3), (3, 6), (6, 9)]
    assert all(i in plan.frames and j in plan.frames for i, j in plan.temporal_pairs)
    steps = _plan_epoch(plan.frames, plan.temporal_pairs, TTTConfig(), np.random.default_rng(0))
    assert {f for frames, _, own in steps for f in frames + own} == {0, 3, 6, 9}
    assert ttt_plan(11, T, TTTConfig()).frames == list(range(11))  # stride 1: every frame, as before
    with pytest.raises(ConfigError, match="keyframe_stride"):
        TTTConfig(keyframe_stride=0).validate()


def test_key_frame_run_trains_only_key_frames(short_street, tmp_path):
    seq = open_sequence(short_street)
    res = run_ttt(seq, seq.gt_poses, StandIn(), cfg(keyframe_stride=2, epochs=1), tmp_path)
    assert res.temporal_pairs == [(i, i + 2) for i in range(0, 10, 2)]
    assert res.epochs[0]["steps"] == 2  # 5 pairs, 3 per step


def test_stereo_edge_depth_takes_the_matches_and_d0_elsewhere():
    from ecsv_recon.ttt.step import stereo_edge_depth

    d0 = np.full((4, 6), 7.0, np.float32)
    flow = np.zeros((4, 6, 2), np.float32)
    flow[..., 0] = -np.arange(1, 7, dtype=np.float32)  # disparity 1..6 px per column
    mask = np.ones((4, 6), bool)
    mask[0] = False
    flow[1, 0, 0] = 0.0  # no disparity: not a usable match
    d = stereo_edge_depth(d0, flow, mask, focal=100.0, baseline=0.3, min_disparity=0.05)
    assert np.allclose(d[2], 30.0 / np.arange(1, 7)) and np.all(d[0] == 7.0) and d[1, 0] == 7.0
    assert d.dtype == np.float32


def test_stereo_edge_source_reads_the_lr_flow_and_trains(short_street, tmp_path):
    from ecsv_recon.ttt.plan import ttt_plan

    seq = open_sequence(short_street)
    edges_only = cfg(losses=("ms", "c"), edge_source="stereo")
    assert ttt_plan(len(seq), None, edges_only).lr_frames == list(range(len(seq)))
    assert not ttt_plan(len(seq), None, cfg(losses=("ms", "c"), edge_source="d0")).lr_frames
    with pytest.raises(ConfigError, match="edge_source"):
        cfg(edge_source="image").validate()
    runs = {src: run_ttt(seq, seq.gt_poses, StandIn(), cfg(edge_source=src), tmp_path / src)
            for src in ("d0", "stereo", "d0+stereo")}
    assert all(r.skipped_steps == 0 for r in runs.values())
    # stereo: other edges, so other thresholds; d0+stereo: D^0's edges, another L^MS target
    assert runs["stereo"].edge_share != runs["d0"].edge_share == runs["d0+stereo"].edge_share
    for src in ("stereo", "d0+stereo"):
        assert not torch.equal(runs[src].state_dict["conv.weight"], runs["d0"].state_dict["conv.weight"])


def test_convex_upsampling_ttt_starts_from_d0_learns_the_head_and_resumes(short_street, tmp_path):
    """``ttt.upsample=convex``: D^0 and the run key come from the bilinear start weights, the
    head is trained (its last layer leaves zero), and an interrupted run resumes to the same
    weights (the head is added before the checkpoint is read)."""
    from ecsv_recon.depth import load_backbone

    seq = open_sequence(short_street)
    c = cfg(epochs=2, pairs_per_step=4, upsample="convex")
    plain = run_ttt(seq, seq.gt_poses, load_backbone("compact"), cfg(epochs=0), tmp_path / "plain")
    net = load_backbone("compact")
    full = run_ttt(seq, seq.gt_poses, net, c, tmp_path / "full")
    assert net.config.upsample == "convex" and np.allclose(full.d0, plain.d0, rtol=1e-4)
    assert float(full.state_dict["up_mask.1.weight"].abs().max()) > 0
    with pytest.raises(KeyboardInterrupt):
        run_ttt(seq, seq.gt_poses, load_backbone("compact"), c, tmp_path / "part", progress=InterruptAt(2))
    resumed = run_ttt(seq, seq.gt_poses, load_backbone("compact"), c, tmp_path / "part")
    assert resumed.resumed_from == 1
    for k in full.state_dict:
        assert torch.allclose(resumed.state_dict[k], full.state_dict[k], atol=1e-5), k
    run_ttt(seq, seq.gt_poses, StandIn(), cfg(epochs=1, upsample="convex"), tmp_path / "standin")  # no head: as is
