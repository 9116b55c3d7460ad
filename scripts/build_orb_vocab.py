#!/usr/bin/env python
"""Build the ORB vocabulary shipped in ``ecsv_recon/data/orb_vocab.txt.gz``.

Training images are synthetic renders from :mod:`ecsv_recon.synth` (street and room
scenes over several seeds: license-clean, unlike KITTI). ORB descriptors come from
``cv2.ORB`` with ORB-SLAM3's pyramid settings (8 levels, factor 1.2); the tree is
hierarchical k-means with bit-majority centres (:func:`ecsv_recon.poses.vocab.build_vocabulary`).
Deterministic for a given ``--seed``.

    .venv/bin/python scripts/build_orb_vocab.py            # k=10, L=4 -> ecsv_recon/data/orb_vocab.txt.gz
    .venv/bin/python scripts/build_orb_vocab.py --images DIR -o my_vocab.txt   # from your own images
"""

from __future__ import annotations

import argparse
import gzip
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ecsv_recon.io.atomic import atomic_write_bytes  # noqa: E402
from ecsv_recon.poses.vocab import SHIPPED_VOCAB, build_vocabulary  # noqa: E402


def synthetic_images(seeds: int, per_seed: int) -> list[np.ndarray]:
    """Grey renders: street (drive) and room (orbit) presets at a few sizes."""
    from ecsv_recon.synth import Renderer, camera_path, get_preset, preset_rig, room_scene, street_scene

    images = []
    for seed in range(seeds):
        for name, w, h in (("street", 640, 240), ("room", 480, 360)):
            preset = get_preset(name, frames=per_seed * 4, width=w, height=h, supersample=1)
            rng = np.random.default_rng(1000 + seed)
            poses = camera_path(preset, rng)
            scene = street_scene(float(poses[-1][2, 3]), rng) if preset.scene == "street" else room_scene(rng)
            renderer = Renderer(scene)
            rig = preset_rig(preset)
            for T in poses[:: 4]:
                rgb, _ = renderer.cast(rig.K_left, T, rig.width, rig.height, 1)
                images.append(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    return images


def folder_images(folder: Path) -> list[np.ndarray]:
    paths = sorted(p for p in folder.rglob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--out", type=Path, default=SHIPPED_VOCAB, help="output (.txt or .txt.gz)")
    ap.add_argument("--images", type=Path, help="train on the images in this folder instead of renders")
    ap.add_argument("-k", type=int, default=10, help="branching factor")
    ap.add_argument("-L", type=int, default=4, help="levels (<= 5)")
    ap.add_argument("--seeds", type=int, default=6, help="synthetic scenes per preset")
    ap.add_argument("--per-seed", type=int, default=10, help="images per scene")
    ap.add_argument("--features", type=int, default=1500, help="ORB features per image")
    ap.add_argument("--seed", type=int, default=0, help="k-means seed")
    args = ap.parse_args()

    t0 = time.perf_counter()
    images = folder_images(args.images) if args.images else synthetic_images(args.seeds, args.per_seed)
    orb = cv2.ORB_create(nfeatures=args.features, scaleFactor=1.2, nlevels=8, fastThreshold=7)
    descs = []
    for img in images:
        _, d = orb.detectAndCompute(img, None)
        if d is not None:
            descs.append(d)
    t1 = time.perf_counter()
    tree = build_vocabulary(descs, k=args.k, L=args.L, seed=args.seed)
    t2 = time.perf_counter()
    text = tree.to_text().encode()
    data = gzip.compress(text, compresslevel=9, mtime=0) if args.out.suffix == ".gz" else text
    atomic_write_bytes(args.out, data)
    n_desc = sum(len(d) for d in descs)
    print(f"{len(images)} images, {n_desc} descriptors ({t1 - t0:.1f} s); k={tree.k} L={tree.L}: "
          f"{len(tree.parents)} nodes, {tree.n_words} words ({t2 - t1:.1f} s); "
          f"wrote {args.out} ({len(data) / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
