"""Commands of the poses stage: ``poses`` and ``compare-poses``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .main import app
from .pipeline_options import LAYOUT_OPTION
from .progress import RichProgress


def _crash_as_user_error(exc: RuntimeError) -> None:
    """Show an ORB-SLAM3 process crash (with its log tail) as a message, not a traceback.

    Where the log went with a temporary folder, the message names this command's flag.
    """
    from ecsv_recon.errors import UserError
    from ecsv_recon.poses.orbslam3_process import LOG_REMOVED_HINT, OrbSlam3Crash

    if isinstance(exc, OrbSlam3Crash):
        ours = "removed with the temporary work folder; rerun with --keep-work to keep it"
        raise UserError(str(exc).replace(LOG_REMOVED_HINT, ours)) from None


@app.command()
def poses(
    seq: Path = typer.Argument(..., help="Sequence folder."),
    out: Path = typer.Option(..., "-o", "--out", help="Run directory; poses go to RUN/poses/."),
    backend: str = typer.Option("orbslam3", help="orbslam3 (stereo SLAM, metric), colmap (mono SfM, no scale) "
                                "or colmap-rig (stereo rig SfM, metric)."),
    vocab: Optional[Path] = typer.Option(None, help="ORB vocabulary (DBoW2 text, e.g. the official ORBvoc.txt; "
                                         "default: the shipped one)."),
    layout: Optional[str] = LAYOUT_OPTION,
    keep_work: bool = typer.Option(False, help="Keep the backend's scratch files in RUN/work/<backend>."),
) -> None:
    """Estimate left-camera poses (T_wc) of every frame; write TUM, KITTI, frames and timing files."""
    from ecsv_recon.errors import ConfigError
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.poses import BACKENDS, estimate_poses, write_pose_result

    if backend not in BACKENDS:  # before any progress bar is drawn
        raise ConfigError(f"unknown pose backend '{backend}' (choose from {', '.join(BACKENDS)})", "--backend")
    if vocab is not None and backend != "orbslam3":
        raise ConfigError(f"applies to --backend orbslam3, not {backend}", "--vocab")
    sequence = open_sequence(seq, layout)
    with RichProgress() as progress:  # a crash becomes a user error inside it, so its bar goes
        try:
            res = estimate_poses(sequence, backend, vocab=vocab, progress=progress,
                                 work_dir=out / "work" / backend if keep_work else None)
        except RuntimeError as exc:
            _crash_as_user_error(exc)
            raise
    paths = write_pose_result(res, out, sequence.timestamps)
    if res.n_valid == 0:
        from collections import Counter

        from ecsv_recon.errors import UserError

        states = ", ".join(f"{k} x{v}" for k, v in Counter(res.states).items())
        hint = next((nt for nt in res.notes if "0 frames posed" in nt), "")
        raise UserError(f"{backend} posed no frame of {len(res)} (states: {states}). {hint}", seq)
    total = res.timings.get("total", float("nan"))
    n = len(res)
    typer.echo(f"{backend}: posed {res.n_valid}/{n} frames in {len(res.segments)} segment(s), "
               f"{total:.2f} s ({1000 * total / max(n, 1):.1f} ms/frame, {n / total if total > 0 else 0:.1f} frames/s)")
    for note in res.notes:
        typer.echo(f"note: {note}")
    typer.echo(f"wrote {paths['tum']} (+ .kitti, .frames.json, .timing.json)")


@app.command("compare-poses")
def compare_poses_cmd(
    seq: Path = typer.Argument(..., help="Sequence folder (with GT poses for the accuracy columns)."),
    out: Path = typer.Option(..., "-o", "--out", help="Run directory."),
    mono: bool = typer.Option(False, "--mono/--no-mono", help="Also run mono COLMAP (scale-free)."),
    vocab: Optional[Path] = typer.Option(None, help="ORB vocabulary for orbslam3."),
    layout: Optional[str] = LAYOUT_OPTION,
    keep_work: bool = typer.Option(False, help="Keep each backend's scratch files in RUN/work/<backend>."),
) -> None:
    """Run orbslam3 and colmap-rig (and mono colmap with --mono); write compare_poses.md/.json."""
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.poses.compare import compare_poses, comparison_markdown

    sequence = open_sequence(seq, layout)
    backends = ("orbslam3", "colmap-rig") + (("colmap",) if mono else ())
    with RichProgress() as progress:
        try:
            rows = compare_poses(sequence, out, backends, vocab=vocab, progress=progress, keep_work=keep_work)
        except RuntimeError as exc:
            _crash_as_user_error(exc)
            raise
    typer.echo(comparison_markdown(rows, sequence))
    typer.echo(f"wrote {out / 'compare_poses.md'} and {out / 'compare_poses.json'}")
