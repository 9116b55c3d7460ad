"""Make the bundled example: the first 20 frames of the shared KITTI 06 clip at half size.

Usage: python scripts/make_example.py [../shared/data/kitti_odom_06_f000-050] [examples/kitti06_f000-019]
Writes the plain layout (image_l/ image_r/ calib.txt poses.txt times.txt) with the
projection matrices scaled for the new size (pixel-centre convention).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from ecsv_recon.io.images import read_image, write_image
from ecsv_recon.traj.io import write_kitti_poses
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.io.atomic import atomic_write_text

FRAMES = 20
SCALE = 0.5


def main(src: Path, dst: Path) -> None:
    seq = open_sequence(src)
    w, h = round(seq.rig.width * SCALE), round(seq.rig.height * SCALE)
    rig = seq.rig.scaled(w, h)
    for side, paths in (("image_l", seq.source.left_paths), ("image_r", seq.source.right_paths)):
        for i, p in enumerate(paths[:FRAMES]):
            img = cv2.resize(read_image(p), (w, h), interpolation=cv2.INTER_AREA)
            write_image(dst / side / f"{i:06d}.png", img)
    P0 = np.hstack([rig.K_left, np.zeros((3, 1))])
    P1 = np.hstack([rig.K_right, (rig.K_right @ rig.T_rl[:3, 3]).reshape(3, 1)])
    atomic_write_text(dst / "calib.txt", "\n".join(" ".join(f"{v:.12e}" for v in P.reshape(-1)) for P in (P0, P1)) + "\n")
    write_kitti_poses(dst / "poses.txt", seq.gt_poses[:FRAMES])
    atomic_write_text(dst / "times.txt", "".join(f"{t:.6e}\n" for t in seq.timestamps[:FRAMES]))


if __name__ == "__main__":
    args = sys.argv[1:]
    main(Path(args[0] if args else "../shared/data/kitti_odom_06_f000-050"),
         Path(args[1] if len(args) > 1 else "examples/kitti06_f000-019"))
