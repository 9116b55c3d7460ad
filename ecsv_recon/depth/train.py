"""Pretraining of the compact backbone on synthetic stereo pairs (supervised disparity).

:func:`train_backbone` is what ``ecsv-recon train-backbone`` runs. The data are pairs from
:class:`~ecsv_recon.depth.synthdata.SynthStereoSource` (split ``train``; the held-out
``val`` split is disjoint by construction). No real image is used unless ``real_dir`` is
given, and never the two GT pairs; ``real_dir`` (compact-sgbm's shipped weights: the KITTI
clip's frames) adds a self-supervised photometric term on real unlabelled pairs, so such
weights are not zero-shot on those frames.

Per step: a batch of random crops with random scale, photometric augmentation and grey
conversion (KITTI odometry is grey), loss = smooth-L1 of the final disparity + 0.5 *
smooth-L1 of the soft-argmin disparity before refinement, over pixels with GT (sky and
disparities beyond ``max_disparity`` are ignored); optionally plus ``photo_weight`` times a
self-supervised SSIM + L1 right-to-left warping term. compact-sgbm: smooth-L1 of the
final disparity only, plus optionally ``corr_weight`` * mean |d - d0| and, with
``real_dir``, ``real_weight`` * the warping term on ``real_batch`` real crops plus
``real_smooth_weight`` * the edge-aware smoothness of their correction ``d - d0``. Adam with
warm-up and cosine decay.

Deterministic for a seed; a checkpoint (``OUT.ckpt``) every ``ckpt_every`` steps lets an
interrupted run resume; the weights with the best validation EPE are written to ``OUT``
(float16) with ``OUT`` ``.json`` beside it (command, steps, seed, metrics).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..io.atomic import atomic_path, atomic_write_text
from ..progress import NullProgress, Progress
from . import save_weights
from .compact import CompactConfig, CompactStereoNet, edge_weighted_gradients, warp_right_to_left
from .synthdata import StereoSample, SynthStereoSource


@dataclass
class TrainConfig:
    """Training hyper-parameters (all recorded in the output JSON)."""

    steps: int = 1000
    seed: int = 0
    batch: int = 4
    crop: tuple[int, int] = (256, 96)  # (W, H)
    lr: float = 1e-3
    lr_min: float = 2e-5
    warmup: int = 100
    pairs: int = 160  # distinct training pairs (rendered progressively, one per step)
    initial_pairs: int = 48
    val_pairs: int = 16
    val_every: int = 100
    ckpt_every: int = 100
    coarse_weight: float = 0.5
    photo_weight: float = 0.0
    grey_prob: float = 0.5
    num_threads: int | None = 1
    arch: str = "compact"  # "compact" or "compact-sgbm" (SGBM + learned refinement)
    refine: dict = field(default_factory=dict)  # compact-sgbm: RefineConfig overrides, e.g. {"gate": "valid"}
    upsample: str = "bilinear"  # compact: CompactConfig.upsample, "bilinear" or "convex"
    # Self-supervised term on real unlabelled rectified pairs (folder with image_l/ and image_r/,
    # e.g. KITTI odometry frames; never pairs with GT): real_weight * photometric loss of
    # real_batch random crops per step, at a random scale real_scale of the full frame.
    real_dir: str | None = None
    real_weight: float = 0.0
    real_batch: int = 2
    real_scale: tuple[float, float] = (0.3, 1.0)
    # compact-sgbm: corr_weight * mean |d - d0| (px) on every batch, a prior to stay at SGBM
    # unless the evidence is strong.
    corr_weight: float = 0.0
    # compact-sgbm: real_smooth_weight * edge-aware smoothness of the correction d - d0 (px per
    # pixel) on the real batch, against the photometric term fitting image noise.
    real_smooth_weight: float = 0.0
    command: str = ""
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- augmentation


def augment(sample: StereoSample, crop: tuple[int, int], rng: np.random.Generator, grey_prob: float = 0.5):
    """Random scale, crop and photometric changes of one pair.

    Returns:
        left, right ``(3, h, w)`` float32 in [0, 1] and disparity ``(1, h, w)`` float32
        (pixels of the augmented image; 0 = no GT).
    """
    cw, ch = crop
    h0, w0 = sample.left.shape[:2]
    smin = max(cw / w0, ch / h0) * 1.001
    sx = rng.uniform(max(0.76, smin), 1.2)
    sy = max(sx * rng.uniform(0.95, 1.05), ch / h0 * 1.001)
    w1, h1 = int(round(w0 * sx)), int(round(h0 * sy))
    w1, h1 = max(w1, cw), max(h1, ch)
    interp = cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR
    left = cv2.resize(sample.left, (w1, h1), interpolation=interp)
    right = cv2.resize(sample.right, (w1, h1), interpolation=interp)
    disp = cv2.resize(sample.disparity, (w1, h1), interpolation=cv2.INTER_NEAREST) * (w1 / w0)
    x0 = int(rng.integers(0, w1 - cw + 1))
    y0 = int(rng.integers(0, h1 - ch + 1))
    sl = np.s_[y0:y0 + ch, x0:x0 + cw]
    l = left[sl].astype(np.float32) / 255.0
    r = right[sl].astype(np.float32) / 255.0
    d = disp[sl].astype(np.float32)
    grey = rng.random() < grey_prob
    # photometric: shared gamma / contrast / brightness, slight per-view differences
    gamma = rng.uniform(0.75, 1.3)
    contrast = rng.uniform(0.6, 1.3)
    bright = rng.uniform(-0.15, 0.15)
    colour = rng.uniform(0.85, 1.15, 3).astype(np.float32)
    out = []
    for img in (l, r):
        img = img * (colour * rng.uniform(0.95, 1.05, 3).astype(np.float32))
        if grey:
            img = np.repeat((0.299 * img[..., :1] + 0.587 * img[..., 1:2] + 0.114 * img[..., 2:]), 3, axis=2)
        img = np.clip(img, 0, 1) ** (gamma * rng.uniform(0.97, 1.03))
        img = (img - 0.5) * contrast + 0.5 + bright + rng.uniform(-0.02, 0.02)
        if rng.random() < 0.25:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0))
        sigma = rng.uniform(0.0, 0.03)
        img = img + rng.normal(0, sigma, img.shape).astype(np.float32)
        out.append(np.clip(img, 0, 1).transpose(2, 0, 1).astype(np.float32))
    return out[0], out[1], d[None]


# ----------------------------------------------------------------------------- losses


def _ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM with 3x3 mean windows, ``(B, C, H, W)``."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    mx, my = F.avg_pool2d(x, 3, 1, 1), F.avg_pool2d(y, 3, 1, 1)
    sx = F.avg_pool2d(x * x, 3, 1, 1) - mx * mx
    sy = F.avg_pool2d(y * y, 3, 1, 1) - my * my
    sxy = F.avg_pool2d(x * y, 3, 1, 1) - mx * my
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2))


def photometric_loss(left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Self-supervised ``0.85 * (1 - SSIM) / 2 + 0.15 * L1`` between ``left`` and ``right``
    warped into the left view with ``disparity``, over pixels that land inside the right image."""
    warped, inside = warp_right_to_left(right, disparity)
    e = 0.85 * (1 - _ssim(warped, left)).clamp(0, 2) / 2 + 0.15 * (warped - left).abs()
    e = e.mean(1, keepdim=True)
    return (e * inside).sum() / inside.sum().clamp_min(1.0)


