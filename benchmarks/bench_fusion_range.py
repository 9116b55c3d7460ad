"""The fusion's depth limit against the whole scene: ``fusion.scene_share`` 0 (the default, the
stereo error rule alone) and 0.75 (the limit floored at the depth of 3/4 of the final depth).

Synthetic clips with exact GT (rooms, streets, a 160x120 clip), 12 frames, no TTT, GT poses.
The mesh is scored against the GT mesh over every surface the cameras saw (GT depth to any
range, one point per 2 cm), not only within the limit, so the runs are comparable: F-score at
5 and 10 cm, and each row's ratio against scene_share 0 of the same run.

    .venv/bin/python benchmarks/bench_fusion_range.py [--frames 12] [--shares 0 0.75]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import open3d as o3d

from ecsv_recon.config import load_config
from ecsv_recon.fusion.evaluate import observed_gt_points, score_mesh
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.pipeline import RunDir, run_pipeline
from ecsv_recon.synth import get_preset, render_sequence

CLIPS = [("room", 640, 480, 0), ("room", 640, 480, 2), ("room", 320, 240, 1), ("street", 832, 256, 4),
         ("street", 416, 128, 3), ("tiny", 160, 120, 0)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--shares", type=float, nargs="+", default=[0.0, 0.75])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for preset, w, h, seed in CLIPS:
            clip = render_sequence(Path(tmp) / f"{preset}{w}_{seed}",
                                   get_preset(preset, frames=args.frames, width=w, height=h), seed=seed)
            seq = open_sequence(clip)
            gt_mesh = o3d.io.read_triangle_mesh(str(clip / "gt_mesh.ply"))
            gt_points = observed_gt_points((seq.gt_depth(i) for i in range(len(seq))), seq.gt_poses,
                                           seq.rig.K_left, 1e4, 0.02)
            run = Path(tmp) / f"run_{preset}{w}_{seed}"  # one folder: only consistency and later stages rerun
            base = None
            for share in args.shares:
                cfg = load_config(None, ["poses.backend=gt", "ttt.enabled=false", "export.report=false",
                                         f"fusion.scene_share={share}"])
                run_pipeline(clip, run, cfg)
                limit = RunDir(run).read_record("fusion").summary["params"]["depth_max"]
                mesh = o3d.io.read_triangle_mesh(str(run / "mesh.ply"))
                f5, f10 = (score_mesh(mesh, gt_mesh, gt_points, tau).fscore for tau in (0.05, 0.10))
                base = base or (f5, f10)
                print(f"{preset} {w}x{h} seed {seed}  scene_share {share:4.2f}  depth limit {limit:6.2f} m  "
                      f"F@5cm {f5:.3f} ({f5 / max(base[0], 1e-9):.2f}x)  F@10cm {f10:.3f} ({f10 / max(base[1], 1e-9):.2f}x)",
                      flush=True)


if __name__ == "__main__":
    main()
