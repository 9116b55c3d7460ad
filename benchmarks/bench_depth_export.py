"""Depth exported on the source grid: the joint bilateral upsampling the export uses against a
plain bilinear upsampling of the same processing-size depth, on synthetic clips with exact GT
of two kinds (a 4:3 hand-held room, a wide street), scored at the source resolution: AbsRel
and the iBims-1-style depth-boundary completeness / accuracy (px).

    .venv/bin/python benchmarks/bench_depth_export.py [--frames 10] [--seed 4] [--ttt-epochs 0]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from ecsv_recon.config import load_config
from ecsv_recon.export.upsample import bilinear_upsample, joint_bilateral_upsample
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.metrics.depth import BoundaryErrorSums, DepthErrorSums
from ecsv_recon.pipeline import run_pipeline
from ecsv_recon.synth import get_preset, render_sequence

CLIPS = {"room 640x480 (4:3 hand-held)": ("room", 640, 480), "street 832x256 (driving)": ("street", 832, 256)}


def score(seq, run: Path, kind: str) -> dict[str, tuple[float, float, float, float]]:
    """Per method: (AbsRel, boundary completeness, boundary accuracy, seconds per frame)."""
    out = {}
    for name in ("joint bilateral", "bilinear"):
        e, b, secs = DepthErrorSums(), BoundaryErrorSums(), 0.0
        for i in range(len(seq)):
            d = np.load(run / "depth" / kind / f"{i:06d}.npy")
            g, img = seq.gt_depth(i), seq.frame(i).left
            t0 = time.perf_counter()
            up = joint_bilateral_upsample(d, img)[0] if name == "joint bilateral" else bilinear_upsample(d, img.shape[1::-1])
            secs += time.perf_counter() - t0
            e.add(up, g)
            b.add(up, g)
        r = b.result()
        out[name] = (e.result().abs_rel, r["boundary_completeness_px"], r["boundary_accuracy_px"], secs / len(seq))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--ttt-epochs", type=int, default=0, help="0: the backbone's depth; N: after N TTT epochs")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for label, (preset, w, h) in CLIPS.items():
            path = render_sequence(Path(tmp) / preset, get_preset(preset, frames=args.frames, width=w, height=h,
                                                                    supersample=1), seed=args.seed)
            run = Path(tmp) / f"{preset}_run"
            ttt = [f"ttt.epochs={args.ttt_epochs}"] if args.ttt_epochs else ["ttt.enabled=false"]
            run_pipeline(path, run, load_config(None, ["poses.backend=gt", "export.depth=false", *ttt]), until="ttt")
            seq = open_sequence(path)
            lo = open_sequence(run / "input").rig
            print(f"{label}, processed at {lo.width}x{lo.height}, depth {'after TTT' if args.ttt_epochs else 'D^0'}")
            rows = score(seq, run, "ttt" if args.ttt_epochs else "initial")
            for name, (ar, comp, acc, secs) in rows.items():
                print(f"  {name:16s} AbsRel {ar:.4f}  boundary completeness {comp:.2f} px  accuracy {acc:.2f} px"
                      f"  {secs:.3f} s/frame")
            j, b = rows["joint bilateral"], rows["bilinear"]
            print(f"  joint bilateral / bilinear: AbsRel {j[0] / b[0]:.3f}x, completeness {j[1] / b[1]:.2f}x, "
                  f"accuracy {j[2] / b[2]:.2f}x")


if __name__ == "__main__":
    main()
