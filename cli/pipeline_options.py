"""What ``fuse`` and ``depth`` share: turning their flags into config overrides, and the stage table."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

POSE_CHOICES = ("gt", "orbslam3", "colmap-rig", "colmap")


def pose_overrides(poses: str | None) -> list[str]:
    """``--poses``: a backend name, or a TUM/KITTI/EuRoC trajectory file."""
    from ecsv_recon.errors import ConfigError

    if poses is None:
        return []
    if poses in POSE_CHOICES:
        return [f"poses.backend={poses}"]
    if Path(poses).is_file():
        return ["poses.backend=file", f"poses.file={Path(poses).resolve()}"]
    raise ConfigError(f"--poses '{poses}' is neither a backend ({', '.join(POSE_CHOICES)}) nor a file", "--poses")


def device_overrides(device: str | None) -> list[str]:
    """``--device``: the networks' and the voxel grid's device."""
    from ecsv_recon.errors import ConfigError

    if device is None:
        return []
    if device not in ("cpu", "cuda"):
        raise ConfigError(f"unknown --device '{device}' (cpu, cuda)", "--device")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():  # before the run folder is made, not after ingest and poses
            raise ConfigError("no CUDA device is visible to torch here; use --device cpu", "--device")
    return [f"ttt.device={device}", f"fusion.device={device}"]


LAYOUT_OPTION = typer.Option(None, "--layout", help="Force a layout: kitti, plain, euroc, generic, video "
                             "(default: detected; as ingest.layout).")
"""``--layout`` of every command that reads a clip."""


def layout_overrides(layout: str | None) -> list[str]:
    """``--layout NAME``: the reader layout."""
    return [] if layout is None else [f"ingest.layout={layout}"]


SIZE_OPTION = typer.Option(None, "--size", help="Processing size WxH (default: the clip's aspect in at most "
                           "ingest.max_pixels = 43008 pixels).")
"""``--size`` of ``fuse`` and ``depth`` (:func:`size_overrides`)."""


def size_overrides(size: str | None) -> list[str]:
    """``--size WxH``: the processing size."""
    from ecsv_recon.ttt.flow import parse_size

    if size is None:
        return []
    w, h = parse_size(size)
    return [f"ingest.width={w}", f"ingest.height={h}"]


WINDOW_OPTIONS = {
    "window": typer.Option(None, "--window", help="TTT over windows of this many frames, each a task (0: the whole "
                           "clip in one run, the default); see docs/batch.md."),
    "engine": typer.Option("local", "--engine", help="Where TTT windows run: local (one after another) or ray."),
    "address": typer.Option(None, "--address", help="Ray cluster address (default: a local instance)."),
    "cpus_per_window": typer.Option(1.0, "--cpus-per-window", help="CPUs each Ray window task declares (and its "
                                    "torch threads)."),
    "gpus_per_window": typer.Option(0.0, "--gpus-per-window", help="GPUs each Ray window task declares."),
}
"""The options of ``fuse`` and ``depth`` for TTT windows (:func:`window_overrides`, :func:`ttt_engine`)."""


def window_overrides(window: int | None, settings: list[str] | None = None) -> list[str]:
    """``--window``: TTT window length in frames (0 = the whole clip in one run). Unless
    ``settings`` (the ``--set`` items) choose ``ttt.window_overlap``, the overlap is the
    default's 8 frames or half the window, whichever is less (8 would refuse windows below 16)."""
    from ecsv_recon.config import TTTSection

    if window is None:
        return []
    out = [f"ttt.window={window}"]
    if not any(item.split("=", 1)[0].strip() == "ttt.window_overlap" for item in settings or []):
        out.append(f"ttt.window_overlap={min(TTTSection().window_overlap, window // 2)}")
    return out


def refuse_ttt_flags_without_ttt(no_ttt: bool, **flags) -> None:
    """``--no-ttt`` with a TTT flag given (``flags``: option name -> value, None when not given)
    is a contradiction: a UserError naming the flag instead of quietly ignoring it."""
    from ecsv_recon.errors import UserError

    given = [name for name, value in flags.items() if value is not None]
    if no_ttt and given:
        flag = "--" + given[0].replace("_", "-")
        raise UserError(f"{flag} sets test-time training, which --no-ttt turns off: drop one of the two")


