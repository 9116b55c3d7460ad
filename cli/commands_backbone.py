"""Commands of the stereo backbone (training, zero-shot evaluation)."""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from . import interrupt
from .main import app


class _LogProgress:
    """Progress as log lines (one every ``every`` items and whenever validation metrics come)."""

    def __init__(self, every: int = 25) -> None:
        self.every = every
        self.stage = ""
        self.total: int | None = None
        self.done = 0
        self.t0 = time.perf_counter()

    def start(self, stage: str, total: int | None = None) -> None:
        self.stage, self.total, self.done, self.t0 = stage, total, 0, time.perf_counter()
        interrupt.note_start(stage, total)

    def advance(self, n: int = 1, **metrics: float) -> None:
        self.done += n
        interrupt.note_advance(n, **metrics)
        if metrics and (self.done % self.every == 0 or "val_epe" in metrics or self.done == self.total):
            m = " ".join(f"{k}={v:.4g}" for k, v in metrics.items())
            typer.echo(f"[{self.stage}] {self.done}/{self.total} {m} ({time.perf_counter() - self.t0:.0f} s)")
            sys.stdout.flush()

    def end(self) -> None:
        interrupt.note_end()
        typer.echo(f"[{self.stage}] done in {time.perf_counter() - self.t0:.0f} s")

    def warn(self, message: str) -> None:
        typer.echo(f"warning: {message}", err=True)


@app.command("train-backbone")
def train_backbone_cmd(
    out: Path = typer.Argument(..., help="Weights file to write (.pt); a .json record and a .pt.ckpt checkpoint go beside it."),
    steps: int = typer.Option(1000, help="Optimiser steps (batches)."),
    seed: int = typer.Option(0, help="Seed for initialisation, synthetic data and sampling."),
    data: Optional[Path] = typer.Option(None, "--data", help="Cache folder for rendered training pairs (default: OUT's folder/backbone_data)."),
    batch: int = typer.Option(4, help="Pairs per step (random 256x96 crops)."),
    pairs: int = typer.Option(160, help="Distinct synthetic training pairs (rendered progressively)."),
    photo_weight: float = typer.Option(0.0, help="Weight of the self-supervised SSIM+L1 warping term (0 = off)."),
    threads: int = typer.Option(1, help="torch CPU threads (1 is fastest on a shared, oversubscribed machine)."),
    backbone: str = typer.Option("compact", "--backbone", help="Learned backbone to train: compact or compact-sgbm."),
    real: Path | None = typer.Option(None, "--real", help="Folder of real UNLABELLED rectified pairs (image_l/, image_r/, e.g. KITTI odometry frames) for a self-supervised photometric term; never pairs with GT."),
    real_weight: float = typer.Option(1.0, help="Weight of the photometric term on --real pairs."),
    real_smooth_weight: float = typer.Option(0.0, help="compact-sgbm only: weight of the edge-aware smoothness of the correction on --real pairs."),
    corr_weight: float = typer.Option(0.0, help="compact-sgbm only: weight of the mean |correction| (px) penalty, a prior to stay at SGBM."),
    gate: str | None = typer.Option(None, "--gate", help="compact-sgbm only: where the correction acts, 'none' (everywhere) or 'valid' (only where SGBM matched). Default: the architecture's default."),
    upsample: str = typer.Option("bilinear", "--upsample", help="compact only: how the quarter-resolution disparity is upsampled, 'bilinear' or 'convex' (learned weights)."),
) -> None:
    """Pretrain the compact (or compact-sgbm) stereo backbone on synthetic street/room pairs (reproduces the shipped weights).

    Resumes from OUT.pt.ckpt when it exists for the same seed and steps.
    """
    from ecsv_recon.depth.train import TrainConfig, train_backbone
    from ecsv_recon.errors import UserError

    if steps < 1 or batch < 1 or pairs < 1 or threads < 1:
        raise UserError("--steps, --batch, --pairs and --threads must be at least 1")
    negative = [n for n, v in (("--photo-weight", photo_weight), ("--real-weight", real_weight),
                               ("--real-smooth-weight", real_smooth_weight), ("--corr-weight", corr_weight)) if v < 0]
    if negative:
        raise UserError(f"{negative[0]} must be >= 0 (a loss weight)")
    if out.suffix != ".pt":
        raise UserError(f"{out}: the weights file must end in .pt (its .json and .pt.ckpt go beside it)")
    if not out.parent.is_dir():
        raise UserError(f"{out.parent}: the output folder does not exist")
    cmd = "ecsv-recon " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    refine = {"gate": gate} if gate is not None else {}
    cfg = TrainConfig(steps=steps, seed=seed, batch=batch, pairs=pairs, photo_weight=photo_weight,
                      num_threads=threads, arch=backbone, refine=refine, command=cmd,
                      real_dir=str(real) if real is not None else None, real_weight=real_weight if real is not None else 0.0,
                      corr_weight=corr_weight, real_smooth_weight=real_smooth_weight, upsample=upsample)
    rec = train_backbone(out, cfg, data, progress=_LogProgress())
    typer.echo(f"wrote {out} (best val EPE {rec['val_epe_px']:.3f} px at step {rec['best_step']})")


@app.command("eval-backbone")
def eval_backbone_cmd(
    backbone: list[str] = typer.Option(["compact", "sgbm"], "--backbone", help="Backbones to compare (repeatable): compact, compact-sgbm, psmnet, sgbm."),
    weights: Optional[Path] = typer.Option(None, help="Weights for a learned backbone (default: the shipped ones)."),
    pairs_dir: Optional[Path] = typer.Option(None, "--pairs", help="Folder with the GT pairs (default: ../shared/data/stereo_pairs_gt_disparity)."),
    synthetic: int = typer.Option(24, help="Held-out synthetic pairs to add (0 = none)."),
    device: str = typer.Option("cpu", help="torch device."),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON."),
) -> None:
    """Zero-shot disparity quality (EPE, D1) on the KITTI 2015 / Middlebury GT pairs and synthetic held-out pairs."""
    from ecsv_recon.depth.evaluate import default_pairs_dir, evaluate_backbones

    rows = evaluate_backbones(backbone, pairs_dir or default_pairs_dir(), weights=weights,
                              synthetic=synthetic, device=device)
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    typer.echo(f"{'backbone':10s} {'dataset':36s} {'size':>9s} {'EPE px':>8s} {'D1 %':>7s} {'>1px %':>7s} {'time s':>7s}")
    for r in rows:
        typer.echo(f"{r['backbone']:10s} {r['dataset']:36s} {r['size']:>9s} {r['epe']:8.3f} {100 * r['d1']:7.2f} "
                   f"{100 * r['bad1']:7.2f} {r['seconds']:7.2f}")
