"""Commands for sequences: ``info`` and ``synth``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from .main import app
from .pipeline_options import LAYOUT_OPTION


@app.command()
def info(
    seq: Path = typer.Argument(..., help="Sequence folder."),
    layout: Optional[str] = LAYOUT_OPTION,
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON."),
    check_frames: bool = typer.Option(True, "--check-frames/--no-check-frames",
                                      help="Decode every frame (default; ~10 ms per KITTI pair) or only the first."),
) -> None:
    """Describe a stereo sequence: layout, frames, size, intrinsics, baseline, ground truth.

    Every frame is decoded, so a truncated or wrongly sized image is reported now, not
    in the middle of a run.
    """
    from ecsv_recon.io.checks import check_frames as decode_all, validate_stereo_order
    from ecsv_recon.io.readers import open_sequence

    sequence = open_sequence(seq, layout)
    if check_frames:
        decode_all(sequence)
    else:
        sequence.frame(0)  # one pair: catches unreadable images and size mismatches of frame 0
    s = sequence.summary()
    s["frames_checked"] = len(sequence) if check_frames else 1
    s["notes"] += validate_stereo_order(sequence) + sequence.rig.calibration_warnings()
    if as_json:
        typer.echo(json.dumps(s, indent=2))
        return
    typer.echo(f"sequence   {s['root']}")
    typer.echo(f"layout     {s['layout']}")
    typer.echo(f"frames     {s['frames']}  ({s['duration_s']:.2f} s)")
    typer.echo(f"image      {s['image_size'][0]}x{s['image_size'][1]}")
    typer.echo(f"intrinsics fx={s['fx']:.4f} fy={s['fy']:.4f} cx={s['cx']:.4f} cy={s['cy']:.4f}")
    typer.echo(f"baseline   {s['baseline_m']:.4f} m")
    on_the_fly = " (on the fly from the raw pair: the intrinsics above are the rectified camera's)"
    typer.echo(f"rectified  {'yes' if s['rectified'] else 'no'}{on_the_fly if sequence.transform is not None else ''}")
    if "raw_left" in s:
        r = s["raw_left"]
        typer.echo(f"raw left   fx={r['fx']:.4f} fy={r['fy']:.4f} cx={r['cx']:.4f} cy={r['cy']:.4f} dist="
                   + (",".join(f"{d:g}" for d in r["dist"]) or "none") + " (the camera of the exports)")
    if "raw_plate_outside_rectified" in s:
        typer.echo(f"raw plate  {100 * s['raw_plate_outside_rectified']:.1f} % of it (the corners) lies outside the "
                   "rectified frames: its depth there is the nearest rectified pixel's, with confidence 0")
    typer.echo(f"GT poses   {'yes' if s['gt_poses'] else 'no'}")
    typer.echo(f"GT depth   {'yes' if s['gt_depth'] else 'no'}")
    for note in s["notes"]:
        typer.echo(f"note       {note}")


@app.command()
def synth(
    out: Path = typer.Argument(..., help="Output folder (generic layout)."),
    preset: str = typer.Option("street", help="tiny, street (forward driving) or room (handheld orbit)."),
    seed: int = typer.Option(0, help="Random seed: the same seed gives the same files."),
    frames: Optional[int] = typer.Option(None, help="Override the preset's frame count."),
    size: Optional[str] = typer.Option(None, help="Override the image size, WxH (e.g. 320x240)."),
    path: Optional[str] = typer.Option(None, help="Camera path: drive, orbit, static or rotate."),
    blackout: Optional[str] = typer.Option(None, help="Render frames A..B (inclusive) black, as A:B."),
    raw: bool = typer.Option(False, "--raw", help="An unrectified rig with lens distortion (rectified on the fly "
                             "when read; GT depth and poses of the raw left camera)."),
) -> None:
    """Render a synthetic stereo sequence with exact GT depth, poses and mesh."""
    from ecsv_recon.errors import ConfigError, UserError
    from ecsv_recon.synth import PRESETS, get_preset, raw_rig, render_sequence
    from ecsv_recon.ttt.flow import parse_size

    if preset not in PRESETS:
        raise UserError(f"unknown preset '{preset}' (choose from {', '.join(PRESETS)})")
    if frames is not None and frames < 1:
        raise UserError("--frames must be at least 1")
    if path is not None and path not in ("drive", "orbit", "static", "rotate"):
        raise UserError(f"unknown --path '{path}' (choose from drive, orbit, static, rotate)")
    try:
        width, height = parse_size(size) if size is not None else (None, None)
    except ConfigError as exc:
        raise ConfigError(str(exc), "--size") from None
    try:
        black = tuple(int(x) for x in blackout.split(":")) if blackout else None
    except ValueError:
        raise UserError("--blackout must be A:B, with integers") from None
    chosen = get_preset(preset, frames=frames, width=width, height=height, path=path, blackout=black)
    render_sequence(out, chosen, seed, rig=raw_rig(chosen) if raw else None)
    typer.echo(f"wrote {out}")