def edge_aware_smoothness(field: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Mean of ``|d field / dx| exp(-|d I / dx|) + |d field / dy| exp(-|d I / dy|)`` for a
    ``(B, 1, H, W)`` field (px) and its ``(B, 3, H, W)`` image in [0, 1] (first differences,
    image gradient = mean over channels, scaled by 10)."""
    wx, wy = edge_weighted_gradients(field, image, 10.0)
    return wx.mean() + wy.mean()


def supervised_loss(pred: torch.Tensor, gt: torch.Tensor, max_disparity: float) -> torch.Tensor:
    """Smooth-L1 (beta 1 px) over pixels with ``0 < gt < max_disparity``."""
    valid = (gt > 0) & (gt < max_disparity)
    if not valid.any():
        return pred.sum() * 0.0
    return F.smooth_l1_loss(pred[valid], gt[valid], beta=1.0)


def disparity_errors(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """EPE (mean absolute error, px) and D1 (share with error > 3 px and > 5 % of GT) over
    ``valid``, plus the share with error > 1 px."""
    e = np.abs(pred[valid] - gt[valid])
    if e.size == 0:
        return {"epe": float("nan"), "d1": float("nan"), "bad1": float("nan"), "pixels": 0}
    d1 = (e > 3.0) & (e > 0.05 * gt[valid])
    return {"epe": float(e.mean()), "d1": float(d1.mean()), "bad1": float((e > 1.0).mean()), "pixels": int(e.size)}


def evaluate_synthetic(model: torch.nn.Module, source: SynthStereoSource, indices) -> dict[str, float]:
    """EPE / D1 of ``model`` on pairs of ``source`` at their rendered size (GT < max_disparity)."""
    from . import image_to_tensor

    errs, d1s, n = 0.0, 0.0, 0
    with torch.no_grad():
        for i in indices:
            s = source[i]
            d = model(image_to_tensor(s.left), image_to_tensor(s.right))[0, 0].numpy()
            valid = (s.disparity > 0) & (s.disparity < model.max_disparity)
            m = disparity_errors(d, s.disparity, valid)
            errs += m["epe"] * m["pixels"]
            d1s += m["d1"] * m["pixels"]
            n += m["pixels"]
    return {"epe": errs / max(n, 1), "d1": d1s / max(n, 1)}


# ----------------------------------------------------------------------------- training


def _lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (0.1 + 0.9 * step / cfg.warmup)
    t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * min(t, 1.0)))


def train_backbone(out: Path, cfg: TrainConfig, data_dir: Path | None = None,
                   progress: Progress | None = None) -> dict:
    """Train :class:`CompactStereoNet` from scratch (or resume ``out.ckpt``) and write the
    best-validation weights to ``out`` with a JSON record ``out.with_suffix('.json')``.

    Args:
        out: weights file to write (``.pt``).
        cfg: hyper-parameters; ``cfg.seed`` fixes initialisation, data and sampling.
        data_dir: where rendered pairs are cached (default: ``out``'s folder /
            ``backbone_data``); reusing it skips rendering.
    Returns:
        The JSON record (also written).
    """
    progress = progress or NullProgress()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    data_dir = Path(data_dir) if data_dir is not None else out.parent / "backbone_data"
    ckpt_path = out.with_name(out.name + ".ckpt")
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    model = _new_model(cfg.arch, cfg.refine, cfg.upsample)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng([cfg.seed, 12345])
    start, best, history = _resume(ckpt_path, cfg, model, opt, rng, progress)
    train_src, val_src = _data_sources(cfg, data_dir, start)
    real = load_real_pairs(Path(cfg.real_dir)) if cfg.real_dir and cfg.real_weight > 0 else None
    val_idx = list(range(cfg.val_pairs))
    progress.start("train-backbone", total=cfg.steps)
    if start:
        progress.advance(start)
    t0 = time.perf_counter()
    model.train()
    run_loss = None
    for step in range(start, cfg.steps):
        left, right, gt = _sample_batch(train_src, cfg, step, rng)
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, cfg)
        loss = _batch_loss(model, cfg, left, right, gt)
        if real is not None:
            rl, rr = _sample_real_batch(real, cfg, rng)
            rpred, rd0 = _forward_sgbm_init(model, rl, rr)
            loss = loss + cfg.real_weight * photometric_loss(rl, rr, rpred)
            if cfg.corr_weight > 0 and rd0 is not None:
                loss = loss + cfg.corr_weight * (rpred - rd0).abs().mean()
            if cfg.real_smooth_weight > 0 and rd0 is not None:
                loss = loss + cfg.real_smooth_weight * edge_aware_smoothness(rpred - rd0, rl)
        lv = _optimiser_step(model, opt, loss, step, progress)
        if lv is not None:
            run_loss = lv if run_loss is None else 0.98 * run_loss + 0.02 * lv
        done = step + 1
        metrics = {"loss": float(run_loss or float("nan")), "lr": _lr_at(step, cfg)}
        if done % cfg.val_every == 0 or done == cfg.steps:
            val = _validate(model, val_src, val_idx)
            history.append({"step": done, "loss": metrics["loss"], "val_epe": val["epe"], "val_d1": val["d1"],
                            "elapsed_s": time.perf_counter() - t0})
            metrics["val_epe"] = val["epe"]
            if val["epe"] < best:
                best = val["epe"]
                _write_best(out, model, _record(cfg, done, best, history))
        if done % cfg.ckpt_every == 0 or done == cfg.steps:
            _save_checkpoint(ckpt_path, model, opt, rng, done, best, history, cfg)
        progress.advance(1, **metrics)
    progress.end()
    record = _record(cfg, cfg.steps, best, history)
    if out.is_file():
        atomic_write_text(out.with_suffix(".json"), json.dumps(record, indent=2) + "\n")
    return record


def _new_model(arch: str, refine: dict | None = None, upsample: str = "bilinear") -> torch.nn.Module:
    """A freshly initialised network of ``arch`` (``compact`` with ``upsample``, or ``compact-sgbm``
    with :class:`~ecsv_recon.depth.refine.RefineConfig` overrides ``refine``; anything else is a
    :class:`~ecsv_recon.errors.UserError`); initialisation draws from torch's global RNG."""
    from ..errors import UserError

    if arch == "compact":
        if refine:
            raise UserError("refinement options (--gate) apply to compact-sgbm only")
        try:
            return CompactStereoNet(CompactConfig(upsample=upsample))
        except ValueError as exc:
            raise UserError(f"bad --upsample: {exc}") from exc
    if upsample != "bilinear":
        raise UserError("--upsample applies to the compact backbone only")
    if arch == "compact-sgbm":
        from .refine import RefineConfig, SGBMRefineNet

        try:
            return SGBMRefineNet(RefineConfig(**(refine or {})))
        except (TypeError, ValueError) as exc:
            raise UserError(f"bad compact-sgbm option: {exc}") from exc

    raise UserError(f"train-backbone trains 'compact' or 'compact-sgbm', not '{arch}'")


def _resume(ckpt_path: Path, cfg: TrainConfig, model: torch.nn.Module, opt: torch.optim.Optimizer,
            rng: np.random.Generator, progress: Progress) -> tuple[int, float, list]:
    """Load model, optimiser and ``rng`` state from ``ckpt_path`` when it is a checkpoint of the
    same arch and seed that this run can continue (shorter, or the same length); warns otherwise.

    Returns:
        ``(steps done, best validation EPE (px), history)``; ``(0, inf, [])`` when starting afresh.
    """
    if not ckpt_path.is_file():
        return 0, float("inf"), []
    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    c = ck["config"]
    if not (c.get("arch", "compact") == cfg.arch and c["seed"] == cfg.seed and c.get("refine", {}) == cfg.refine
            and c.get("upsample", "bilinear") == cfg.upsample
            and (ck["step"] < cfg.steps or c["steps"] == cfg.steps)):
        progress.warn(f"{ckpt_path}: checkpoint is for another seed, architecture or a longer run; starting afresh")
        return 0, float("inf"), []
    if c["steps"] != cfg.steps:
        progress.warn(f"{ckpt_path}: resuming a {c['steps']}-step run as a {cfg.steps}-step run "
                      "(the learning-rate schedule changes from here on)")
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optim"])
    rng.bit_generator.state = ck["rng"]
    return ck["step"], ck["best"], ck["history"]


def _data_sources(cfg: TrainConfig, data_dir: Path, start: int) -> tuple[SynthStereoSource, SynthStereoSource]:
    """The ``train`` and ``val`` sources of ``cfg.seed`` cached in ``data_dir``; renders the training
    pairs a run at step ``start`` already samples from (cached after the first run)."""
    train_src = SynthStereoSource(cfg.seed, "train", data_dir)
    val_src = SynthStereoSource(cfg.seed, "val", data_dir)
    for i in range(min(cfg.pairs, cfg.initial_pairs + start)):
        train_src[i]  # make sure the pool exists on disk (cached after the first run)
    return train_src, val_src


def _sample_batch(train_src: SynthStereoSource, cfg: TrainConfig, step: int,
                  rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``cfg.batch`` augmented crops of pairs drawn from the pool grown by ``step``.

    Returns:
        left, right ``(B, 3, h, w)`` float32 in [0, 1], GT disparity ``(B, 1, h, w)`` (px of
        the crop, 0 = none), with ``(w, h) = cfg.crop``.
    """
    pool = min(cfg.pairs, cfg.initial_pairs + step + 1)
    idx = rng.integers(0, pool, cfg.batch)
    ls, rs, ds = zip(*[augment(train_src[int(i)], cfg.crop, rng, cfg.grey_prob) for i in idx])
    return tuple(torch.from_numpy(np.stack(a)) for a in (ls, rs, ds))


def load_real_pairs(folder: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rectified unlabelled pairs ``folder/image_l/*.png`` + ``folder/image_r/`` (same names),
    as uint8 ``(H, W)`` grey or ``(H, W, 3)`` RGB arrays; :class:`~ecsv_recon.errors.InputError`
    when there are none or one cannot be read."""
    from ..errors import InputError

    names = sorted(p.name for p in (folder / "image_l").glob("*.png"))
    if not names:
        raise InputError("no image_l/*.png pairs for the self-supervised term", folder)
    out = []
    for n in names:
        pair = []
        for side in ("image_l", "image_r"):
            img = cv2.imread(str(folder / side / n), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError("cannot read image", folder / side / n)
            pair.append(img[..., ::-1].copy() if img.ndim == 3 else img)
        out.append((pair[0], pair[1]))
    return out


def _sample_real_batch(real: list[tuple[np.ndarray, np.ndarray]], cfg: TrainConfig,
                       rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``cfg.real_batch`` random crops (size ``cfg.crop``) of real pairs resized to a random
    share ``cfg.real_scale`` of their width, mild shared photometric change; ``(B, 3, h, w)``
    float32 in [0, 1] each."""
    cw, ch = cfg.crop
    ls, rs = [], []
    for _ in range(cfg.real_batch):
        lft, rgt = real[int(rng.integers(0, len(real)))]
        h0, w0 = lft.shape[:2]
        s = rng.uniform(max(cfg.real_scale[0], cw / w0 * 1.001, ch / h0 * 1.001), max(cfg.real_scale[1], cw / w0 * 1.001))
        w1, h1 = max(round(w0 * s), cw), max(round(h0 * s), ch)
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        x0, y0 = int(rng.integers(0, w1 - cw + 1)), int(rng.integers(0, h1 - ch + 1))
        gamma, contrast = rng.uniform(0.8, 1.25), rng.uniform(0.8, 1.2)
        for img, acc in ((lft, ls), (rgt, rs)):
            a = cv2.resize(img, (w1, h1), interpolation=interp)[y0:y0 + ch, x0:x0 + cw].astype(np.float32) / 255.0
            a = np.repeat(a[..., None], 3, axis=2) if a.ndim == 2 else a
            a = np.clip((a ** gamma - 0.5) * contrast + 0.5, 0, 1)
            acc.append(a.transpose(2, 0, 1).astype(np.float32))
    return torch.from_numpy(np.stack(ls)), torch.from_numpy(np.stack(rs))


def _forward_sgbm_init(model: torch.nn.Module, left: torch.Tensor,
                       right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Prediction ``(B, 1, h, w)`` px and, for compact-sgbm, SGBM's ``d0`` (else None)."""
    if hasattr(model, "forward_with_init"):
        return model.forward_with_init(left, right)
    return model(left, right), None


def _batch_loss(model: torch.nn.Module, cfg: TrainConfig, left: torch.Tensor, right: torch.Tensor,
                gt: torch.Tensor) -> torch.Tensor:
    """Scalar training loss of one batch (``(B, C, h, w)`` tensors, see :func:`_sample_batch`):
    supervised final (+ ``coarse_weight`` * coarse for ``compact``) + ``photo_weight`` * photometric."""
    if cfg.arch == "compact":
        pred, coarse = model.forward_with_coarse(left, right)
        loss = supervised_loss(pred, gt, model.max_disparity) + cfg.coarse_weight * supervised_loss(coarse, gt, model.max_disparity)
    else:  # compact-sgbm: the SGBM initialisation has no parameters, only the final output is supervised
        pred, d0 = model.forward_with_init(left, right)
        loss = supervised_loss(pred, gt, model.max_disparity)
        if cfg.corr_weight > 0:
            loss = loss + cfg.corr_weight * (pred - d0).abs().mean()
    if cfg.photo_weight > 0:
        loss = loss + cfg.photo_weight * photometric_loss(left, right, pred)
    return loss


def _optimiser_step(model: torch.nn.Module, opt: torch.optim.Optimizer, loss: torch.Tensor, step: int,
                    progress: Progress) -> float | None:
    """Backpropagate ``loss`` and take an Adam step (gradient norm clipped to 5); returns the
    loss value, or None (step skipped, with a warning) when it is not finite."""
    if not torch.isfinite(loss):
        progress.warn(f"step {step}: non-finite loss, step skipped")
        opt.zero_grad(set_to_none=True)
        return None
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()
    return float(loss.detach())


def _validate(model: torch.nn.Module, val_src: SynthStereoSource, val_idx: list[int]) -> dict[str, float]:
    """:func:`evaluate_synthetic` in eval mode; leaves ``model`` in train mode."""
    model.eval()
    val = evaluate_synthetic(model, val_src, val_idx)
    model.train()
    return val


def _write_best(out: Path, model: torch.nn.Module, record: dict) -> None:
    """Weights (float16) to ``out`` and ``record`` to ``out`` ``.json``, atomically."""
    save_weights(model, out, meta=record)
    atomic_write_text(out.with_suffix(".json"), json.dumps(record, indent=2) + "\n")


def _save_checkpoint(ckpt_path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, rng: np.random.Generator,
                     done: int, best: float, history: list, cfg: TrainConfig) -> None:
    """Everything :func:`_resume` needs to continue after ``done`` steps, atomically."""
    with atomic_path(ckpt_path) as tmp:
        torch.save({"model": model.state_dict(), "optim": opt.state_dict(), "rng": rng.bit_generator.state,
                    "step": done, "best": best, "history": history, "config": asdict(cfg)}, tmp)


def _record(cfg: TrainConfig, step: int, best: float, history: list) -> dict:
    best_step = min(history, key=lambda h: h["val_epe"])["step"] if history else None
    return {
        "command": cfg.command,
        "arch": cfg.arch,
        "seed": cfg.seed,
        "steps": cfg.steps,
        "steps_done": step,
        "best_step": best_step,
        "val_epe_px": best,
        "val_pairs": cfg.val_pairs,
        "config": {k: v for k, v in asdict(cfg).items() if k not in ("command",)},
        "history": history,
    }
