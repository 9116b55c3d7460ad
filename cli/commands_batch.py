"""``ecsv-recon batch SEQ... -o OUT``: the pipeline on many clips, on Ray (see docs/batch.md)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .main import app
from .pipeline_options import LAYOUT_OPTION, device_overrides, layout_overrides, pose_overrides
from .progress import RichProgress


@app.command()
def batch(
    seqs: List[Path] = typer.Argument(..., help="Sequence folders (any layout `ecsv-recon info` reads)."),
    out: Path = typer.Option(..., "-o", "--out", help="Batch folder: OUT/<clip folder name>/ per clip, OUT/batch.json."),
    engine: str = typer.Option("ray", "--engine", help="ray (one Ray task per clip) or local (one after another "
                               "in this process)."),
    address: Optional[str] = typer.Option(None, "--address", help="An existing Ray cluster (e.g. auto, "
                                          "ray://head:10001). Default: start a local Ray instance."),
    config: Optional[str] = typer.Option(None, "--config", "-c",
                                         help="Preset name (kitti, handheld, paper) or a YAML file. Default: built-in defaults."),
    poses: Optional[str] = typer.Option(None, "--poses", help="Pose source: gt, orbslam3, colmap-rig, colmap, or a "
                                        "TUM/KITTI/EuRoC trajectory file (the same for every clip)."),
    no_ttt: bool = typer.Option(False, "--no-ttt", help="Skip test-time training (fuse the initial depth)."),
    layout: Optional[str] = LAYOUT_OPTION,
    set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a config key: --set fusion.voxel_size=0.05"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (networks and voxel grid)."),
    cpus_per_clip: float = typer.Option(1.0, "--cpus-per-clip", help="CPUs each clip's Ray task declares (and "
                                        "its torch threads)."),
    gpus_per_clip: float = typer.Option(0.0, "--gpus-per-clip", help="GPUs each clip's Ray task declares "
                                        "(use with --device cuda)."),
    num_cpus: Optional[int] = typer.Option(None, "--num-cpus", help="CPUs of the local Ray instance (default: "
                                           "all this process may use)."),
) -> None:
    """Run `fuse` on each clip into OUT/<clip folder name>/ and summarise them in OUT/batch.json.

    A failing clip is reported and does not stop the others (exit status 1 when any failed);
    rerunning the same command reuses every finished stage.
    """
    from rich.console import Console

    from ecsv_recon.batch import ENGINES, run_batch
    from ecsv_recon.config import load_config
    from ecsv_recon.errors import ConfigError

    from . import interrupt

    if engine not in ENGINES:  # the library names its parameter; the flag is ours
        raise ConfigError(f"unknown engine '{engine}' ({', '.join(ENGINES)})", "--engine")

    overrides = list(set_ or []) + pose_overrides(poses) + device_overrides(device) + layout_overrides(layout)
    if no_ttt:
        overrides.append("ttt.enabled=false")
    cfg = load_config(config, overrides, "--set")
    err = Console(stderr=True)

    def report(res) -> None:
        if not res.ok:
            progress.bars.console.print(f"ecsv-recon batch: clip '{res.clip}' failed in stage '{res.stage}': "
                                        f"{res.error}", markup=False, highlight=False, soft_wrap=True)

    with RichProgress(err) as progress:
        result = run_batch(seqs, out, cfg, engine=engine, address=address, cpus_per_clip=cpus_per_clip,
                           gpus_per_clip=gpus_per_clip, device=device, num_cpus=num_cpus, progress=progress,
                           on_result=report, cancelled=lambda: interrupt.received() is not None)
    _print_table(result)
    if result.failed:
        raise typer.Exit(1)


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _print_table(result) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"ecsv-recon batch: {result.total} clips ({result.engine})")
    for col in ("clip", "status", "posed", "ATE m", "AbsRel (GT <= depth_max)", "mesh v / t", "s", "stages"):
        table.add_column(col, justify="left" if col in ("clip", "status", "stages") else "right",
                         overflow="fold")
    for c in result.clips:
        depth = (c.depth or {}).get("abs_rel")
        ran = sum(v == "ran" for v in c.stages.values())
        cached = sum(v == "cached" for v in c.stages.values())
        note = f"failed in {c.stage}" if not c.ok else f"{ran} ran, {cached} reused"
        table.add_row(c.clip, c.status, f"{c.frames_posed}/{c.frames}" if c.frames else "-",
                      _fmt(c.ate_rmse_m, ".3f"), _fmt(depth, ".3f"),
                      f"{c.mesh_vertices} / {c.mesh_triangles}" if c.ok else "-", f"{c.seconds:.1f}", note)
    console = Console()
    console.print(table)
    for c in result.clips:  # the whole message, one line per clip, below the table
        if c.error:
            what = f"failed in stage '{c.stage}'" if not c.ok else "note"
            console.print(f"  {c.clip}: {what}: {c.error}", markup=False, highlight=False, soft_wrap=True)
        for w in c.warnings:
            console.print(f"  {c.clip}: warning: {w}", markup=False, highlight=False, soft_wrap=True)
    ok = sum(c.ok for c in result.clips)
    console.print(f"{ok} ok, {len(result.failed)} failed, {result.seconds:.1f} s; {result.out / 'batch.json'}",
                  markup=False, highlight=False, soft_wrap=True)
