"""How much of TTT's gradient each loss term carries while TTT runs, on a real clip.

Trains as TTT does (Adam, the default plan) for ``--epochs`` epochs; at every step of the
last epoch it computes every weighted term of the step loss (``w_lr L^LR``, ``w_t L^T``,
``w_ms L^MS``, ``w_c L^C``, ``w_a L^A``) and the norm of its gradient with respect to all
network parameters, separately, and prints the mean value and the mean share of the summed
gradient norms per term. (At the start weights L^MS, L^C and L^A are 0 with no gradient:
D equals D^0, whose edges set the thresholds; they act once the depth moves.) Run::

    .venv/bin/python benchmarks/bench_ttt_grad_share.py [CLIP] [--epochs 3] [--set w_c=10 ...]

``CLIP`` defaults to the bundled KITTI example; ``--synthetic`` renders a street with the
given seed instead. ``--set`` takes ``TTTConfig`` fields (e.g. ``w_ms=5``) to see the shares
a reweighting gives.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import torch

from ecsv_recon.config import _parse_scalar
from ecsv_recon.depth import load_backbone
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.ttt.config import TTTConfig
from ecsv_recon.ttt.data import DepthStore, FrameReader
from ecsv_recon.ttt.edges import streaming_edge_thresholds
from ecsv_recon.ttt.flow import precompute_flows
from ecsv_recon.ttt.infer import initial_depth_batches
from ecsv_recon.ttt.plan import plan_epoch, ttt_flow_cache, ttt_plan
from ecsv_recon.ttt.step import RigTensors, StepLoader, step_loss

REPO = Path(__file__).resolve().parents[1]
WEIGHT = {"lr": "w_lr", "t": "w_t", "ms": "w_ms", "c": "w_c", "a": "w_a"}


def shares(seq, T_wc, cfg: TTTConfig, work: Path, epochs: int) -> dict[str, tuple[float, float]]:
    """Per term: (mean weighted value, mean share of the gradient norm) over the last of ``epochs`` epochs."""
    torch.set_num_threads(1)
    cfg = cfg.at_size_of(seq).validate()
    dev = torch.device("cpu")
    model = load_backbone("compact").eval()
    rig = seq.rig.scaled(*cfg.size)
    frames = FrameReader(seq, cfg.size)
    plan = ttt_plan(len(seq), T_wc, cfg)
    cache = ttt_flow_cache(work, seq, cfg)
    precompute_flows(cache, FrameReader(seq, None).pair, len(seq), plan.needs_lr, plan.temporal_pairs)
    store = DepthStore(work / "d0.npy", (len(seq), cfg.size[1], cfg.size[0]))
    store.write("bench", initial_depth_batches(model, frames, rig, dev, cfg.min_disparity))
    thr = streaming_edge_thresholds(store.read, len(seq), cfg.scales, cfg.edge_share, cfg.ms_alpha_floor,
                                    cfg.c_alpha_floor)
    rig_t = RigTensors.of(rig, dev)
    loader = StepLoader(cfg, frames, FrameReader(seq, None), cache, store.read, thr, T_wc, rig_t, dev)
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=cfg.lr)
    vals: dict[str, list[float]] = {k: [] for k in cfg.losses}
    norms: dict[str, list[float]] = {k: [] for k in cfg.losses}
    for epoch in range(epochs):
        for frames_, group, own in plan_epoch(len(seq), plan.temporal_pairs, cfg, np.random.default_rng([cfg.seed, epoch])):
            data = loader.load(frames_, group, own)
            loss, parts = step_loss(model, cfg, rig_t, data, frames_, group, own)
            if epoch == epochs - 1:
                for k, v in parts.items():
                    w = getattr(cfg, WEIGHT[k])
                    g = torch.autograd.grad(w * v, params, retain_graph=True, allow_unused=True)
                    norms[k].append(float(torch.sqrt(sum((x.double() ** 2).sum() for x in g if x is not None))))
                    vals[k].append(float(w * v.detach()))
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
    out = {}
    for k in cfg.losses:
        if norms[k]:
            out[k] = (float(np.mean(vals[k])), float(np.mean(norms[k])))
    total = sum(n for _, n in out.values())
    return {k: (v, n / total) for k, (v, n) in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clip", nargs="?", type=Path, default=REPO / "examples" / "kitti06_f000-019")
    ap.add_argument("--synthetic", type=int, default=None, metavar="SEED", help="a rendered street instead of CLIP")
    ap.add_argument("--frames", type=int, default=10, help="first N frames of the clip")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--size", default="384x112")
    ap.add_argument("--set", action="append", default=[], help="TTTConfig field=value")
    args = ap.parse_args()
    from ecsv_recon.pipeline.artifacts import subset_sequence
    from ecsv_recon.ttt.flow import parse_size

    over = {k: _parse_scalar(v) for k, v in (s.split("=", 1) for s in args.set)}
    cfg = dataclasses.replace(TTTConfig(size=parse_size(args.size)), **over)
    with tempfile.TemporaryDirectory() as tmp:
        if args.synthetic is not None:
            from ecsv_recon.synth import get_preset, render_sequence

            args.clip = render_sequence(Path(tmp) / "street", get_preset("street", frames=args.frames), seed=args.synthetic)
        seq = open_sequence(args.clip)
        seq = subset_sequence(seq, list(range(min(args.frames, len(seq)))))
        res = shares(seq, seq.gt_poses, cfg, Path(tmp), args.epochs)
    print(f"{args.clip.name}, {len(seq)} frames at {cfg.size[0]}x{cfg.size[1]}, epoch {args.epochs} of TTT; "
          f"{', '.join(args.set) or 'default weights'}")
    for k, (v, s) in res.items():
        print(f"  {k:3s} {WEIGHT[k]}={getattr(cfg, WEIGHT[k]):<6g} weighted value {v:8.4f}  gradient share {100 * s:5.1f} %")


if __name__ == "__main__":
    main()
