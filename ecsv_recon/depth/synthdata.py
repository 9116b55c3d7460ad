"""Synthetic stereo pairs with exact GT disparity for pretraining the backbone.

Pairs are rendered with :mod:`ecsv_recon.synth`'s street and room scenes from random
viewpoints and random rigs (field of view, baseline), so disparities cover roughly
0.5-150 px at the render size. Pair ``i`` of split ``s`` with base seed ``b`` is a pure
function of ``(b, s, i)``: the same call gives the same pixels. Eight consecutive pairs
share one scene (building a scene is cheap, rendering dominates).

GT disparity is ``f * B / D`` of the left view's z-depth ``D``; 0 where the ray hits
nothing (sky), which training and evaluation ignore.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import depth_to_disparity, make_pose

VIEWS_PER_SCENE = 8
RENDER_SIZE = (384, 128)  # (W, H) of rendered pairs
SPLITS = {"train": 0, "val": 1}


@dataclass
class StereoSample:
    """One rectified pair: uint8 ``(H, W, 3)`` RGB images, ``(H, W)`` float32 left disparity
    (pixels, 0 = no GT), and the rig (focal length in pixels, baseline in metres)."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    focal: float
    baseline: float


def _rot(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


class SynthStereoSource:
    """Renders :class:`StereoSample` s on demand, caching them as ``.npz`` under ``cache``."""

    def __init__(self, seed: int = 0, split: str = "train", cache: Path | None = None,
                 size: tuple[int, int] = RENDER_SIZE, supersample: int = 2) -> None:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {list(SPLITS)}")
        self.seed = int(seed)
        self.split = split
        self.size = size
        self.supersample = supersample
        self.cache = Path(cache) / f"{split}_s{seed}_{size[0]}x{size[1]}" if cache is not None else None
        self._scene_id: int | None = None
        self._renderer = None
        self._kind = "street"

    def _scene(self, scene_id: int):
        from ..synth import Renderer, room_scene, street_scene

        if self._scene_id != scene_id:
            rng = np.random.default_rng([self.seed, SPLITS[self.split], scene_id, 7])
            self._kind = "street" if rng.random() < 0.7 else "room"
            scene = street_scene(60.0, rng) if self._kind == "street" else room_scene(rng)
            self._renderer = Renderer(scene)
            self._scene_id = scene_id
        return self._renderer, self._kind

    def __getitem__(self, index: int) -> StereoSample:
        if self.cache is not None:
            f = self.cache / f"{index:06d}.npz"
            if f.is_file():
                try:
                    z = np.load(f)
                    return StereoSample(z["left"], z["right"], z["disparity"].astype(np.float32),
                                        float(z["focal"]), float(z["baseline"]))
                except (OSError, ValueError, KeyError):
                    pass  # a torn file from an interrupted run: render again
        sample = self.render(index)
        if self.cache is not None:
            from ..io.atomic import atomic_path

            self.cache.mkdir(parents=True, exist_ok=True)
            with atomic_path(self.cache / f"{index:06d}.npz") as tmp:
                with open(tmp, "wb") as fh:
                    np.savez_compressed(fh, left=sample.left, right=sample.right,
                                        disparity=sample.disparity.astype(np.float16),
                                        focal=sample.focal, baseline=sample.baseline)
        return sample

    def render(self, index: int) -> StereoSample:
        """Render pair ``index`` (no cache)."""
        renderer, kind = self._scene(index // VIEWS_PER_SCENE)
        rng = np.random.default_rng([self.seed, SPLITS[self.split], index, 11])
        w, h = self.size
        hfov = np.deg2rad(rng.uniform(55.0, 95.0))
        f = w / 2 / np.tan(hfov / 2)
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        if kind == "street":
            baseline = rng.uniform(0.25, 0.9)
            pos = [rng.uniform(-2.0, 2.0), rng.uniform(-0.6, 0.4), rng.uniform(0.0, 45.0)]
            yaw = rng.uniform(-0.5, 0.5) + (np.pi if rng.random() < 0.15 else 0.0)
            R = _rot(yaw, rng.uniform(-0.12, 0.15), rng.uniform(-0.05, 0.05))
        else:
            baseline = rng.uniform(0.05, 0.35)
            ang, rad = rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 3.8)
            pos = [rad * np.sin(ang), rng.uniform(-0.5, 0.6), rad * np.cos(ang)]
            R = _rot(rng.uniform(0, 2 * np.pi), rng.uniform(-0.35, 0.35), rng.uniform(-0.08, 0.08))
        T_wc = make_pose(R, pos)
        T_lr = np.eye(4)
        T_lr[0, 3] = baseline  # right camera centre at +B along the left camera's x
        left, depth = renderer.cast(K, T_wc, w, h, self.supersample)
        right, _ = renderer.cast(K, T_wc @ T_lr, w, h, self.supersample)
        disp = depth_to_disparity(depth, f, baseline)
        return StereoSample(left, right, disp, float(f), float(baseline))
