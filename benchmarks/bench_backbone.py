"""Backbone speed: learned nets' forward+backward+Adam step (what one TTT step costs) and
forward only, against OpenCV SGBM forward, at 384x112 and 640x192, batch 1, same process.

    .venv/bin/python benchmarks/bench_backbone.py [--threads 1] [--repeats 5] [--backbone compact --backbone compact-sgbm]
    .venv/bin/python benchmarks/bench_backbone.py --threads 2 --backbone compact --backbone compact-convex
    .venv/bin/python benchmarks/bench_backbone.py --threads 2 --sizes 239x179,357x268,478x358

The last line also prints each size's step against the first size's (what a larger
``ingest.max_pixels`` costs TTT).

``compact-convex`` is the compact net with ``CompactConfig.upsample="convex"`` (the shipped
weights and a zero, i.e. bilinear, upsampling head: its cost, not a trained one).

Also times SGBM's hole fill alone (``fill_invalid``, occlusions told from mismatches, against
the row-wise ``background_fill`` it starts from) on SGBM's disparity of a held-out synthetic
pair rendered at the size (the random images of the other rows leave almost no valid pixel).

Prints median wall times, CPU times and ratios against SGBM at the same size. Timings on
a shared machine are noisy: compare the ratios, and the CPU-time column, which is less
affected by other processes than wall time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np
import torch

from ecsv_recon.depth import BACKBONES, build_backbone, load_backbone
from ecsv_recon.depth.sgbm import background_fill, fill_invalid
from ecsv_recon.depth.synthdata import SynthStereoSource


def _time(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm-up
    walls, cpus = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--backbone", action="append", choices=["compact", "compact-sgbm", "compact-convex"],
                    help="learned backbone(s) to time (repeatable; default compact)")
    ap.add_argument("--sizes", default="384x112,640x192", help="comma-separated WxH (default: %(default)s)")
    args = ap.parse_args()
    sizes = [tuple(int(v) for v in t.split("x")) for t in args.sizes.split(",")]
    torch.set_num_threads(args.threads)
    nets = {}
    for name in args.backbone or ["compact"]:
        if name == "compact-convex":
            net = build_backbone("compact", config={"upsample": "convex"})
            net.load_state_dict(load_backbone("compact").state_dict(), strict=False)
        else:
            shipped = BACKBONES[name].shipped_weights
            net = load_backbone(name) if shipped is not None and shipped.is_file() else build_backbone(name)
        net.train()
        nets[name] = (net, torch.optim.Adam(net.parameters(), lr=4e-5))
        print(f"{name}: {sum(p.numel() for p in net.parameters())} parameters")
    sgbm = load_backbone("sgbm")
    print(f"torch threads {args.threads}; median of {args.repeats}")
    print(f"{'size':>8s} {'what':34s} {'wall ms':>9s} {'cpu ms':>9s} {'x SGBM wall':>12s}")
    first_step: dict[str, float] = {}
    for w, h in sizes:
        g = torch.Generator().manual_seed(0)
        left, right = torch.rand(1, 3, h, w, generator=g), torch.rand(1, 3, h, w, generator=g)
        rows = [("SGBM forward", _time(lambda left=left, right=right: sgbm(left, right), args.repeats))]
        pair = SynthStereoSource(0, "val", size=(w, h), supersample=1).render(1000)
        raw = sgbm.raw_disparity_numpy(*(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (pair.left, pair.right)))
        valid = np.isfinite(raw)
        disp = np.where(valid, raw, 0.0)
        rows += [(f"hole fill by cause ({100 * (1 - valid.mean()):.0f} % holes)",
                  _time(lambda d=disp, v=valid: fill_invalid(d, v), args.repeats)),
                 ("hole fill, background only", _time(lambda d=disp, v=valid: background_fill(d, v), args.repeats))]
        for name, (net, opt) in nets.items():

            def step(net=net, opt=opt, left=left, right=right):
                opt.zero_grad(set_to_none=True)
                net(left, right).mean().backward()
                opt.step()

            def fwd(net=net, left=left, right=right):
                with torch.no_grad():
                    net(left, right)

            rows += [(f"{name} forward", _time(fwd, args.repeats)),
                     (f"{name} fwd+bwd+Adam step", _time(step, args.repeats))]
        base = rows[0][1]
        for what, (wall, cpu) in rows:
            print(f"{w}x{h:<4d} {what:34s} {1e3 * wall:9.1f} {1e3 * cpu:9.1f} {wall / base[0]:12.2f}")
        for what, (wall, _) in rows:
            if what.endswith("step"):
                first = first_step.setdefault(what, wall)
                print(f"{w}x{h:<4d} {what:34s} {wall / first:.2f}x the first size's ({w * h / (sizes[0][0] * sizes[0][1]):.2f}x the pixels)")


if __name__ == "__main__":
    main()
