"""Commands of the poses stage: ``poses`` and ``compare-poses``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .main import app


class RichProgress:
    """:class:`ecsv_recon.progress.Progress` drawn as rich progress bars on stderr."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._console = Console(stderr=True)
        self._bar = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("{task.fields[metrics]}"), console=self._console, transient=False,
        )
        self._task = None

    def start(self, stage: str, total: int | None = None) -> None:
        if self._task is None:
            self._bar.start()
        else:
            self._bar.stop_task(self._task)
        self._task = self._bar.add_task(stage, total=total, metrics="")

    def advance(self, n: int = 1, **metrics: float) -> None:
        if self._task is not None:
            text = "  ".join(f"{k.replace('_', ' ')} {v:.1f}" for k, v in metrics.items())
            self._bar.update(self._task, advance=n, metrics=text)

    def end(self) -> None:
        if self._task is not None:
            task = self._bar.tasks[-1]
            if task.total is None:
                self._bar.update(self._task, total=task.completed or 1, completed=task.completed or 1)
            self._bar.stop_task(self._task)

    def warn(self, message: str) -> None:
        self._console.print(f"[yellow]warning:[/] {message}")

    def close(self) -> None:
        if self._task is not None:
            self._bar.stop()
            self._task = None


def _crash_as_user_error(exc: RuntimeError) -> None:
    """Show an ORB-SLAM3 process crash (with its log tail) as a message, not a traceback."""
    from ecsv_recon.errors import UserError
    from ecsv_recon.poses.orbslam3 import OrbSlam3Crash

    if isinstance(exc, OrbSlam3Crash):
        raise UserError(str(exc)) from None


@app.command()
def poses(
    seq: Path = typer.Argument(..., help="Sequence folder."),
    out: Path = typer.Option(..., "-o", "--out", help="Run directory; poses go to RUN/poses/."),
    backend: str = typer.Option("orbslam3", help="orbslam3 (stereo SLAM, metric), colmap (mono SfM, no scale) "
                                "or colmap-rig (stereo rig SfM, metric)."),
    vocab: Optional[Path] = typer.Option(None, help="ORB vocabulary (DBoW2 text, e.g. the official ORBvoc.txt; "
                                         "default: the shipped one)."),
    layout: Optional[str] = typer.Option(None, help="Force a layout: kitti, plain, euroc, generic, video."),
    keep_work: bool = typer.Option(False, help="Keep the backend's scratch files in RUN/work/<backend>."),
) -> None:
    """Estimate left-camera poses (T_wc) of every frame; write TUM, KITTI, frames and timing files."""
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.poses import estimate_poses, write_pose_result

    sequence = open_sequence(seq, layout)
    progress = RichProgress()
    try:
        res = estimate_poses(sequence, backend, vocab=vocab, progress=progress,
                             work_dir=out / "work" / backend if keep_work else None)
    except RuntimeError as exc:
        _crash_as_user_error(exc)
        raise
    finally:
        progress.close()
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
    layout: Optional[str] = typer.Option(None, help="Force a layout: kitti, plain, euroc, generic, video."),
    keep_work: bool = typer.Option(False, help="Keep each backend's scratch files in RUN/work/<backend>."),
) -> None:
    """Run orbslam3 and colmap-rig (and mono colmap with --mono); write compare_poses.md/.json."""
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.poses.compare import compare_poses, comparison_markdown

    sequence = open_sequence(seq, layout)
    backends = ("orbslam3", "colmap-rig") + (("colmap",) if mono else ())
    progress = RichProgress()
    try:
        rows = compare_poses(sequence, out, backends, vocab=vocab, progress=progress, keep_work=keep_work)
    except RuntimeError as exc:
        _crash_as_user_error(exc)
        raise
    finally:
        progress.close()
    typer.echo(comparison_markdown(rows, sequence))
    typer.echo(f"wrote {out / 'compare_poses.md'} and {out / 'compare_poses.json'}")
