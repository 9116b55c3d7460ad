"""Commands of the depth stage: ``depth`` (backbone + test-time training + export) and ``eval-depth``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from .main import app
from .progress import RichProgress


@app.command()
def depth(
    seq: Path = typer.Argument(..., help="Sequence folder."),
    out: Path = typer.Option(..., "-o", "--out", help="Run directory; depth goes to RUN/depth/."),
    no_ttt: bool = typer.Option(False, "--no-ttt", help="Export the backbone's depth without test-time training."),
    losses: str = typer.Option("lr,t,ms,c,a", help="TTT losses, comma separated: lr (left-right), t (temporal), "
                               "ms (multi-scale gradient), c (contrastive edge), a (hold D^0 where no left-right "
                               "match supervises; not in the paper)."),
    epochs: int = typer.Option(20, help="TTT epochs."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default: TTTConfig.lr, see docs/depth_ttt.md)."),
    pairs_per_step: Optional[int] = typer.Option(None, "--pairs-per-step", help="Temporal pairs per Adam step (default: "
                                                 "TTTConfig's 1, the paper's; 2 takes ~0.8x the time and fits less well)."),
    lam: float = typer.Option(0.1, "--lambda", help="Weight of the disparity term in L^LR and L^T."),
    poses: str = typer.Option("gt", help="Poses for L^T: 'gt' (the sequence's ground truth) or a TUM/KITTI/EuRoC "
                              "file, e.g. RUN/poses/orbslam3.kitti."),
    size: str = typer.Option("384x112", help="Working resolution WxH."),
    pairs: str = typer.Option("consecutive", help="Temporal pairs: consecutive or hierarchical (slow video)."),
    backbone: str = typer.Option("compact", help="Stereo backbone: compact, psmnet or sgbm (sgbm: --no-ttt only)."),
    weights: Optional[Path] = typer.Option(None, help="Backbone weights file (default: the shipped ones)."),
    device: str = typer.Option("cpu", help="cpu or cuda."),
    seed: int = typer.Option(0, help="Random seed (same seed, same result)."),
    edge_share: float = typer.Option(0.05, help="alpha: share of pixels per gradient scale taken as edges."),
    npy: bool = typer.Option(False, "--npy", help="Also write NNNNNN.npy (float32 metres)."),
    threads: Optional[int] = typer.Option(None, help="torch CPU threads (default: torch's for inference, half the cores for TTT)."),
) -> None:
    """Metric depth for every frame; by default with the paper's test-time training."""
    from ecsv_recon.depth import load_backbone
    from ecsv_recon.errors import UserError
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.ttt.flow import parse_size
    from ecsv_recon.ttt.posesource import load_sequence_poses
    from ecsv_recon.ttt.stage import run_depth_stage
    from ecsv_recon.ttt.trainer import TTTConfig

    if threads is not None:
        import torch

        if threads < 1:
            raise UserError("--threads must be at least 1")
        torch.set_num_threads(threads)
    sequence = open_sequence(seq)
    loss_set = tuple(x.strip() for x in losses.split(",") if x.strip())
    defaults_unless_given = {k: v for k, v in (("lr", lr), ("pairs_per_step", pairs_per_step), ("threads", threads))
                             if v is not None}
    cfg = TTTConfig(losses=loss_set, epochs=epochs, lam=lam, size=parse_size(size), pairs=pairs,
                    seed=seed, device=device, edge_share=edge_share, **defaults_unless_given).validate()
    if backbone == "sgbm" and not no_ttt:
        raise UserError("the sgbm backbone has no weights to train; add --no-ttt")
    T_wc, pose_src = None, ""
    if not no_ttt and "t" in cfg.losses or poses != "gt":
        T_wc, pose_src = load_sequence_poses(sequence, poses)
    elif sequence.gt_poses is not None:
        T_wc, pose_src = sequence.gt_poses, "gt"
    model = load_backbone(backbone, weights, device)
    with RichProgress() as prog:
        res = run_depth_stage(sequence, out, model, cfg, T_wc, ttt=not no_ttt, npy=npy, poses_source=pose_src,
                              backbone=backbone, weights=str(weights) if weights else None, progress=prog)
    typer.echo(f"wrote {res.frames} depth maps to {out / 'depth'} in {res.seconds:.1f} s")
    if res.ttt_result is not None:
        e = res.ttt_result.epochs
        if e:
            typer.echo(f"TTT loss {e[0]['loss']:.4g} (epoch 1) -> {e[-1]['loss']:.4g} (epoch {e[-1]['epoch']})")
        if res.ttt_result.skipped_steps:
            typer.echo(f"warning: {res.ttt_result.skipped_steps} step(s) skipped (non-finite loss)")


@app.command("eval-depth")
def eval_depth(
    run: Path = typer.Argument(..., help="Run directory written by `ecsv-recon depth`."),
    gt: Optional[Path] = typer.Option(None, help="GT depth folder (NNNNNN.npy/.exr/.png); default: the sequence's."),
    gt_disparity: Optional[Path] = typer.Option(None, help="GT disparity folder (NNNNNN.pfm/.npy)."),
    max_depth: Optional[float] = typer.Option(None, help="Ignore GT deeper than this (metres)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Depth metrics before and after TTT (photometric, temporal, GT depth/disparity)."""
    from ecsv_recon.ttt.stage import evaluate_depth_run

    res = evaluate_depth_run(run, gt, gt_disparity, max_depth)
    if as_json:
        typer.echo(json.dumps(res, indent=2, default=float))
        return
    cols = [c for c in ("before", "after") if c in res]
    keys = [k for k in res["after"] if k not in ("gt_n",)]
    typer.echo(f"{'metric':28s}" + "".join(f"{c:>14s}" for c in cols) + ("   after/before" if len(cols) == 2 else ""))
    for k in keys:
        row = f"{k:28s}" + "".join(f"{res[c][k]:14.5f}" for c in cols)
        if len(cols) == 2 and k in res.get("ratio_after_before", {}):
            row += f"   {res['ratio_after_before'][k]:.3f}"
        typer.echo(row)
    typer.echo("delta_exceed_k = share with ratio error > 1.25^k (paper tables); delta_acc_k = 1 - that")
    typer.echo(f"wrote {Path(run) / 'depth_metrics.json'}")
