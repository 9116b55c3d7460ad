"""Benchmark of test-time training (issue 4 targets).

Part 1, KITTI clip (``../shared/data/kitti_odom_06_f000-050``, 51 frames) at 384x112:
TTT time for ``--epochs`` (target <= 10 min on 2 cores), photometric L1/L2 before and
after (target after <= 0.8x before; the official PSMNet KITTI-2015 checkpoint gives 0.0463
on this clip at 384x112), temporal inconsistency before/after. Poses: the clip's GT, or
ORB-SLAM3 (``--poses orbslam3``) through ``ecsv_recon.poses.estimate_poses``.

Part 2, synthetic street with exact GT (rendered at 768x224, processed at 384x112): AbsRel and temporal inconsistency before/after,
and the share of GT depth-edge pixels that survive, with and without L^C.

Ratios are against the no-TTT baseline measured in the same process. Run::

    nice -n 10 .venv/bin/python benchmarks/bench_ttt.py [--epochs 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti_odom_06_f000-050"
PSMNET_L1_384 = 0.0463


def _model(args):
    from ecsv_recon.depth import SHIPPED_COMPACT, build_backbone, load_backbone

    if args.backbone != "compact":  # its shipped weights, or --weights
        return load_backbone(args.backbone, args.weights, args.device), f"{args.backbone} {args.weights or 'shipped'}"
    if args.weights or SHIPPED_COMPACT.is_file():
        return load_backbone("compact", args.weights, args.device), str(args.weights or SHIPPED_COMPACT)
    print("WARNING: no trained compact weights found; using an UNTRAINED compact net", file=sys.stderr)
    torch.manual_seed(0)
    return build_backbone("compact").to(args.device).eval(), "untrained"


def _series_metrics(seq, depths, size, T_wc, cache, gt=None):
    from ecsv_recon.ttt.evaluate import evaluate_depth_series

    return evaluate_depth_series(seq, depths, size, T_wc, cache, gt_depths=gt)


def _after_depths(model, seq, cfg):
    from ecsv_recon.ttt.infer import infer_depth

    return [d for d, _ in infer_depth(model, seq, cfg.size, device=cfg.device, min_disparity=cfg.min_disparity)]


def _ttt_config(args, **run):
    """The TTT settings of the command line (384x112), plus those of one run (``run``)."""
    from ecsv_recon.ttt.config import TTTConfig

    return TTTConfig(size=(384, 112), device=args.device, flow_scale=args.flow_scale, lr=args.lr,
                     lr_schedule=args.lr_schedule, lr_warmup=args.lr_warmup,
                     frame_losses_every_step=args.frame_losses_every_step,
                     stereo_tol=args.stereo_tol, rigid_tol=args.rigid_tol, lr_sgbm=not args.no_lr_sgbm,
                     right_view_grad=args.right_view_grad, pairs_per_step=args.pairs_per_step, threads=args.threads,
                     w_a=args.anchor_weight, contrastive=args.contrastive, freeze=args.freeze, autocast=args.autocast,
                     step_budget=args.step_budget, channels_last=args.channels_last,
                     keyframe_stride=args.keyframe_stride, row_crop=args.row_crop,
                     parallel_halves=args.parallel_halves, edge_source=args.edge_source,
                     memory_cache_mb=args.memory_cache_mb, **run)


def kitti_part(args, work: Path) -> dict:
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.ttt.plan import ttt_flow_cache
    from ecsv_recon.ttt.trainer import run_ttt

    seq = open_sequence(KITTI)
    if args.frames:
        seq.source.left_paths = seq.source.left_paths[: args.frames]
        seq.source.right_paths = seq.source.right_paths[: args.frames]
        seq.timestamps = seq.timestamps[: args.frames]
        seq.gt_poses = seq.gt_poses[: args.frames]
    T_wc, pose_src = seq.gt_poses, "gt"
    if args.poses == "orbslam3":
        from ecsv_recon.poses import estimate_poses

        t0 = time.perf_counter()
        pr = estimate_poses(seq, "orbslam3", work_dir=work / "orbslam3")
        T_wc, pose_src = pr.T_wc, f"orbslam3 ({time.perf_counter() - t0:.0f} s)"
    model, wname = _model(args)
    cfg = _ttt_config(args, losses=tuple(args.losses.split(",")), epochs=args.epochs, seed=args.seed,
                      w_ms=args.edge_weight, w_c=args.edge_weight)
    train_cfg = cfg
    if args.train_size:  # TTT at another size, the adapted net then run at 384x112
        from dataclasses import replace

        from ecsv_recon.ttt.flow import parse_size

        train_cfg = replace(cfg, size=parse_size(args.train_size))
        d0_eval = _after_depths(model, seq, cfg)
    t0, c0 = time.perf_counter(), time.process_time()
    res = run_ttt(seq, T_wc, model, train_cfg, work / "kitti")
    ttt_s, ttt_cpu = time.perf_counter() - t0, time.process_time() - c0
    t0 = time.perf_counter()
    after = _after_depths(model, seq, cfg)
    infer_s = time.perf_counter() - t0
    cache = ttt_flow_cache(work / "kitti", seq, cfg)
    gt_T = seq.gt_poses  # temporal inconsistency always measured with GT poses
    mb = _series_metrics(seq, d0_eval if args.train_size else list(res.d0), cfg.size, gt_T, cache)
    ma = _series_metrics(seq, after, cfg.size, gt_T, cache)
    out = {
        "frames": len(seq), "epochs": args.epochs, "seed": args.seed, "losses": args.losses, "weights": wname, "poses": pose_src,
        "ttt_seconds": ttt_s, "ttt_cpu_seconds": ttt_cpu, "flow_scale": args.flow_scale, "lr": args.lr,
        "lr_schedule": args.lr_schedule, "lr_warmup": args.lr_warmup, "frame_losses_every_step": args.frame_losses_every_step, "stereo_tol": args.stereo_tol,
        "rigid_tol": args.rigid_tol, "lr_sgbm": not args.no_lr_sgbm,
        "right_view_grad": args.right_view_grad, "pairs_per_step": args.pairs_per_step,
        "freeze": args.freeze, "autocast": args.autocast, "step_budget": args.step_budget,
        "channels_last": args.channels_last, "keyframe_stride": args.keyframe_stride,
        "row_crop": args.row_crop, "parallel_halves": args.parallel_halves, "edge_source": args.edge_source,
        "memory_cache_mb": args.memory_cache_mb,
        "ttt_timings": res.timings, "inference_seconds_all_frames": infer_s,
        "ttt_over_inference": ttt_s / infer_s, "skipped_steps": res.skipped_steps,
        "loss_first_epoch": res.epochs[0]["loss"] if res.epochs else None,
        "loss_last_epoch": res.epochs[-1]["loss"] if res.epochs else None,
        "before": mb, "after": ma,
        "photometric_l1_ratio": ma["photometric_l1"] / mb["photometric_l1"],
        "temporal_ratio": ma["temporal_inconsistency"] / mb["temporal_inconsistency"],
        "after_l1_vs_psmnet_0.0463": ma["photometric_l1"] / PSMNET_L1_384,
        "before_l1_vs_psmnet_0.0463": mb["photometric_l1"] / PSMNET_L1_384,
    }
    return out


DEPTH_BANDS = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 80.0))


def _abs_rel_by_depth(depths, gts) -> dict[str, float]:
    """AbsRel per GT depth band (metres) over all frames."""
    d, g = np.stack([np.asarray(x) for x in depths]), np.stack(gts)
    out = {}
    for lo, hi in DEPTH_BANDS:
        m = (g >= lo) & (g < hi) & (g > 0) & (d > 0)
        out[f"{lo:g}-{hi:g} m"] = float((np.abs(d[m] - g[m]) / g[m]).mean()) if m.any() else float("nan")
    return out


def synth_part(args, work: Path) -> dict:
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.geometry import resize_nearest
    from ecsv_recon.metrics.depth import edge_survival
    from ecsv_recon.synth import get_preset, render_sequence
    from ecsv_recon.ttt.plan import ttt_flow_cache
    from ecsv_recon.ttt.trainer import run_ttt

    # rendered at twice the working size, as a camera delivers more pixels than TTT uses
    preset = get_preset("street", frames=args.synth_frames, width=768, height=224)
    root = render_sequence(work / "synth_seq", preset, seed=5)
    seq = open_sequence(root)
    size = (384, 112)
    gt = [resize_nearest(seq.gt_depth(i), size) for i in range(len(seq))]
    out: dict = {"frames": len(seq), "epochs": args.synth_epochs}
    full = tuple(args.losses.split(","))
    runs = {args.losses: full, f"{args.losses} without c": tuple(x for x in full if x != "c"),
            "lr,t (no edge losses, no anchor)": ("lr", "t")}
    if args.synth_full_only:
        runs = {args.losses: full}
    base = None
    import copy

    model0, wname = _model(args)
    out["weights"] = wname
    for name, losses in runs.items():
        model = copy.deepcopy(model0)
        cfg = _ttt_config(args, losses=losses, epochs=args.synth_epochs, seed=args.synth_seed, w_ms=args.edge_weight,
                          w_c=args.edge_weight)
        t0 = time.perf_counter()
        res = run_ttt(seq, seq.gt_poses, model, cfg, work / f"synth_{len(losses)}")
        secs = time.perf_counter() - t0
        after = _after_depths(model, seq, cfg)
        cache = ttt_flow_cache(work / f"synth_{len(losses)}", seq, cfg)
        if base is None:
            mb = _series_metrics(seq, list(res.d0), size, seq.gt_poses, cache, gt)
            base = {"abs_rel": mb["gt_abs_rel"], "delta_exceed_1": mb["gt_delta_exceed_1"],
                    "temporal_inconsistency": mb["temporal_inconsistency"],
                    "edge_survival": float(np.nanmean([edge_survival(d, g) for d, g in zip(res.d0, gt)])),
                    "abs_rel_by_depth": _abs_rel_by_depth(res.d0, gt)}
            out["before"] = base
        ma = _series_metrics(seq, after, size, seq.gt_poses, cache, gt)
        out[name] = {
            "abs_rel": ma["gt_abs_rel"], "delta_exceed_1": ma["gt_delta_exceed_1"],
            "temporal_inconsistency": ma["temporal_inconsistency"],
            "edge_survival": float(np.nanmean([edge_survival(d, g) for d, g in zip(after, gt)])),
            "abs_rel_by_depth": _abs_rel_by_depth(after, gt),
            "abs_rel_ratio": ma["gt_abs_rel"] / base["abs_rel"],
            "temporal_ratio": ma["temporal_inconsistency"] / base["temporal_inconsistency"],
            "seconds": secs, "skipped_steps": res.skipped_steps,
            "edge_mask_share": {str(k): v for k, v in res.edge_share.items()},
        }
    return out


def main() -> None:
    from ecsv_recon.ttt.config import TTTConfig

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--losses", default=",".join(TTTConfig.losses), help="TTT losses (KITTI and the first synthetic run)")
    ap.add_argument("--frames", type=int, default=0, help="use only the first N KITTI frames (0 = all 51)")
    ap.add_argument("--poses", choices=("gt", "orbslam3"), default="gt")
    ap.add_argument("--synth-frames", type=int, default=20)
    ap.add_argument("--synth-epochs", type=int, default=10)
    ap.add_argument("--synth-seed", type=int, default=0, help="TTT seed of the synthetic runs (pair order)")
    ap.add_argument("--synth-full-only", action="store_true", help="synthetic: only the run with all four losses")
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--backbone", default="compact", help="the network TTT fine-tunes (compact, compact-sgbm, ...)")
    ap.add_argument("--anchor-weight", type=float, default=TTTConfig.w_a, help="w_a, the weight of L^A")
    ap.add_argument("--edge-weight", type=float, default=TTTConfig.w_ms, help="w_ms = w_c (both parts)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--flow-scale", type=float, default=TTTConfig.flow_scale, help="flow at this x the working size")
    ap.add_argument("--stereo-tol", type=float, default=TTTConfig.stereo_tol, help="SGBM cross-check of the LR flow (0 = off)")
    ap.add_argument("--rigid-tol", type=float, default=TTTConfig.rigid_tol, help="L^T rigid-flow check (0 = off)")
    ap.add_argument("--pairs-per-step", type=int, default=TTTConfig.pairs_per_step, help="temporal pairs per Adam step")
    ap.add_argument("--right-view-grad", action="store_true", help="backpropagate through the right-view depth too")
    ap.add_argument("--no-lr-sgbm", action="store_true", help="DIS left-right flow only checked against SGBM")
    ap.add_argument("--lr", type=float, default=TTTConfig.lr, help="Adam learning rate")
    ap.add_argument("--contrastive", choices=("hinge", "squared"), default=TTTConfig.contrastive,
                    help="L^C form (squared: the paper's formula)")
    ap.add_argument("--lr-schedule", choices=("constant", "cosine"), default=TTTConfig.lr_schedule)
    ap.add_argument("--lr-warmup", type=int, default=TTTConfig.lr_warmup, help="steps of linear LR warm-up (0 = none)")
    ap.add_argument("--frame-losses-every-step", action=argparse.BooleanOptionalAction,
                    default=TTTConfig.frame_losses_every_step,
                    help="L^LR/L^MS/L^C on every frame of every step (--no-...: once per frame and epoch)")
    ap.add_argument("--freeze", choices=("none", "features", "coarse"), default=TTTConfig.freeze,
                    help="parts of the compact net kept at the start weights (their outputs cached per frame)")
    ap.add_argument("--autocast", choices=("none", "bf16", "auto"), default=TTTConfig.autocast,
                    help="bfloat16 autocast of the network's training passes")
    ap.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=TTTConfig.channels_last,
                    help="channels-last convolutions during TTT")
    ap.add_argument("--step-budget", type=float, default=TTTConfig.step_budget,
                    help="at most this many optimiser steps per frame in all (0 = epochs x steps per epoch)")
    ap.add_argument("--seed", type=int, default=0, help="TTT seed of the KITTI run (pair order)")
    ap.add_argument("--parallel-halves", action=argparse.BooleanOptionalAction, default=TTTConfig.parallel_halves,
                    help="each step's frames as two network runs on two threads")
    ap.add_argument("--edge-source", choices=("d0", "stereo", "d0+stereo"), default=TTTConfig.edge_source,
                    help="the depth whose edges L^MS and L^C keep")
    ap.add_argument("--row-crop", type=float, default=TTTConfig.row_crop,
                    help="share of the rows each TTT step trains on (a random band; 1 = whole frames)")
    ap.add_argument("--memory-cache-mb", type=int, default=TTTConfig.memory_cache_mb,
                    help="step inputs kept in memory (MiB; 0 = read every step)")
    ap.add_argument("--keyframe-stride", type=int, default=TTTConfig.keyframe_stride,
                    help="TTT on every k-th frame, the adapted net then on all")
    ap.add_argument("--train-size", default=None, help="KITTI: TTT at this WxH, metrics of the adapted net at 384x112")
    ap.add_argument("--skip-kitti", action="store_true")
    ap.add_argument("--skip-synth", action="store_true")
    ap.add_argument("--work", type=Path, default=None, help="keep caches here (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (on a shared machine 2 threads thrash)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tmp = tempfile.TemporaryDirectory() if args.work is None else None
    work = Path(tmp.name) if tmp else args.work
    report: dict = {"torch_threads": torch.get_num_threads()}
    if not args.skip_kitti:
        if not KITTI.is_dir():
            print(f"KITTI clip not found at {KITTI}", file=sys.stderr)
        else:
            k = kitti_part(args, work)
            report["kitti"] = k
            print(f"KITTI {k['frames']} frames, {k['epochs']} epochs, losses {k['losses']}, weights {k['weights']}, poses {k['poses']}, "
                  f"lr {k['lr']:g}, freeze {k['freeze']}, autocast {k['autocast']}, channels-last {k['channels_last']}, "
                  f"step budget {k['step_budget']:g}/frame")
            print(f"  TTT time {k['ttt_seconds']:.1f} s wall ({k['ttt_seconds'] / k['frames']:.2f} s per frame), "
                  f"{k['ttt_cpu_seconds']:.1f} s CPU (target <= 600 s); "
                  f"{k['ttt_over_inference']:.1f}x one inference pass over the clip; load average {os.getloadavg()[0]:.1f}")
            print(f"  photometric L1 before {k['before']['photometric_l1']:.4f}  after {k['after']['photometric_l1']:.4f}  "
                  f"ratio {k['photometric_l1_ratio']:.3f} (target <= 0.8)")
            print(f"  photometric L2 before {k['before']['photometric_l2']:.4f}  after {k['after']['photometric_l2']:.4f}")
            print(f"  vs PSMNet KITTI-2015 (0.0463): before {k['before_l1_vs_psmnet_0.0463']:.3f}x  after {k['after_l1_vs_psmnet_0.0463']:.3f}x")
            print(f"  temporal inconsistency before {k['before']['temporal_inconsistency']:.4f}  after "
                  f"{k['after']['temporal_inconsistency']:.4f}  ratio {k['temporal_ratio']:.3f}")
            print(f"  skipped steps {k['skipped_steps']}")
    if not args.skip_synth:
        s = synth_part(args, work)
        report["synthetic"] = s
        b = s["before"]
        print(f"synthetic street {s['frames']} frames, {s['epochs']} epochs, weights {s['weights']}")
        print(f"  {'run':20s} {'AbsRel':>8s} {'d>1.25':>8s} {'temporal':>9s} {'edges kept':>10s}")
        print(f"  {'before (no TTT)':20s} {b['abs_rel']:8.4f} {b['delta_exceed_1']:8.4f} {b['temporal_inconsistency']:9.4f} {b['edge_survival']:10.3f}")
        for name, r in s.items():
            if isinstance(r, dict) and "abs_rel_ratio" in r:
                print(f"  {name:20s} {r['abs_rel']:8.4f} {r['delta_exceed_1']:8.4f} {r['temporal_inconsistency']:9.4f} "
                      f"{r['edge_survival']:10.3f}   AbsRel x{r['abs_rel_ratio']:.3f} temporal x{r['temporal_ratio']:.3f} ({r['seconds']:.0f} s)")
        print("  AbsRel by GT depth: " + "  ".join(f"{band} {v:.3f}" for band, v in b["abs_rel_by_depth"].items())
              + " (before)")
        for name, r in s.items():
            if isinstance(r, dict) and "abs_rel_by_depth" in r and "abs_rel_ratio" in r:
                print(f"  {'':20s}" + "  ".join(f"{band} {v:.3f}" for band, v in r["abs_rel_by_depth"].items())
                      + f" ({name})")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=float))
    if tmp:
        tmp.cleanup()


if __name__ == "__main__":
    main()