def ttt_engine(cfg, engine: str, address: str | None, cpus: float = 1.0, gpus: float = 0.0):
    """``--engine`` / ``--address`` / ``--cpus-per-window`` / ``--gpus-per-window``: where the
    TTT windows of ``cfg`` run (Ray's presence checked before any stage)."""
    from ecsv_recon.errors import ConfigError
    from ecsv_recon.pipeline import TTTEngine
    from ecsv_recon.pipeline.ttt_stage import ENGINES

    if engine not in ENGINES:
        raise ConfigError(f"unknown engine '{engine}' (choose {', '.join(ENGINES)})", "--engine")
    if engine != "ray" and (address or cpus != 1.0 or gpus):
        raise ConfigError("--address and the per-window resources need --engine ray", "--engine")
    if engine == "ray" and not (cfg.ttt.enabled and cfg.ttt.window):
        raise ConfigError("--engine ray runs TTT windows as tasks: add --window N (or use `ecsv-recon batch` for "
                          "many clips)", "--engine")
    if engine == "ray":
        from ecsv_recon.batch_ray import import_ray

        import_ray()
    return TTTEngine(engine, address, cpus, gpus)


def _note(name: str, s: dict) -> str:
    from ecsv_recon.pipeline.artifacts import format_frame_ranges

    if not s:
        return ""
    size = s.get("size", ["?", "?"])
    notes = {
        "ingest": lambda: f"{s.get('frames')} frames at {size[0]}x{size[1]}"
                          + (" (size from the clip's disparity, without TTT)" if s.get("size_choice") else ""),
        "poses": lambda: f"{s.get('backend')}: {s.get('posed')} posed"
                         + (f", {s['used']} used (largest tracked segment)" if s.get("used", s.get("posed")) != s.get("posed")
                            else "")
                         + f", lost {format_frame_ranges(s.get('lost_ranges')) or 'none'}",
        "depth": lambda: f"{s.get('backend')}",
        "depth_export": lambda: f"{s.get('frames')} frames ({s.get('depth')}) at {size[0]}x{size[1]}"
                                + (" on the raw plate" if s.get("grid") == "raw" else ""),
        "consistency": lambda: f"{100 * s.get('kept_share', 0):.1f} % pixels kept, {s.get('cloud_points')} points"
                               + (f"; {100 * s['beyond_max_share']:.0f} % beyond {s.get('max_depth') or 0:.1f} m, not fused"
                                  if s.get("beyond_max_share", 0) >= 0.005 else ""),
        "fusion": lambda: f"{s.get('vertices')} vertices, {s.get('triangles')} triangles, "
                          f"voxel {s.get('params', {}).get('voxel_size', 0):.3f} m",
        "flow": lambda: f"{s.get('pairs')} temporal pairs, {s.get('lr_pairs', 0)} left-right",
        "ttt": lambda: (f"{len(s['windows'])} windows (border/inside "
                        f"{s.get('border_consistency', {}).get('ttt', {}).get('ratio', float('nan')):.2f}), "
                        if s.get("windows") else "")
                       + f"{s.get('epochs')} epoch(s), final loss {s.get('final_loss') or float('nan'):.3g}, "
                       f"{s.get('skipped_steps', 0)} step(s) skipped",
        "export": lambda: f"{len(s.get('files', []))} files",
    }
    return notes[name]()


def print_summary(title: str, summary) -> None:
    """The stage table, the outputs and the warnings of a :class:`ecsv_recon.pipeline.RunSummary` on stdout."""
    table = Table(title=title, show_lines=False)
    for col, kw in (("stage", {}), ("status", {}), ("time (s)", {"justify": "right"}), ("result", {})):
        table.add_column(col, **kw)
    for st in summary.stages:
        table.add_row(st.name, st.status, f"{st.seconds:.1f}" if st.status == "ran" else "-", _note(st.name, st.summary))
    console = Console()
    console.print(table)
    fused = any(s.name == "fusion" and s.status in ("ran", "cached") for s in summary.stages)
    mesh = f"; mesh {summary.mesh_vertices} vertices / {summary.mesh_triangles} triangles" if fused else ""
    console.print(f"frames {summary.frames}, posed {summary.frames_posed}{mesh}; total {summary.seconds:.1f} s")
    for k, p in summary.outputs.items():
        console.print(f"  {k:<12} {p}")
    for w in summary.warnings:
        console.print(f"[yellow]warning:[/] {w}")
