"""The ``ttt`` stage: test-time training of the backbone on the clip, in one run or over
windows of frames (``ttt.window > 0``), each window its own task on an engine.

Files::

    RUN/depth/ttt/NNNNNN.npy                depth after TTT, float32 metres (0 below depth.min_depth)
    RUN/ttt/checkpoint.pt, weights_final.pt one run over the clip: epoch checkpoint, final weights
    RUN/ttt/windows/SSSSSS-EEEEEE/          window [S, E): checkpoint.pt, weights.pt, done.json
                                            (its depth maps depth/NNNNNN.npy until the blend is written)

Windows (:mod:`ecsv_recon.ttt.windows`) start from the same weights, so they may run in any
order or at once; a finished window (``done.json`` with this stage key) is reused by a rerun.
The blend of overlapping windows is the stage's depth; the summary gives the temporal
inconsistency at the window borders against inside them.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Config
from ..errors import ConfigError
from ..io.atomic import atomic_path, atomic_write_text
from ..progress import NullProgress, Progress
from ..ttt.windows import Window, blend_depth, blend_weights, border_consistency, plan_windows
from .artifacts import depth_path, load_depth, save_npy, subset_sequence
from .depth_stages import load_model, ttt_inputs
from .rundir import RunDir
from .stages import StageOutput

ENGINES = ("local", "ray")


@dataclass(frozen=True)
class TTTEngine:
    """Where the TTT windows run: ``local`` (one after another in this process) or ``ray``
    (a task per window with ``cpus``/``gpus`` each, on a local instance or the cluster at
    ``address``; the run folder must be on a filesystem every node sees)."""

    name: str = "local"
    address: str | None = None
    cpus: float = 1.0
    gpus: float = 0.0

    def __post_init__(self) -> None:
        if self.name not in ENGINES:
            raise ConfigError(f"unknown engine '{self.name}' (choose {', '.join(ENGINES)})", "engine")
        if self.cpus <= 0 or self.gpus < 0:
            raise ConfigError("a TTT window needs cpus > 0 and gpus >= 0", "engine")


def _train(run: RunDir, cfg: Config, device: str, progress: Progress, resume_tag: str, window: Window | None):
    """Train on the clip (``window`` None) or on one window: ``(TTTResult, the adapted model,
    the trainer's settings at the processing size, the input sequence)``."""
    from ..ttt.trainer import run_ttt

    tcfg, seq, T, flow_seq = ttt_inputs(run, cfg, device)
    model = load_model(cfg, device)
    d0 = lambda frames: np.stack([np.load(depth_path(run, "initial", i)) for i in frames])  # noqa: E731
    result = run_ttt(seq, T, model, tcfg, run.root, progress, flow_seq=flow_seq if flow_seq is not seq else None,
                     d0=d0, resume_tag=resume_tag, window=window)
    return result, model, tcfg, seq


def _infer(model, seq, tcfg, device: str, frames: range) -> Iterator[tuple[int, np.ndarray]]:
    """``(frame, depth)`` of ``frames`` with the adapted ``model`` (metres, working size), on
    ``tcfg.threads`` torch threads where set (so every engine gives the same bits)."""
    from ..ttt.infer import infer_depth, torch_threads

    sub = seq if len(frames) == len(seq) else subset_sequence(seq, list(frames))
    with torch_threads(tcfg.threads):
        for i, (d, _disp) in zip(frames, infer_depth(model, sub, tcfg.size, seq.rig, device, tcfg.min_disparity)):
            yield i, d


def _save_weights(path: Path, state: dict) -> Path:
    import torch

    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    return path


def _result_summary(result) -> dict:
    last = result.epochs[-1] if result.epochs else {}
    return {"epochs": len(result.epochs), "skipped_steps": int(result.skipped_steps),
            "final_loss": float(last.get("loss", float("nan"))) if last else None,
            "losses": [{k: v for k, v in e.items() if v is not None} for e in result.epochs],
            "resumed_from": result.resumed_from, "temporal_pairs": len(result.temporal_pairs),
            "edge_share": {str(k): list(v) for k, v in result.edge_share.items()},
            "seconds": {k: float(v) for k, v in result.timings.items()}, "notes": list(result.notes)}


def window_folder(run_root: str | Path, window: Window) -> Path:
    from ..ttt.plan import window_dir

    return window_dir(run_root, *window)


def _window_done(folder: Path, window: Window, tag: str) -> dict | None:
    """The summary of a finished window with this stage key (its depth maps all there), else None."""
    try:
        rec = json.loads((folder / "done.json").read_text())
    except (OSError, ValueError):
        return None
    if rec.get("tag") != tag or not all((folder / "depth" / f"{i:06d}.npy").is_file() for i in range(*window)):
        return None
    return rec.get("summary")


def train_window(run_root: str, cfg: Config, device: str, window: Window, resume_tag: str,
                 progress: Progress | None = None) -> dict:
    """Train the TTT window ``[start, stop)`` of the run and write its depth maps, weights and
    ``done.json`` into its folder; return its summary. A window already done with this
    ``resume_tag`` is not trained again. Picklable arguments: this is the engines' task."""
    run = RunDir(run_root)
    folder = window_folder(run.root, window)
    done = _window_done(folder, window, resume_tag)
    if done is not None:
        return done
    result, model, tcfg, seq = _train(run, cfg, device, progress or NullProgress(), resume_tag, window)
    _save_weights(folder / "weights.pt", result.state_dict)
    for i, d in _infer(model, seq, tcfg, device, range(*window)):
        save_npy(folder / "depth" / f"{i:06d}.npy", d.astype(np.float32))
    summary = _result_summary(result)
    atomic_write_text(folder / "done.json", json.dumps({"tag": resume_tag, "window": list(window), "summary": summary}))
    return summary


def _ray_window(run_root: str, cfg: Config, device: str, window: Window, tag: str, threads: int) -> dict:
    """The Ray task: one window in its own worker process, torch on ``threads`` threads."""
    import dataclasses

    if not cfg.ttt.threads:
        cfg = dataclasses.replace(cfg, ttt=dataclasses.replace(cfg.ttt, threads=threads))
    return train_window(run_root, cfg, device, window, tag)


def run_windows(run: RunDir, cfg: Config, device: str, windows: list[Window], tag: str, engine: TTTEngine,
                progress: Progress) -> list[dict]:
    """Every window's summary (in window order), trained on ``engine``."""
    if engine.name == "local":
        return [train_window(str(run.root), cfg, device, w, tag, progress) for w in windows]
    return _run_on_ray(run, cfg, device, windows, tag, engine, progress)


def _run_on_ray(run: RunDir, cfg: Config, device: str, windows: list[Window], tag: str, engine: TTTEngine,
                progress: Progress) -> list[dict]:
    from ..batch_ray import import_ray, start_ray

    ray = import_ray()
    started = start_ray(ray, engine.address, None)
    try:
        task = ray.remote(num_cpus=engine.cpus, num_gpus=engine.gpus, max_calls=1, max_retries=0)(_ray_window)
        threads = max(1, int(engine.cpus))
        refs = {task.remote(str(run.root), cfg, device, w, tag, threads): k for k, w in enumerate(windows)}
        out: list[dict | None] = [None] * len(windows)
        progress.start("ttt windows (ray)", len(windows))
        pending = list(refs)
        while pending:  # short waits: a Ctrl-C is seen between them
            done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for ref in done:  # a task's error comes back as an instance of its own type (Ray's wrapper)
                out[refs[ref]] = ray.get(ref)
                progress.advance(1)
        progress.end()
        return out  # type: ignore[return-value]
    finally:
        if started:
            ray.shutdown()


def _blend(run: RunDir, cfg: Config, windows: list[Window], n: int, progress: Progress) -> list[Path]:
    """``RUN/depth/ttt/NNNNNN.npy`` from the windows' maps (:func:`ecsv_recon.ttt.windows.blend_depth`)."""
    weights = blend_weights(windows, n)
    folders = [window_folder(run.root, w) for w in windows]
    files = []
    progress.start("ttt blend", n)
    for i in range(n):
        ks = [k for k in range(len(windows)) if weights[k, i] > 0]
        d = blend_depth([np.load(folders[k] / "depth" / f"{i:06d}.npy") for k in ks], weights[ks, i])
        p = depth_path(run, "ttt", i)
        save_npy(p, np.where(d >= cfg.depth.min_depth, d, 0).astype(np.float32))
        files.append(p)
        progress.advance(1)
    progress.end()
    return files


def _border_figures(run: RunDir, cfg: Config, T: np.ndarray, K: np.ndarray, windows: list[Window], n: int) -> dict:
    """Temporal inconsistency at the window borders and inside, before (D^0) and after TTT."""
    from ..ttt.data import MapSequence

    out = {}
    for kind in ("initial", "ttt"):
        maps = MapSequence(n, lambda i, k=kind: load_depth(run, k, i, cfg.depth.min_depth))
        out[kind] = border_consistency(maps, T, K, windows)
    return out


FEW_EPOCHS = 5
"""Fewer epochs than this without ``lr_warmup`` get a warning: their depth can be worse than
D^0 (docs/depth_ttt.md, "Warm-up")."""


def test_time_training(run: RunDir, cfg: Config, device: str = "cpu", progress: Progress | None = None,
                       resume_tag: str = "", engine: TTTEngine | None = None) -> StageOutput:
    """Fine-tune the backbone on this sequence (:func:`ecsv_recon.ttt.run_ttt`, starting from
    the depth stage's D^0) and write the adapted depth ``RUN/depth/ttt/NNNNNN.npy``.

    ``ttt.window`` 0 (or at least the clip's length): one run, ``RUN/ttt/weights_final.pt``;
    its last epoch checkpoint is resumed when written with the same ``resume_tag`` (the
    runner passes the stage key, so changed poses, flow or D^0 train afresh). Otherwise the
    windows of :func:`ecsv_recon.ttt.windows.plan_windows` run on ``engine`` (default local)
    and their depth is blended.
    """
    progress = progress or NullProgress()
    tcfg, seq, T, _ = ttt_inputs(run, cfg, device)
    if tcfg.epochs is not None and 0 < tcfg.epochs < FEW_EPOCHS and tcfg.step_budget == 0 and tcfg.lr_warmup == 0:
        progress.warn(f"TTT with {tcfg.epochs} epoch(s) and no warm-up: the first epochs move the depth away from D^0 "
                      "before later ones improve it (a 12-frame room: AbsRel 0.093 -> 0.113 after 1 epoch, 0.094 after "
                      "3); leave the epochs at the default (20, more on a short clip), --set ttt.lr_warmup=12, "
                      "or --no-ttt for depth without it")
    n = len(seq)
    windows = plan_windows(n, tcfg.window, tcfg.window_overlap)
    if len(windows) == 1:
        return _whole_clip(run, cfg, device, progress, resume_tag)
    summaries = run_windows(run, cfg, device, windows, resume_tag, engine or TTTEngine(), progress)
    files = _blend(run, cfg, windows, n, progress)
    for w in windows:  # blended: the windows' maps are no longer needed (done.json and weights stay)
        folder = window_folder(run.root, w)
        shutil.rmtree(folder / "depth", ignore_errors=True)
        files += [folder / "weights.pt", folder / "done.json"]
    losses = [s["final_loss"] for s in summaries if s.get("final_loss") is not None]
    summary = {"epochs": max((s["epochs"] for s in summaries), default=0),
               "skipped_steps": sum(int(s["skipped_steps"]) for s in summaries),
               "final_loss": float(np.mean(losses)) if losses else None,
               "windows": [list(w) for w in windows], "window_summaries": summaries,
               "temporal_pairs": sum(int(s["temporal_pairs"]) for s in summaries),
               "border_consistency": _border_figures(run, cfg, T, seq.rig.K_left, windows, n),
               "notes": sorted({x for s in summaries for x in s.get("notes", [])})}
    return StageOutput(files, summary)


def _whole_clip(run: RunDir, cfg: Config, device: str, progress: Progress, resume_tag: str) -> StageOutput:
    result, model, tcfg, seq = _train(run, cfg, device, progress, resume_tag, None)
    files: list[Path] = [_save_weights(run.path("ttt", "weights_final.pt"), result.state_dict)]
    progress.start("depth (after TTT)", len(seq))
    for i, d in _infer(model, seq, tcfg, device, range(len(seq))):
        p = depth_path(run, "ttt", i)
        save_npy(p, np.where(np.isfinite(d) & (d >= cfg.depth.min_depth), d, 0).astype(np.float32))
        files.append(p)
        progress.advance(1)
    progress.end()
    return StageOutput(files, _result_summary(result))

