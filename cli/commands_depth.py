"""Commands of depth: ``depth`` (the pipeline up to the depth export) and ``eval-depth``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from .main import app
from .pipeline_options import (
    LAYOUT_OPTION,
    WINDOW_OPTIONS,
    device_overrides,
    layout_overrides,
    pose_overrides,
    SIZE_OPTION,
    print_summary,
    refuse_ttt_flags_without_ttt,
    size_overrides,
    ttt_engine,
    window_overrides,
)
from .progress import RichProgress


def _ttt_overrides(**given) -> list[str]:
    """``ttt.<key>=<value>`` for the TTT flags given on the command line (None = not given:
    the config's value, i.e. TTTConfig's default, stays)."""
    out = []
    for key, value in given.items():
        if value is None:
            continue
        if key == "losses":
            value = "[" + ", ".join(x.strip() for x in value.split(",") if x.strip()) + "]"
        out.append(f"ttt.{key}={value}")
    return out


@app.command()
def depth(
    seq: Path = typer.Argument(..., help="Sequence folder."),
    out: Path = typer.Option(..., "-o", "--out", help="Run folder; depth goes to RUN/export/depth/ (fuse can continue it)."),
    config: Optional[str] = typer.Option(None, "--config", "-c", help="Preset name (kitti, handheld, paper) or a YAML file."),
    poses: Optional[str] = typer.Option(None, help="Poses for L^T: gt, orbslam3 (the default), colmap-rig, colmap, "
                                        "or a TUM/KITTI/EuRoC trajectory file."),
    no_ttt: bool = typer.Option(False, "--no-ttt", help="Export the backbone's depth without test-time training (default backbone then: compact-sgbm)."),
    losses: Optional[str] = typer.Option(None, help="TTT losses, comma separated: lr (left-right), t (temporal), "
                                         "ms (multi-scale gradient), c (contrastive edge), a (hold D^0 where no "
                                         "left-right match supervises; not in the paper), s (edge-aware "
                                         "smoothness; not in the paper). Default: lr,t,ms,c,a."),
    epochs: Optional[int] = typer.Option(None, help="TTT epochs, exactly (default: 20, more on a short clip, to "
                                         "reach ttt.min_steps optimiser steps; as ttt.epochs)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (see docs/depth_ttt.md)."),
    pairs_per_step: Optional[int] = typer.Option(None, "--pairs-per-step", help="Temporal pairs per Adam step "
                                                 "(default 1, the paper's)."),
    lam: Optional[float] = typer.Option(None, "--lambda", help="Weight of the disparity term in L^LR and L^T (0.1)."),
    size: Optional[str] = SIZE_OPTION,
    layout: Optional[str] = LAYOUT_OPTION,
    pairs: Optional[str] = typer.Option(None, help="Temporal pairs: consecutive or hierarchical (slow video)."),
    backbone: Optional[str] = typer.Option(None, help="Stereo backbone: compact, compact-sgbm, psmnet or sgbm (sgbm: --no-ttt only); default: compact with TTT, compact-sgbm without."),
    weights: Optional[Path] = typer.Option(None, help="Backbone weights file (default: the shipped ones)."),
    device: Optional[str] = typer.Option(None, help="cpu or cuda."),
    seed: Optional[int] = typer.Option(None, help="Random seed (same seed, same result)."),
    edge_share: Optional[float] = typer.Option(None, help="alpha: share of pixels per gradient scale taken as edges."),
    npy: bool = typer.Option(False, "--npy", help="Also write SSSSSS.npy (float32 metres)."),
    threads: Optional[int] = typer.Option(None, help="torch CPU threads for TTT (default: half the cores)."),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a config key: --set ttt.w_c=2"),
    force: Optional[List[str]] = typer.Option(None, "--force", help="Rerun this stage (and those after it)."),
    window: Optional[int] = WINDOW_OPTIONS["window"],
    engine: str = WINDOW_OPTIONS["engine"],
    address: Optional[str] = WINDOW_OPTIONS["address"],
    cpus_per_window: float = WINDOW_OPTIONS["cpus_per_window"],
    gpus_per_window: float = WINDOW_OPTIONS["gpus_per_window"],
) -> None:
    """Metric depth for every frame, with the paper's test-time training: the stages of
    `fuse` up to the depth export, in the same run folder (`fuse` on it continues)."""
    from rich.console import Console

    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline

    refuse_ttt_flags_without_ttt(no_ttt, losses=losses, epochs=epochs, lr=lr, pairs_per_step=pairs_per_step, lam=lam,
                                 pairs=pairs, edge_share=edge_share, window=window)
    overrides = list(set_ or []) + pose_overrides(poses) + device_overrides(device) + window_overrides(window, set_)
    overrides += _ttt_overrides(losses=losses, epochs=epochs, lr=lr, pairs_per_step=pairs_per_step, lam=lam,
                                pairs=pairs, seed=seed, edge_share=edge_share, threads=threads)
    overrides += size_overrides(size) + layout_overrides(layout)
    if backbone is not None:
        overrides.append(f"depth.backend={backbone}")
    if weights is not None:
        overrides.append(f"depth.weights={weights.resolve()}")
    if no_ttt:
        overrides.append("ttt.enabled=false")
    if npy:
        overrides.append("export.depth_npy=true")
    cfg = load_config(config, overrides + ["export.depth=true"], "--set")
    with RichProgress(Console(stderr=True)) as progress:
        summary = run_pipeline(seq, out, cfg, progress, force=list(force or []), device=device, until="depth_export",
                               engine=ttt_engine(cfg, engine, address, cpus_per_window, gpus_per_window))
    print_summary(f"ecsv-recon depth: {seq}", summary)
    ttt = summary.stage("ttt").summary
    e = ttt.get("losses") or []
    if e:
        typer.echo(f"TTT loss {e[0]['loss']:.4g} (epoch 1) -> {e[-1]['loss']:.4g} (epoch {e[-1]['epoch']})")


@app.command("eval-depth")
def eval_depth(
    run: Path = typer.Argument(..., help="Run folder written by `ecsv-recon depth` or `fuse`."),
    gt: Optional[Path] = typer.Option(None, help="GT depth folder (NNNNNN.npy/.exr/.png); default: the sequence's."),
    gt_disparity: Optional[Path] = typer.Option(None, help="GT disparity folder (NNNNNN.pfm/.npy)."),
    max_depth: Optional[float] = typer.Option(None, help="Ignore GT deeper than this (metres)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Depth metrics before and after TTT (photometric, temporal, GT depth/disparity)."""
    from ecsv_recon.ttt.evaluate import evaluate_depth_run

    res = evaluate_depth_run(run, gt, gt_disparity, max_depth)
    if as_json:
        typer.echo(json.dumps(res, indent=2))
        return
    cols = [c for c in ("before", "after") if c in res]
    labels = {"before": "before TTT", "after": "after TTT" if res["ttt"] else "depth"}
    keys = [k for k in res["after"] if k not in ("gt_n",)]
    num = lambda v, spec: "n/a" if v is None else format(v, spec)  # noqa: E731
    exported = res.get("export", {})
    typer.echo(f"{'metric':28s}" + "".join(f"{labels[c]:>14s}" for c in cols)
               + (f"{'after/before':>14s}" if len(cols) == 2 else "") + (f"{'exported':>14s}" if exported else ""))
    for k in keys:
        row = f"{k:28s}" + "".join(f"{num(res[c][k], '14.5f'):>14s}" for c in cols)
        if len(cols) == 2:
            ratio = res.get("ratio_after_before", {})
            row += f"{num(ratio[k], '14.3f'):>14s}" if k in ratio else f"{'-':>14s}"
        if exported:
            row += f"{num(exported[k], '14.5f'):>14s}" if k in exported else f"{'-':>14s}"
        typer.echo(row)
    if exported:
        typer.echo(f"exported = export/depth/ on its own grid ({exported['size'][0]}x{exported['size'][1]}, "
                   f"{exported['frames_scored']} frames); the other columns at the processing size")
    typer.echo("delta_exceed_k = share with ratio error > 1.25^k (paper tables); delta_acc_k = 1 - that")
    if res["gt_depth_frames"]:
        typer.echo(f"GT depth for {res['gt_depth_frames']} of {res['frames']} frames"
                   + ("" if res["after"].get("gt_n") else
                      "; no valid GT pixel" + (f" within --max-depth {max_depth:g} m" if max_depth else "")))
    for note in res.get("notes", []):
        typer.echo(f"note: {note}")
    typer.echo(f"wrote {res['metrics_file']}" if res["metrics_file"] else
               f"the run folder is read-only: {Path(run) / 'depth_metrics.json'} not written")
