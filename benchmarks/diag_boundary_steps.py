"""Where the exported depth's boundary completeness is lost, by the size of the GT depth step.

Reads a work folder kept by ``bench_depth_export.py --work DIR`` (the clip ``DIR/<preset>`` and
its run ``DIR/<preset>_run`` with ``depth/initial`` and ``depth/ttt``) and prints, for D^0,
TTT's depth and the GT itself brought to the processing size (area mean of inverse depth), each
exported as the depth export does (``export_upsample``): AbsRel, boundary completeness and
accuracy (px, source grid), and the mean distance from GT edge pixels to the nearest exported
edge, split by the depth step across them (log-depth range in a 5x5 window). The GT row is what
the processing size allows at best. docs/depth_ttt.md, session 19:

    python benchmarks/bench_depth_export.py --frames 12 --seed 4 --clip street --work W
    python benchmarks/diag_boundary_steps.py W street

``--upsample KEY=VALUE`` (repeatable) exports with other settings of
:func:`ecsv_recon.export.upsample.joint_bilateral_upsample` (``sigma_stereo``,
``stereo_weight``, ``sigma_space``, ``radius``, ...; session 21's export sweep).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from ecsv_recon.export.upsample import export_upsample
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.metrics.depth import BOUNDARY_MAX_DIST, BoundaryErrorSums, DepthErrorSums, depth_boundaries

STEP_BINS = ((0.0, 0.05), (0.05, 0.20), (0.20, np.inf))
"""Relative depth steps across a GT edge pixel (max / min - 1 in its 5x5 window)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path, help="a bench_depth_export.py --work folder")
    ap.add_argument("preset", choices=("room", "street"))
    ap.add_argument("--upsample", action="append", default=[], metavar="KEY=VALUE",
                    help="a joint_bilateral_upsample setting (default: the export's)")
    args = ap.parse_args()
    settings = {k: float(v) if "." in v or "e" in v else int(v) for k, v in (a.split("=", 1) for a in args.upsample)}
    seq = open_sequence(args.work / args.preset)
    run = args.work / f"{args.preset}_run"
    print(f"{'depth':8s} {'AbsRel':>7s} {'compl.':>7s} {'acc.':>7s}  " +
          "  ".join(f"step {lo:.0%}-{hi:.0%}" if np.isfinite(hi) else f"step >{lo:.0%}" for lo, hi in STEP_BINS))
    for kind in ("initial", "ttt", "gt"):
        errors, edges = DepthErrorSums(), BoundaryErrorSums()
        sums = np.zeros((len(STEP_BINS), 2))
        for i in range(len(seq)):
            d = np.load(run / "depth" / ("ttt" if kind == "gt" else kind) / f"{i:06d}.npy")
            g, fr = seq.gt_depth(i), seq.frame(i)
            if kind == "gt":  # the GT at the processing size: inverse depth averaged over each cell
                inv = cv2.resize(np.where(g > 0, 1 / np.maximum(g, 1e-9), 0).astype(np.float32), d.shape[::-1],
                                 interpolation=cv2.INTER_AREA)
                d = np.where(inv > 0, 1 / np.maximum(inv, 1e-9), 0).astype(np.float32)
            up = export_upsample(d, fr.left, fr.right, seq.rig.focal, seq.rig.baseline, **settings)[0]
            errors.add(up, g)
            edges.add(up, g)
            eg, ep = depth_boundaries(g), depth_boundaries(up)
            dist = np.minimum(cv2.distanceTransform((~ep).astype(np.uint8), cv2.DIST_L2, 5), BOUNDARY_MAX_DIST)
            log_d = np.log(np.maximum(g, 1e-6)).astype(np.float32)
            step = np.expm1(cv2.dilate(log_d, np.ones((5, 5))) - cv2.erode(log_d, np.ones((5, 5))))[eg]
            for k, (lo, hi) in enumerate(STEP_BINS):
                m = (step >= lo) & (step < hi)
                sums[k] += dist[eg][m].sum(), m.sum()
        r = edges.result()
        cells = "  ".join(f"{s / max(n, 1):5.2f} px ({n / sums[:, 1].sum():.0%})" for s, n in sums)
        print(f"{kind:8s} {errors.result().abs_rel:7.4f} {r['boundary_completeness_px']:7.3f} "
              f"{r['boundary_accuracy_px']:7.3f}  {cells}", flush=True)


if __name__ == "__main__":
    main()
