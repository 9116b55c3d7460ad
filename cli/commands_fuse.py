"""``ecsv-recon fuse SEQ -o RUN``: the end-to-end pipeline (see docs/pipeline.md)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .main import app
from .progress import RichProgress


@app.command()
def fuse(
    seq: Path = typer.Argument(..., help="Sequence folder (any layout `ecsv-recon info` reads)."),
    out: Path = typer.Option(..., "-o", "--out", help="Run folder (created; rerun the same command to resume)."),
    config: Optional[str] = typer.Option(None, "--config", "-c",
                                         help="Preset name (kitti, handheld) or a YAML file. Default: built-in defaults."),
    poses: Optional[str] = typer.Option(None, "--poses", help="Pose source: gt, orbslam3 or colmap-rig."),
    no_ttt: bool = typer.Option(False, "--no-ttt", help="Skip test-time training (fuse the initial depth)."),
    force: Optional[List[str]] = typer.Option(None, "--force",
                                              help="Rerun this stage (and those after it); repeatable; 'all'."),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a config key: --set fusion.voxel_size=0.05"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (networks and voxel grid)."),
    until: Optional[str] = typer.Option(None, "--until", help="Stop after this stage."),
) -> None:
    """Stereo video to poses, consistent depth, a fused mesh, exports and a report, in one call.

    Stages: ingest, poses, flow, depth, ttt, consistency, fusion, export. Finished stages
    whose inputs and config are unchanged are reused.
    """
    from rich.console import Console
    from rich.table import Table

    from ecsv_recon.config import load_config
    from ecsv_recon.errors import ConfigError
    from ecsv_recon.pipeline import run_pipeline

    overrides = list(set_ or [])
    if poses is not None:
        if poses not in ("gt", "orbslam3", "colmap-rig"):
            raise ConfigError(f"unknown --poses '{poses}' (gt, orbslam3, colmap-rig)", "--poses")
        overrides.append(f"poses.backend={poses}")
    if no_ttt:
        overrides.append("ttt.enabled=false")
    if device is not None:
        if device not in ("cpu", "cuda"):
            raise ConfigError(f"unknown --device '{device}' (cpu, cuda)", "--device")
        overrides.append(f"fusion.device={device}")
    cfg = load_config(config, overrides)
    console = Console(stderr=True)
    with RichProgress(console) as progress:
        summary = run_pipeline(seq, out, cfg, progress, force=list(force or []), device=device, until=until)

    table = Table(title=f"ecsv-recon fuse: {seq}", show_lines=False)
    table.add_column("stage")
    table.add_column("status")
    table.add_column("time (s)", justify="right")
    table.add_column("result")
    for st in summary.stages:
        s = st.summary
        note = {
            "ingest": lambda: f"{s.get('frames')} frames at {s.get('size', ['?', '?'])[0]}x{s.get('size', ['?', '?'])[1]}",
            "poses": lambda: f"{s.get('backend')}: {s.get('posed')} posed, lost {s.get('lost_ranges') or 'none'}",
            "depth": lambda: f"{s.get('backend')}",
            "consistency": lambda: f"{100 * s.get('kept_share', 0):.1f} % pixels kept, {s.get('cloud_points')} points",
            "fusion": lambda: f"{s.get('vertices')} vertices, {s.get('triangles')} triangles, "
                              f"voxel {s.get('params', {}).get('voxel_size', 0):.3f} m",
            "flow": lambda: f"{s.get('pairs')} pairs",
            "ttt": lambda: f"{s.get('epochs')} epoch(s), final loss {s.get('final_loss') or float('nan'):.3g}, "
                           f"{s.get('skipped_steps', 0)} step(s) skipped",
            "export": lambda: f"{len(s.get('files', []))} files",
        }[st.name]() if s else ""
        table.add_row(st.name, st.status, f"{st.seconds:.1f}" if st.status == "ran" else "-", note)
    out_console = Console()
    out_console.print(table)
    out_console.print(f"frames {summary.frames}, posed {summary.frames_posed}; mesh {summary.mesh_vertices} vertices / "
                      f"{summary.mesh_triangles} triangles; total {summary.seconds:.1f} s")
    for k, p in summary.outputs.items():
        out_console.print(f"  {k:<12} {p}")
    for w in summary.warnings:
        out_console.print(f"[yellow]warning:[/] {w}")
