"""Backbone depth (no TTT) at the default processing size (``ingest.max_pixels``) against the
source size, on synthetic clips with exact GT of two kinds: a 4:3 hand-held room and a wide
street. Prints AbsRel, delta>1.25 and seconds per frame of each, and the ratios default / source.

    .venv/bin/python benchmarks/bench_processing_size.py [--frames 10] [--seed 4]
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

CLIPS = {"room 640x480 (4:3 hand-held)": ("room", 640, 480), "street 832x256 (driving)": ("street", 832, 256)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seed", type=int, default=4)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for label, (preset, w, h) in CLIPS.items():
            seq = render_sequence(Path(tmp) / preset, get_preset(preset, frames=args.frames, width=w, height=h,
                                                                   supersample=1), seed=args.seed)
            rows = {}
            for name, mp in (("default", "43008"), ("source", "null")):
                run = Path(tmp) / f"{preset}_{name}"
                cfg = load_config(None, ["poses.backend=gt", "ttt.enabled=false", "depth.backend=compact", f"ingest.max_pixels={mp}",
                                         "export.depth=false"])
                t0 = time.perf_counter()
                run_pipeline(seq, run, cfg, until="depth_export")
                secs = (time.perf_counter() - t0) / args.frames
                m = evaluate_depth_run(run)
                rows[name] = (m["size"], m["after"]["gt_abs_rel"], m["after"]["gt_delta_exceed_1"], secs)
            print(label)
            for name, (size, ar, d1, secs) in rows.items():
                print(f"  {name:8s} {size[0]}x{size[1]}  AbsRel {ar:.4f}  delta>1.25 {d1:.4f}  {secs:.2f} s/frame")
            d, s = rows["default"], rows["source"]
            print(f"  default/source: AbsRel {d[1] / s[1]:.2f}x, delta>1.25 {d[2] / s[2]:.2f}x, time {d[3] / s[3]:.2f}x")


if __name__ == "__main__":
    main()
