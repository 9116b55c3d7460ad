"""``ecsv-recon fuse SEQ -o RUN``: the end-to-end pipeline (see docs/pipeline.md)."""

from __future__ import annotations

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


@app.command()
def fuse(
    seq: Path = typer.Argument(..., help="Sequence folder (any layout `ecsv-recon info` reads)."),
    out: Path = typer.Option(..., "-o", "--out", help="Run folder (created; rerun the same command to resume)."),
    config: Optional[str] = typer.Option(None, "--config", "-c",
                                         help="Preset name (kitti, handheld, paper) or a YAML file. Default: built-in defaults."),
    poses: Optional[str] = typer.Option(None, "--poses", help="Pose source: gt, orbslam3, colmap-rig, colmap, or a "
                                        "TUM/KITTI/EuRoC trajectory file."),
    no_ttt: bool = typer.Option(False, "--no-ttt", help="Skip test-time training (fuse the initial depth; default backbone then: compact-sgbm)."),
    epochs: Optional[int] = typer.Option(None, help="TTT epochs, exactly (default: 20, more on a short clip, to "
                                         "reach ttt.min_steps optimiser steps; as ttt.epochs)."),
    size: Optional[str] = SIZE_OPTION,
    layout: Optional[str] = LAYOUT_OPTION,
    force: Optional[List[str]] = typer.Option(None, "--force",
                                              help="Rerun this stage (and those after it); repeatable; 'all'."),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a config key: --set fusion.voxel_size=0.05"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (networks and voxel grid)."),
    until: Optional[str] = typer.Option(None, "--until", help="Stop after this stage."),
    window: Optional[int] = WINDOW_OPTIONS["window"],
    engine: str = WINDOW_OPTIONS["engine"],
    address: Optional[str] = WINDOW_OPTIONS["address"],
    cpus_per_window: float = WINDOW_OPTIONS["cpus_per_window"],
    gpus_per_window: float = WINDOW_OPTIONS["gpus_per_window"],
) -> None:
    """Stereo video to poses, consistent depth, a fused mesh, exports and a report, in one call.

    Stages: ingest, poses, flow, depth, ttt, depth_export, consistency, fusion, export.
    Finished stages whose inputs and config are unchanged are reused (also those of an
    `ecsv-recon depth` run in the same folder with the same settings).
    """
    from rich.console import Console

    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline

    refuse_ttt_flags_without_ttt(no_ttt, epochs=epochs, window=window)
    overrides = list(set_ or []) + pose_overrides(poses) + device_overrides(device) + window_overrides(window, set_)
    if no_ttt:
        overrides.append("ttt.enabled=false")
    if epochs is not None:
        overrides.append(f"ttt.epochs={epochs}")
    overrides += size_overrides(size) + layout_overrides(layout)
    cfg = load_config(config, overrides, "--set")
    with RichProgress(Console(stderr=True)) as progress:
        summary = run_pipeline(seq, out, cfg, progress, force=list(force or []), device=device, until=until,
                               engine=ttt_engine(cfg, engine, address, cpus_per_window, gpus_per_window))
    print_summary(f"ecsv-recon fuse: {seq}", summary)
