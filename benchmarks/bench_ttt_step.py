"""Where the time of one TTT step goes: the network pass against the losses.

Times, on random data at the working size (default 384x112, batch 2 = one temporal pair),
with one torch thread:

- the compact net's forward + backward pass (the baseline every row is divided by);
- its forward pass without gradient (the right-view target);
- L^LR / L^T (:func:`pair_loss`, its gradient written out) and the same terms in plain autograd
  operations (:func:`pair_terms_autograd`), L^MS and L^C, forward + backward;
- L^MS and L^C evaluated densely over whole maps (the formula as written, what the
  project did before it gathered the edge pixels), to show what the gathering saves.

With ``--kitti-steps N`` instead: real TTT steps (the first N steps of an epoch on the first
20 frames of the shared KITTI clip, flows computed into ``--work``), timed per part
(data, right-view target, forward + losses, backward, optimiser) for each ``--config``
(JSON ``TTTConfig`` fields, default: float32 against bf16), in turn, twice, in one process.

Run::

    .venv/bin/python benchmarks/bench_ttt_step.py [--size 384x112] [--batch 2] [--repeats 10]
    .venv/bin/python benchmarks/bench_ttt_step.py --kitti-steps 8 [--config '{"autocast": "none"}' ...]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import torch

from ecsv_recon.depth import SHIPPED_COMPACT, build_backbone, load_backbone
from ecsv_recon.ttt import losses as L
from ecsv_recon.ttt.flow import parse_size


def _dense_ms(d: torch.Tensor, d0: torch.Tensor, masks: L.EdgeMasks) -> torch.Tensor:
    total = d.new_zeros(d.shape[0])
    for h, m in masks.ms.items():
        gx, gy = L.si_gradient(d, h)
        with torch.no_grad():
            g0x, g0y = L.si_gradient(d0, h)
        total = total + (torch.sqrt((gx - g0x) ** 2 + (gy - g0y) ** 2 + 1e-12) * m).sum((1, 2, 3)) / d[0, 0].numel()
    return total


def _dense_contrastive(d: torch.Tensor, masks: L.EdgeMasks, thr: L.EdgeThresholds) -> torch.Tensor:
    total = d.new_zeros(d.shape[0])
    for h in thr.scales:
        rx, ry = L.ratio_gradient(d, h)
        ex, ey = (thr.c[h] - rx).clamp(min=0), (thr.c[h] - ry).clamp(min=0)
        total = total + ((ex**2) * masks.cx[h] + (ey**2) * masks.cy[h]).sum((1, 2, 3)) / d[0, 0].numel()
    return total


def _seconds(fn: Callable[[], None], repeats: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def real_steps(n_steps: int, configs: list[dict], work: Path, frames: int = 20) -> None:
    """Time ``n_steps`` real TTT steps per config (see the module docstring), each config twice."""
    import numpy as np

    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.progress import NullProgress
    from ecsv_recon.ttt.config import TTTConfig
    from ecsv_recon.ttt.edges import streaming_edge_thresholds
    from ecsv_recon.ttt.flow import precompute_flows
    from ecsv_recon.ttt.plan import plan_epoch
    from ecsv_recon.ttt.step import (FrozenStore, RigTensors, StepLoader, frozen_parameters, resolve_autocast,
                                     right_view_target, step_loss)
    from ecsv_recon.ttt.trainer import _TTTRun

    kitti = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_odom_06_f000-050"
    seq = open_sequence(kitti)
    seq.source.left_paths, seq.source.right_paths = seq.source.left_paths[:frames], seq.source.right_paths[:frames]
    seq.timestamps, seq.gt_poses = seq.timestamps[:frames], seq.gt_poses[:frames]
    print(f"KITTI, first {frames} frames, 384x112, the first {n_steps} steps of an epoch, 1 torch thread, ms per step")
    for rep in range(2):
        for kw in configs:
            cfg = TTTConfig(size=(384, 112), threads=1, **kw).validate()
            cfg = replace(cfg, autocast=resolve_autocast(cfg.autocast, torch.device("cpu")))
            model = load_backbone("compact", None, "cpu")
            run = _TTTRun(seq, seq.gt_poses, model, cfg, work, NullProgress(), None)
            precompute_flows(run.cache, run.flow_frames.pair, run.n, run.plan.needs_lr, run.plan.temporal_pairs)
            read_d0, _ = run._initial_depth(None, "bench")
            thr = streaming_edge_thresholds(read_d0, run.n, cfg.scales, cfg.edge_share, cfg.ms_alpha_floor,
                                            cfg.c_alpha_floor)
            rig = RigTensors.of(run.rig, run.device)
            for prm in frozen_parameters(model, cfg.freeze):
                prm.requires_grad_(False)
            store = (FrozenStore(model, cfg.freeze, run.frames, cfg.size, run.device,
                                 work / "ttt" / f"bench-{cfg.freeze}.npy", "bench") if cfg.freeze != "none" else None)
            loader = StepLoader(cfg, run.frames, run.flow_frames, run.cache, read_d0, thr, run.T_wc, rig, run.device,
                                store)
            plan = plan_epoch(run.n, run.plan.temporal_pairs, cfg, np.random.default_rng(0))[:n_steps]
            optim = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=cfg.lr)
            t = dict.fromkeys(("data", "right view", "forward+losses", "backward", "optimiser"), 0.0)
            for frames_, group, own in plan:
                t0 = time.perf_counter()
                data = loader.load(frames_, group, own)
                t1 = time.perf_counter()
                oi = [frames_.index(f) for f in own]
                target = right_view_target(model, data.left[oi], data.right[oi],
                                           data.frozen.select(oi) if data.frozen is not None else None, cfg.autocast)
                t2 = time.perf_counter()
                loss, _ = step_loss(model, cfg, rig, data, frames_, group, own, lambda: target)
                t3 = time.perf_counter()
                optim.zero_grad()
                loss.backward()
                t4 = time.perf_counter()
                optim.step()
                t5 = time.perf_counter()
                for k, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                    t[k] += dt
            k = len(plan)
            main = (t["forward+losses"] + t["backward"] + t["optimiser"]) / k * 1000
            print(f"  {json.dumps(kw):40s} " + "  ".join(f"{n} {v / k * 1000:5.0f}" for n, v in t.items())
                  + f"  | main thread {main:5.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="384x112")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--kitti-steps", type=int, default=0, help="time N real TTT steps on the KITTI clip instead")
    ap.add_argument("--config", action="append", default=[], help="JSON TTTConfig fields of a --kitti-steps run")
    ap.add_argument("--work", type=Path, default=Path("runs/bench_ttt_step"), help="flow cache of --kitti-steps")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.kitti_steps:
        configs = [json.loads(c) for c in args.config] or [{"autocast": "none"}, {"autocast": "bf16"}]
        real_steps(args.kitti_steps, configs, args.work)
        return
    w, h = parse_size(args.size)
    b = args.batch
    g = torch.Generator().manual_seed(0)
    model = load_backbone("compact", None, "cpu") if SHIPPED_COMPACT.is_file() else build_backbone("compact").eval()
    left, right = torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)
    d0 = 5.0 + 40.0 * torch.rand(b, 1, h, w, generator=g)
    d0[..., h // 2:, :] *= 2.0
    d = (d0 * (1.0 + 0.05 * torch.randn(d0.shape, generator=g))).requires_grad_()
    d_t = d0 * 1.02
    flow = torch.randn(b, h, w, 2, generator=g)
    mask = torch.rand(b, h, w, generator=g) > 0.15
    K = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 0.9 * w, h / 2], [0.0, 0.0, 1.0]])[None].expand(b, 3, 3)
    T_ts = torch.eye(4)[None].repeat(b, 1, 1)
    T_ts[:, 0, 3] = -0.5
    thr = L.edge_thresholds(d0)
    masks = L.edge_masks(d0, thr)

    def net() -> None:
        model(left, right).mean().backward()

    def net_no_grad() -> None:
        with torch.no_grad():
            model(right, left)

    rows = [
        ("network forward + backward", net),
        ("network forward, no gradient", net_no_grad),
        ("pair loss (L^LR or L^T)", lambda: L.pair_loss(d, d_t, flow, mask, K, K, T_ts).loss.sum().backward()),
        ("pair loss, plain autograd", lambda: sum(L.pair_terms_autograd(d, d_t, flow, mask, K, K, T_ts)).sum().backward()),
        ("L^MS, edge pixels", lambda: L.ms_gradient_loss(d, d0, masks).sum().backward()),
        ("L^C, edge pixels", lambda: L.contrastive_loss(d, masks).sum().backward()),
        ("L^MS, dense maps", lambda: _dense_ms(d, d0, masks).sum().backward()),
        ("L^C, dense maps", lambda: _dense_contrastive(d, masks, thr).sum().backward()),
    ]
    times = {name: _seconds(fn, args.repeats) for name, fn in rows}
    base = times[rows[0][0]]
    print(f"{w}x{h}, batch {b}, 1 torch thread; forward + backward unless said")
    for name, t in times.items():
        print(f"  {name:32s} {t * 1000:8.1f} ms  {t / base:6.3f}x the network pass")
    edge_gathered = times["L^MS, edge pixels"] + times["L^C, edge pixels"]
    edge_dense = times["L^MS, dense maps"] + times["L^C, dense maps"]
    print(f"  edge losses gathered / dense: {edge_gathered / edge_dense:.3f}x")
    print(f"  pair loss written out / plain autograd: "
          f"{times['pair loss (L^LR or L^T)'] / times['pair loss, plain autograd']:.3f}x")


if __name__ == "__main__":
    main()
