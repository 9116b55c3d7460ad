#!/usr/bin/env python
"""Pose backends: ORB-SLAM3 stereo against the COLMAP rig baseline (issue 3 targets).

1. Shared KITTI 06 clip (51 frames, 1226x370, 59.9 m): orbslam3 frames posed, ATE rmse
   (SE3) against GT, frames/s end to end (process start and vocabulary load included),
   over ``--orb-runs`` runs (ORB-SLAM3 is not deterministic); then colmap-rig once, and
   the speed ratio colmap-rig / orbslam3 (wall time, and CPU time, which the other jobs
   on a shared machine disturb less).
2. How the ratio grows with length: synthetic street drives of ``--short`` and ``--long``
   frames (416x128 by default), both backends on each.

Targets (issue 3): 51/51 frames, ATE <= 0.10 m, >= 10 frames/s, >= 20x faster.

    nice -n 10 .venv/bin/python benchmarks/bench_poses.py [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ecsv_recon.io.readers import open_sequence  # noqa: E402
from ecsv_recon.poses import estimate_poses  # noqa: E402
from ecsv_recon.poses.compare import evaluate_result  # noqa: E402

KITTI = REPO.parent / "shared" / "data" / "kitti_odom_06_f000-050"


def run(seq, backend: str, work: Path | None = None) -> dict:
    t0 = time.perf_counter()
    res = estimate_poses(seq, backend, work_dir=work)
    wall = time.perf_counter() - t0
    ev = evaluate_result(res, seq)
    return {
        "backend": backend, "frames": len(res), "posed": res.n_valid, "segments": len(res.segments),
        "wall_s": wall, "cpu_s": res.timings.get("cpu"), "fps": len(res) / wall,
        "ate_se3_m": ev.get("ate_se3_m"), "ate_sim3_m": ev.get("ate_sim3_m"), "scale": ev.get("sim3_scale"),
        "timings": res.timings,
    }


def line(r: dict) -> str:
    ate = "n/a" if r["ate_se3_m"] is None else f"{r['ate_se3_m']:.4f}"
    return (f"  {r['backend']:<11} posed {r['posed']:>3}/{r['frames']:<3} seg {r['segments']}  "
            f"wall {r['wall_s']:7.2f} s  cpu {r['cpu_s']:7.2f} s  {r['fps']:6.2f} frames/s  ATE(SE3) {ate} m")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clip", type=Path, default=KITTI)
    ap.add_argument("--orb-runs", type=int, default=3)
    ap.add_argument("--short", type=int, default=50)
    ap.add_argument("--long", type=int, default=300)
    ap.add_argument("--width", type=int, default=416)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--no-kitti-colmap", action="store_true", help="skip colmap-rig on the clip (~4-8 min)")
    ap.add_argument("--no-length", action="store_true", help="skip the synthetic length study")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    args = ap.parse_args()
    out: dict = {}
    t_all = time.perf_counter()

    if args.clip.is_dir():
        seq = open_sequence(args.clip)
        print(f"KITTI clip {args.clip.name}: {len(seq)} frames {seq.rig.width}x{seq.rig.height}")
        orb = [run(seq, "orbslam3") for _ in range(args.orb_runs)]
        for r in orb:
            print(line(r))
        ates = [r["ate_se3_m"] for r in orb if r["ate_se3_m"] is not None]
        best = min(orb, key=lambda r: r["wall_s"])
        med_wall = float(np.median([r["wall_s"] for r in orb]))
        med_cpu = float(np.median([r["cpu_s"] for r in orb]))
        print(f"  orbslam3 over {len(orb)} runs: posed {[r['posed'] for r in orb]}, ATE(SE3) "
              f"{min(ates):.4f}-{max(ates):.4f} m, median {len(seq) / med_wall:.1f} frames/s "
              f"(best {best['fps']:.1f}), start+vocab {np.median([r['timings']['start'] for r in orb]):.2f} s")
        out["kitti"] = {"orbslam3": orb}
        if not args.no_kitti_colmap:
            with tempfile.TemporaryDirectory() as tmp:
                col = run(seq, "colmap-rig", Path(tmp))
            print(line(col))
            stages = {k: round(v, 1) for k, v in col["timings"].items()}
            print(f"  colmap-rig stages (s): {stages}")
            ratio_wall = col["wall_s"] / med_wall
            ratio_cpu = col["cpu_s"] / med_cpu
            print(f"  speed ratio colmap-rig / orbslam3: {ratio_wall:.1f}x wall (median orbslam3 run), "
                  f"{ratio_cpu:.1f}x CPU time")
            out["kitti"].update(colmap_rig=col, ratio_wall=ratio_wall, ratio_cpu=ratio_cpu)
    else:
        print(f"KITTI clip not found at {args.clip}: skipped")

    if not args.no_length:
        from ecsv_recon.synth import get_preset, render_sequence

        out["length"] = {}
        with tempfile.TemporaryDirectory() as tmp:
            for n in (args.short, args.long):
                t0 = time.perf_counter()
                path = render_sequence(Path(tmp) / f"street{n}", get_preset(
                    "street", frames=n, width=args.width, height=args.height, supersample=1), seed=5)
                seq = open_sequence(path)
                print(f"synthetic street {n} frames {args.width}x{args.height} "
                      f"(rendered in {time.perf_counter() - t0:.0f} s, {0.6 * (n - 1):.0f} m)")
                o = run(seq, "orbslam3")
                print(line(o))
                c = run(seq, "colmap-rig", Path(tmp) / f"colmap{n}")
                print(line(c))
                ratio = c["wall_s"] / o["wall_s"]
                ratio_cpu = c["cpu_s"] / o["cpu_s"]
                print(f"  speed ratio colmap-rig / orbslam3 at {n} frames: {ratio:.1f}x wall, {ratio_cpu:.1f}x CPU")
                out["length"][n] = {"orbslam3": o, "colmap_rig": c, "ratio_wall": ratio, "ratio_cpu": ratio_cpu}
        a, b = out["length"][args.short], out["length"][args.long]
        print(f"ratio growth {args.short} -> {args.long} frames: {a['ratio_wall']:.1f}x -> {b['ratio_wall']:.1f}x wall, "
              f"{a['ratio_cpu']:.1f}x -> {b['ratio_cpu']:.1f}x CPU")
    print(f"benchmark took {time.perf_counter() - t_all:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
