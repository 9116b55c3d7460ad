"""Depth without TTT at three processing sizes, scored on the source grid against exact GT: the
TTT size (the default, at most 43008 pixels), the size chosen from the clip's near-surface
disparity (``ingest.no_ttt_size=disparity``, :mod:`ecsv_recon.pipeline.sizing`) and the source
size. Synthetic clips of two kinds (4:3 hand-held rooms, wide streets), default backbone
(``auto`` = compact-sgbm without TTT). Prints AbsRel, delta>1.25, boundary completeness and
seconds per frame of each, and each size's ratios against the TTT size of the same run.

    .venv/bin/python benchmarks/bench_processing_size.py [--frames 8] [--seeds 4 2 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from ecsv_recon.config import load_config
from ecsv_recon.pipeline import run_pipeline
from ecsv_recon.synth import get_preset, render_sequence
from ecsv_recon.ttt.evaluate import evaluate_depth_run

CLIPS = {"room 640x480 (4:3 hand-held)": ("room", 640, 480), "room 1024x768 (4:3 hand-held)": ("room", 1024, 768),
         "street 832x256 (driving)": ("street", 832, 256)}
SIZES = {"ttt-size": [], "disparity": ["ingest.no_ttt_size=disparity"],
         "source": ["ingest.no_ttt_size=max_pixels", "ingest.max_pixels=null"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seeds", type=int, nargs="+", default=[4, 2, 5])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for label, (preset, w, h) in CLIPS.items():
            for seed in args.seeds:
                seq = render_sequence(Path(tmp) / f"{preset}{w}_{seed}", get_preset(preset, frames=args.frames, width=w,
                                                                                   height=h), seed=seed)
                rows = {}
                for name, sets in SIZES.items():
                    run = Path(tmp) / f"{preset}{w}_{seed}_{name}"
                    cfg = load_config(None, ["poses.backend=gt", "ttt.enabled=false", *sets])
                    t0 = time.perf_counter()
                    run_pipeline(seq, run, cfg, until="depth_export")
                    secs = (time.perf_counter() - t0) / args.frames
                    m = evaluate_depth_run(run)
                    e = m["export"]
                    rows[name] = (m["size"], e["gt_abs_rel"], e["gt_delta_exceed_1"], e["gt_boundary_completeness_px"],
                                  secs)
                print(f"{label}, seed {seed}")
                base = rows["ttt-size"]
                for name, (size, ar, d1, bc, secs) in rows.items():
                    print(f"  {name:9s} {size[0]:4d}x{size[1]:<4d} AbsRel {ar:.4f} ({ar / base[1]:.2f}x)  "
                          f"delta>1.25 {d1:.4f} ({d1 / base[2]:.2f}x)  completeness {bc:.2f} px ({bc / base[3]:.2f}x)  "
                          f"{secs:.2f} s/frame ({secs / base[4]:.2f}x)")


if __name__ == "__main__":
    main()
