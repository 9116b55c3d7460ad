"""Speed of the export's depth upsampling (processing size -> source grid), as ratios against
the zero-order joint bilateral upsampling (the export until session 13) and bilinear, timed in
the same process on a synthetic frame (random texture; the cost does not depend on content).
Also the stereo guide (SGBM on the source-size pair, ``stereo_inverse_depth``; the right
image is the left shifted by 8 px, the range the one a 0.12 m rig at depths from 2 m needs),
the export's whole upsampling with it (``export_upsample``), and the warp of a raw rig's
export onto its distorted plate (``Rectification.to_raw_grid``, per frame, its maps computed
once per run and timed apart).

    .venv/bin/python benchmarks/bench_upsample_speed.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from ecsv_recon.export.upsample import bilinear_upsample, export_upsample, joint_bilateral_upsample, stereo_inverse_depth
from ecsv_recon.io.rectify import Rectification
from ecsv_recon.synth import get_preset, raw_rig

# (source size, processing size): a 4:3 hand-held plate at the default pixel budget, a
# KITTI-like drive, a 1080p plate
SIZES = {"640x480 from 239x179": ((640, 480), (239, 179)), "1241x376 from 376x114": ((1241, 376), (376, 114)),
         "1920x1080 from 274x154": ((1920, 1080), (274, 154))}


def best_of(fn, repeats: int) -> float:
    """Fastest of ``repeats`` calls (s)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n_cpu = min(os.cpu_count() or 1, 8)
    for label, ((W, H), (w, h)) in SIZES.items():
        depth = (2.0 + rng.random((h, w))).astype(np.float32)
        conf = rng.random((h, w)).astype(np.float32)
        guide = (rng.random((H, W, 3)) * 255).astype(np.uint8)
        right, focal = np.roll(guide, -8, axis=1), 0.8 * W
        runs = {
            "zero order (sigma 1, 4x4)": lambda: joint_bilateral_upsample(depth, guide, sigma_space=1.0, radius=2,
                                                                          confidence=conf, first_order=False, threads=1),
            "first order, 1 thread": lambda: joint_bilateral_upsample(depth, guide, confidence=conf, threads=1),
            f"first order, {n_cpu} threads (default)": lambda: joint_bilateral_upsample(depth, guide, confidence=conf),
            "bilinear": lambda: bilinear_upsample(depth, (W, H)),
            "stereo guide (SGBM, source pair)": lambda: stereo_inverse_depth(guide, right, focal, 0.12, 0.5),
            "export (first order + stereo guide)": lambda: export_upsample(depth, guide, right, focal, 0.12, conf),
        }
        rig = raw_rig(get_preset("room", width=W, height=H))
        R1 = np.eye(3)
        rect = Rectification(rig, R1, rig.K_left)
        up, conf_up = joint_bilateral_upsample(depth, guide, confidence=conf)
        secs = {name: best_of(fn, args.repeats) for name, fn in runs.items()}
        t0 = time.perf_counter()
        rect.raw_pixels_in_rectified  # noqa: B018 (the maps, once per run)
        secs["raw plate: maps, once per run"] = time.perf_counter() - t0
        secs["raw plate: warp per frame"] = best_of(lambda: rect.to_raw_grid(up, conf_up), args.repeats)
        base = secs["zero order (sigma 1, 4x4)"]
        print(label)
        for name, s in secs.items():
            print(f"  {name:32s} {s * 1000:8.1f} ms  {s / base:5.2f}x the zero order")


if __name__ == "__main__":
    main()
