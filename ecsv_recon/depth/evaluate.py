"""Zero-shot disparity evaluation of backbones on pairs with GT disparity.

Datasets (``../shared/data/stereo_pairs_gt_disparity``, see its SOURCE.md):
- ``kitti2015_000046``: KITTI 2015 training 000046_10, 1242x375 RGB, GT = uint16 PNG / 256,
  0 = invalid (semi-dense, 4.9-65.7 px). Evaluated at full size and at the project's
  working widths (640 and 384, prediction upsampled back to full size with disparity
  scaled by the width ratio, compared at the full-size GT pixels).
- ``middlebury2014Q_motorcycle``: Middlebury 2014 quarter size 741x497 RGB, GT = PFM
  with ``inf`` = unknown (all finite GT is <= 70 px, inside ``max_disparity`` = 192; pixels
  whose GT exceeds the evaluated backbone's ``max_disparity`` would be excluded and counted
  in ``beyond_max``). Evaluated at full quarter size on all pixels with GT and on
  non-occluded ones (``mask0nocc.png`` == 255).
- ``synthetic_val``: held-out synthetic pairs (split ``val``, indices from 1000 on, never
  used for training or model selection), 384x128.

Metrics: EPE (mean absolute disparity error, px at the GT's resolution), D1 (share with
error > 3 px and > 5 % of GT, the KITTI definition), bad1 (share with error > 1 px).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .train import disparity_errors

SYNTH_EVAL_OFFSET = 1000


def default_pairs_dir() -> Path:
    """``<repo>/../shared/data/stereo_pairs_gt_disparity``."""
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "stereo_pairs_gt_disparity"


def read_pfm(path: Path) -> np.ndarray:
    """Read a greyscale PFM into ``(H, W)`` float32, top row first (PFM stores bottom-up)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            header = fh.readline().strip()
            if header != b"Pf":
                raise InputError(f"not a greyscale PFM (header {header!r})", path)
            dims = fh.readline().split()
            w, h = int(dims[0]), int(dims[1])
            scale = float(fh.readline().strip())
            data = np.fromfile(fh, dtype="<f4" if scale < 0 else ">f4", count=w * h)
    except OSError as exc:
        raise InputError(f"cannot read PFM ({exc})", path) from exc
    if data.size != w * h:
        raise InputError("PFM file is truncated", path)
    return np.flipud(data.reshape(h, w)).astype(np.float32)


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("cannot read image", path)
    return img[..., ::-1].copy()


def load_gt_pairs(root: Path) -> list[dict]:
    """The two GT pairs as dicts ``name, left, right (uint8 RGB), gt (H, W) float32 px,
    valid (H, W) bool, masks: {name: (H, W) bool}``."""
    root = Path(root)
    out = []
    k = root / "KITTI_2015" / "training"
    if (k / "image_2" / "000046_10.png").is_file():
        raw = cv2.imread(str(k / "disp_occ_0" / "000046_10.png"), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError("cannot read GT disparity", k / "disp_occ_0" / "000046_10.png")
        gt = raw.astype(np.float32) / 256.0
        out.append({"name": "kitti2015_000046", "left": _read_rgb(k / "image_2" / "000046_10.png"),
                    "right": _read_rgb(k / "image_3" / "000046_10.png"), "gt": gt,
                    "masks": {"all": raw > 0}, "sizes": [None, 640, 384]})
    m = root / "MIDDLEBURY_2014" / "trainingQ" / "Motorcycle"
    if (m / "im0.png").is_file():
        gt = read_pfm(m / "disp0GT.pfm")
        valid = np.isfinite(gt) & (gt > 0)
        nocc_img = cv2.imread(str(m / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
        masks = {"all": valid}
        if nocc_img is not None:
            masks["nonocc"] = valid & (nocc_img == 255)
        out.append({"name": "middlebury2014Q_motorcycle", "left": _read_rgb(m / "im0.png"),
                    "right": _read_rgb(m / "im1.png"), "gt": np.where(valid, gt, 0).astype(np.float32),
                    "masks": masks, "sizes": [None]})
    if not out:
        raise InputError("no GT pairs found (expected KITTI_2015/ and MIDDLEBURY_2014/)", root)
    return out


def evaluate_pair(model, left: np.ndarray, right: np.ndarray, gt: np.ndarray, masks: dict[str, np.ndarray],
                  width: int | None = None) -> tuple[dict[str, dict], float]:
    """Predict at ``width`` (aspect kept; ``None`` = native) and score against full-size GT.

    Returns:
        ``{mask name: metrics}`` and the prediction time in seconds.
    """
    from . import predict_disparity

    h0, w0 = gt.shape
    size = None
    if width is not None:
        size = (int(width), int(round(h0 * width / w0)))
    t = time.perf_counter()
    d = predict_disparity(model, left, right, size)
    secs = time.perf_counter() - t
    if size is not None:
        d = cv2.resize(d, (w0, h0), interpolation=cv2.INTER_LINEAR) * (w0 / size[0])
    max_d = float(model.max_disparity) * (w0 / size[0] if size else 1.0)
    res = {}
    for name, m in masks.items():
        inside = m & (gt < max_d)
        r = disparity_errors(d, gt, inside)
        r["beyond_max"] = int((m & ~inside).sum())
        res[name] = r
    return res, secs


def evaluate_backbones(names: list[str], pairs_dir: Path, weights: Path | None = None,
                       synthetic: int = 24, device: str = "cpu") -> list[dict]:
    """Rows ``backbone, dataset, size, epe, d1, bad1, pixels, beyond_max, seconds`` for every
    backbone on the GT pairs (every size and mask) and ``synthetic`` held-out pairs."""
    from . import BACKBONES, load_backbone
    from .synthdata import SynthStereoSource

    pairs = load_gt_pairs(pairs_dir)
    src = SynthStereoSource(0, "val")
    synth = [src.render(i) for i in range(SYNTH_EVAL_OFFSET, SYNTH_EVAL_OFFSET + max(synthetic, 0))]
    rows = []
    for name in names:
        model = load_backbone(name, weights if BACKBONES.get(name) and BACKBONES[name].learned else None, device)
        for p in pairs:
            for width in p["sizes"]:
                res, secs = evaluate_pair(model, p["left"], p["right"], p["gt"], p["masks"], width)
                for mask, r in res.items():
                    w = width or p["gt"].shape[1]
                    h = int(round(p["gt"].shape[0] * w / p["gt"].shape[1]))
                    rows.append({"backbone": name, "dataset": f"{p['name']}/{mask}", "size": f"{w}x{h}",
                                 **r, "seconds": secs})
        if synthetic > 0:
            tot = {"epe": 0.0, "d1": 0.0, "bad1": 0.0, "pixels": 0, "beyond_max": 0}
            secs = 0.0
            for s in synth:
                valid = s.disparity > 0
                res, t = evaluate_pair(model, s.left, s.right, s.disparity, {"all": valid})
                r = res["all"]
                for k in ("epe", "d1", "bad1"):
                    tot[k] += r[k] * r["pixels"]
                tot["pixels"] += r["pixels"]
                tot["beyond_max"] += r["beyond_max"]
                secs += t
            n = max(tot["pixels"], 1)
            rows.append({"backbone": name, "dataset": f"synthetic_val/{synthetic}pairs", "size": "384x128",
                         "epe": tot["epe"] / n, "d1": tot["d1"] / n, "bad1": tot["bad1"] / n,
                         "pixels": tot["pixels"], "beyond_max": tot["beyond_max"], "seconds": secs / synthetic})
    return rows
