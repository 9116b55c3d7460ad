"""Depth exported on the source grid: the export's upsampling (first-order joint bilateral,
guided by the source image and SGBM's matches on the source-size pair) against the image
alone as guide (the export until session 18), its zero-order form (until session 13), a plain
bilinear upsampling of the same processing-size depth, and running the same
network (start or adapted weights) on the source frames at the source size, on synthetic clips
with exact GT of two kinds (a 4:3 hand-held room, a wide street), scored at the source
resolution: AbsRel, the iBims-1-style depth-boundary completeness / accuracy (px), and the
median angle between the surface normals of the depth and of the GT, more than 4 px from a GT
edge (what relighting reads from a depth pass; texture printed into the depth shows there).

    .venv/bin/python benchmarks/bench_depth_export.py [--frames 10] [--seed 4] [--ttt-epochs 0]

With ``--ttt-epochs N`` the depth before and after N epochs of TTT (default settings otherwise,
GT poses) is scored, with the ratios that issue 13 sets targets for; ``--kitti`` adds the
shared KITTI clip (no GT depth: photometric L1 and temporal inconsistency on the source grid).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from ecsv_recon.config import load_config
from ecsv_recon.export.upsample import bilinear_upsample, export_upsample, joint_bilateral_upsample
from ecsv_recon.geometry import backproject
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.metrics.depth import BoundaryErrorSums, DepthErrorSums, depth_boundaries
from ecsv_recon.pipeline import run_pipeline
from ecsv_recon.synth import get_preset, render_sequence

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_odom_06_f000-050"
CLIPS = {"room 640x480 (4:3 hand-held)": ("room", 640, 480), "street 832x256 (driving)": ("street", 832, 256)}


def source_size_net(run: Path, kind: str):
    """The run's network (start weights for ``initial``, the adapted ones for ``ttt``) and a
    function of frame images -> its depth computed at the source size itself."""
    import torch

    from ecsv_recon.depth import load_backbone, predict_disparity

    cfg = load_config(run / "config.yaml")
    model = load_backbone("compact", weights=Path(cfg.depth.weights) if cfg.depth.weights else None)
    if kind == "ttt":
        state = torch.load(run / "ttt" / "weights_final.pt")
        if any(k.startswith("up_mask.") for k in state):  # trained with ttt.upsample convex
            model.add_convex_upsampling()
        model.load_state_dict(state)

    def depth(frame, rig) -> np.ndarray:
        with torch.no_grad():
            d = predict_disparity(model, frame.left, frame.right)
        return (rig.focal * rig.baseline / np.maximum(d, cfg.ttt.min_disparity)).astype(np.float32)

    return depth


def normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit normals ``(H - 2, W - 2, 3)`` of the camera-frame points of ``depth`` (central differences)."""
    p = backproject(depth, K)
    n = np.cross(p[1:-1, 2:] - p[1:-1, :-2], p[2:, 1:-1] - p[:-2, 1:-1])
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def normal_errors_deg(pred: np.ndarray, gt: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Angles (deg) between the normals of ``pred`` and ``gt`` depth, more than 4 px from a GT edge
    and where both have depth at the pixel and its four neighbours."""
    away = cv2.distanceTransform((~depth_boundaries(gt)).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1] > 4
    both = cv2.erode(((pred > 0) & (gt > 0)).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # the differences' pixels too
    ok = away & both[1:-1, 1:-1]
    cos = np.clip((normals(pred, K) * normals(gt, K)).sum(-1), -1.0, 1.0)
    return np.degrees(np.arccos(cos[ok]))


def score(seq, run: Path, kind: str) -> dict[str, tuple[float, float, float, float, float]]:
    """Per method: (AbsRel, boundary completeness, boundary accuracy, median normal error deg, seconds per frame)."""
    out = {}
    net = source_size_net(run, kind)
    for name in ("export", "joint bilateral", "zero-order JBU", "bilinear", "net at the source size"):
        e, b, secs, angles = DepthErrorSums(), BoundaryErrorSums(), 0.0, []
        for i in range(len(seq)):
            d = np.load(run / "depth" / kind / f"{i:06d}.npy")
            g, frame = seq.gt_depth(i), seq.frame(i)
            img = frame.left
            t0 = time.perf_counter()
            if name == "export":  # the image and the stereo guide
                up = export_upsample(d, img, frame.right, seq.rig.focal, seq.rig.baseline)[0]
            elif name == "joint bilateral":  # the image alone (the export until session 18)
                up = joint_bilateral_upsample(d, img)[0]
            elif name == "zero-order JBU":  # the parameters it had: sigma 1 low-res pixel, a 4x4 window
                up = joint_bilateral_upsample(d, img, sigma_space=1.0, radius=2, first_order=False)[0]
            elif name == "bilinear":
                up = bilinear_upsample(d, img.shape[1::-1])
            else:
                up = net(frame, seq.rig)
            secs += time.perf_counter() - t0
            e.add(up, g)
            b.add(up, g)
            angles.append(normal_errors_deg(up, g, seq.rig.K_left))
        r = b.result()
        out[name] = (e.result().abs_rel, r["boundary_completeness_px"], r["boundary_accuracy_px"],
                     float(np.median(np.concatenate(angles))), secs / len(seq))
    return out


def kitti_part(args, tmp: Path) -> None:
    """The shared KITTI clip (GT poses, no GT depth): photometric L1 and temporal inconsistency
    of the depth on the source grid (upsampled as the export) before and after TTT."""
    from ecsv_recon.ttt.config import TTTConfig
    from ecsv_recon.ttt.data import MapSequence
    from ecsv_recon.ttt.evaluate import evaluate_depth_series
    from ecsv_recon.ttt.plan import ttt_flow_cache

    run = tmp / "kitti_run"
    cfg = load_config(None, ["poses.backend=gt", "export.depth=false", epochs_setting(args.ttt_epochs), *args.sets])
    run_pipeline(KITTI, run, cfg, until="ttt")
    src = open_sequence(KITTI)
    n, size = len(src), (src.rig.width, src.rig.height)
    lo = open_sequence(run / "input").rig
    cache = ttt_flow_cache(tmp / "kitti_source_flow", src, TTTConfig(size=size, flow_scale=1.0))  # L^T-style masks
    print(f"KITTI 06, {n} frames, processed at {lo.width}x{lo.height}, scored at {size[0]}x{size[1]}, GT poses")
    res = {}
    for name, kind in (("D^0", "initial"), ("after TTT", "ttt")):
        def exported(i: int, k: str = kind) -> np.ndarray:
            frame = src.frame(i)
            return export_upsample(np.load(run / "depth" / k / f"{i:06d}.npy"), frame.left, frame.right,
                                   src.rig.focal, src.rig.baseline)[0]

        up = MapSequence(n, exported)
        res[name] = evaluate_depth_series(src, up, size, src.gt_poses, cache)
        print(f"  {name:9s} photometric L1 {res[name]['photometric_l1']:.4f}  "
              f"temporal inconsistency {res[name]['temporal_inconsistency']:.4f}")
    a, b = res["after TTT"], res["D^0"]
    print(f"  after / before TTT: photometric L1 {a['photometric_l1'] / b['photometric_l1']:.3f}x (target <= 0.8x), "
          f"temporal {a['temporal_inconsistency'] / b['temporal_inconsistency']:.3f}x (target < 1)")


def epochs_arg(text: str) -> int | str:
    """``--ttt-epochs``: a number of epochs, or ``auto`` (``ttt.epochs`` null, the default)."""
    return text if text == "auto" else int(text)


def epochs_setting(epochs: int | str) -> str:
    """The config override of ``--ttt-epochs``."""
    return f"ttt.epochs={'null' if epochs == 'auto' else epochs}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--ttt-epochs", type=epochs_arg, default=0,
                    help="0: the backbone's depth; N: after N TTT epochs; auto: the default's (20, more on short clips)")
    ap.add_argument("--clip", choices=[v[0] for v in CLIPS.values()], action="append", default=None,
                    help="only these clips (default: both)")
    ap.add_argument("--kitti", action="store_true", help="also the shared KITTI clip (needs --ttt-epochs)")
    ap.add_argument("--work", type=Path, default=None, help="keep the clips and run folders here (default: a temp folder)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override key=value")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        tmp = str(args.work) if args.work else scratch
        for label, (preset, w, h) in CLIPS.items():
            if args.clip and preset not in args.clip:
                continue
            path = render_sequence(Path(tmp) / preset, get_preset(preset, frames=args.frames, width=w, height=h,
                                                                    supersample=1), seed=args.seed)
            run = Path(tmp) / f"{preset}_run"
            ttt = [epochs_setting(args.ttt_epochs)] if args.ttt_epochs else ["ttt.enabled=false", "depth.backend=compact"]
            run_pipeline(path, run, load_config(None, ["poses.backend=gt", "export.depth=false", *ttt, *args.sets]), until="ttt")
            seq = open_sequence(path)
            lo = open_sequence(run / "input").rig
            print(f"{label}, processed at {lo.width}x{lo.height}, scored at {seq.rig.width}x{seq.rig.height}")
            kinds = {"D^0": "initial", "after TTT": "ttt"} if args.ttt_epochs else {"D^0": "initial"}
            rows = {name: score(seq, run, kind) for name, kind in kinds.items()}
            for name, by_method in rows.items():
                for method, (ar, comp, acc, nerr, secs) in by_method.items():
                    print(f"  {name:9s} {method:22s} AbsRel {ar:.4f}  boundary completeness {comp:.2f} px  "
                          f"accuracy {acc:.2f} px  normals {nerr:.1f} deg  {secs:.3f} s/frame")
                for method in ("export", "joint bilateral"):
                    j, b = by_method[method], by_method["bilinear"]
                    print(f"  {name:9s} {method} / bilinear: AbsRel {j[0] / b[0]:.3f}x, completeness "
                          f"{j[1] / b[1]:.2f}x, accuracy {j[2] / b[2]:.2f}x")
            if args.ttt_epochs:
                a, b = rows["after TTT"]["export"], rows["D^0"]["export"]
                print(f"  exported, after / before TTT: AbsRel {a[0] / b[0]:.3f}x "
                      f"(target <= 0.7x and <= 0.05), completeness {a[1] / b[1]:.3f}x (target <= 0.8x), "
                      f"accuracy {a[2] / b[2]:.3f}x (target <= 1)")
        if args.kitti and args.ttt_epochs:
            kitti_part(args, Path(tmp))

if __name__ == "__main__":
    main()
