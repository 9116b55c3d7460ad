"""Many clips through the pipeline: one run folder per clip, on Ray or one after another.

:func:`run_batch` runs :func:`ecsv_recon.pipeline.run_pipeline` (what ``ecsv-recon fuse``
runs) on each clip into ``OUT/<clip folder name>/``, a normal run folder, so a rerun with the
same settings reuses every finished stage through the pipeline's stage cache. Engines:

- ``ray``: one Ray task per clip with ``num_cpus`` / ``num_gpus`` declared per task and
  ``max_calls=1``, so each clip runs in a fresh worker process (its torch / Open3D memory
  is returned when it ends). A local Ray instance is started (``ray.init(num_cpus=...)``)
  unless ``address`` names an existing cluster or Ray is already initialised in this
  process. Each clip's torch uses ``cpus_per_clip`` threads.
- ``local``: the clips one after another in this process (no Ray needed).

A clip that fails (bad input, a crash of its worker) is recorded with the stage it failed in
and the message; the other clips go on. ``OUT/batch.json`` (atomic) is rewritten after every
finished clip: per clip its status (``ok`` / ``failed``), error, frames, ATE against GT
poses, depth metrics against GT depth, mesh size and seconds (see :class:`ClipResult`).
Library code: no printing; progress goes to a :class:`~ecsv_recon.progress.Progress`
(one item per finished clip) and each result to ``on_result``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import Config
from .errors import ConfigError, OutputError, UserError
from .io.atomic import atomic_write_text
from .progress import NullProgress, Progress

ENGINES = ("local", "ray")
BATCH_FORMAT_VERSION = 1
RAY_MISSING = ("the ray engine needs Ray, which is not installed: pip install 'ecsv-recon[ray]' "
               "(or run the clips one after another with the local engine)")


class RayMissingError(ConfigError):
    """``engine='ray'`` but the ``ray`` package cannot be imported."""


@dataclass
class ClipResult:
    """How one clip went (one entry of ``OUT/batch.json``)."""

    clip: str
    """The clip's folder name (= its run folder's name under ``OUT``)."""
    source: str
    run_dir: str
    status: str
    """``ok`` or ``failed``."""
    stage: str | None = None
    """The stage a failed clip stopped in (``setup`` when it failed before the first stage)."""
    error: str | None = None
    """One-line message of a failed clip."""
    traceback: str | None = None
    """Traceback of a failure that is not a user error (a bug or a crash)."""
    frames: int = 0
    frames_posed: int = 0
    ate_rmse_m: float | None = None
    """SE3-aligned ATE RMSE against GT poses (None without GT or when the poses are the GT)."""
    depth: dict | None = None
    """Final depth vs GT depth (``kind``, ``abs_rel``, ``rmse_m``, ``delta_lt_1.25``, ``pixels``), or None."""
    mesh_vertices: int = 0
    mesh_triangles: int = 0
    seconds: float = 0.0
    stages: dict[str, str] = field(default_factory=dict)
    """Stage name -> ``ran`` / ``cached`` / ``disabled`` (empty for a failed clip)."""
    warnings: list[str] = field(default_factory=list)
    """The pipeline's warnings for this clip (what ``fuse`` prints in yellow)."""
    worker: str | None = None
    """``host:pid`` of the process that ran the clip."""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass
class BatchResult:
    """Result of :func:`run_batch`; :meth:`to_dict` is the content of ``OUT/batch.json``."""

    out: Path
    engine: str
    address: str | None
    clips: list[ClipResult]
    total: int
    seconds: float
    resources: dict = field(default_factory=dict)

    @property
    def failed(self) -> list[ClipResult]:
        return [c for c in self.clips if not c.ok]

    def to_dict(self) -> dict:
        return {"format_version": BATCH_FORMAT_VERSION, "engine": self.engine, "address": self.address,
                "resources_per_clip": self.resources, "total": self.total, "done": len(self.clips),
                "ok": sum(c.ok for c in self.clips), "failed": len(self.failed), "seconds": self.seconds,
                "clips": [dataclasses.asdict(c) for c in self.clips]}


def clip_names(sources: Sequence[str | Path]) -> list[str]:
    """The run-folder name of each clip (its folder's name).

    Raises:
        ConfigError: no clip, or two clips with the same folder name (they would share a run folder).
    """
    if not sources:
        raise ConfigError("no clip given")
    names = [_absolute(s).name for s in sources]
    seen: dict[str, str] = {}
    for name, src in zip(names, sources):
        if not name:
            raise ConfigError(f"clip '{src}' has no folder name to name its run folder")
        if name in seen:
            raise ConfigError(f"clips '{seen[name]}' and '{src}' have the same folder name '{name}'; their runs "
                              "would share OUT/" + name + "/ (run them in separate batches or rename a folder)")
        seen[name] = str(src)
    return names


def _absolute(path: str | Path) -> Path:
    """``path`` made absolute and normalised, symlinks kept (a linked clip keeps its link's name)."""
    return Path(os.path.abspath(path))


def run_batch(
    sources: Sequence[str | Path],
    out: str | Path,
    cfg: Config,
    engine: str = "ray",
    address: str | None = None,
    cpus_per_clip: float = 1.0,
    gpus_per_clip: float = 0.0,
    device: str | None = None,
    num_cpus: int | None = None,
    progress: Progress | None = None,
    on_result: Callable[[ClipResult], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
) -> BatchResult:
    """Run the pipeline on each clip into ``out/<clip folder name>/``; write ``out/batch.json``.

    Args:
        cfg: the resolved config, the same for every clip.
        engine: ``ray`` (one task per clip) or ``local`` (one after another in this process).
        address: an existing Ray cluster (``ray.init(address=...)``, e.g. ``auto`` or
            ``ray://head:10001``); None: ``RAY_ADDRESS`` if set, else a local instance is
            started (unless Ray is initialised in this process already: then that one is used).
        cpus_per_clip, gpus_per_clip: the resources each clip's Ray task declares.
        device: ``cpu`` / ``cuda`` for the networks and the voxel grid (as ``fuse --device``).
        num_cpus: CPUs of the local Ray instance (default: the CPUs this process may use).
        on_result: called in this process with each clip's result as it finishes.
        cancelled: polled between clips; True stops the batch (raises KeyboardInterrupt).
    Raises:
        ConfigError: duplicate clip names, an unknown engine, resources no node has;
        RayMissingError: engine ``ray`` without Ray; OutputError: ``out`` is a run folder.
        Failures of single clips are not raised: they are in the result.
    """
    if engine not in ENGINES:
        raise ConfigError(f"unknown engine '{engine}' ({', '.join(ENGINES)})", "engine")
    if cpus_per_clip <= 0 or gpus_per_clip < 0:
        raise ConfigError("resources per clip must be > 0 CPUs and >= 0 GPUs", "cpus_per_clip")
    names = clip_names(sources)
    out = _absolute(out)
    if engine == "ray":
        address = address or os.environ.get("RAY_ADDRESS") or None  # as ray.init does (e.g. `ray job submit`)
    if (out / "run.json").is_file():
        raise OutputError("is a run folder; batch's -o is a folder that holds one run folder per clip", out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create the batch folder ({exc.strerror})", out) from None
    jobs = [(_absolute(s), out / n) for s, n in zip(sources, names)]
    progress = progress or NullProgress()
    resources = {"cpus": cpus_per_clip, "gpus": gpus_per_clip} if engine == "ray" else {}
    result = BatchResult(out, engine, address, [], len(jobs), 0.0, resources)
    t0 = time.perf_counter()

    def finished(res: ClipResult) -> None:
        result.clips.append(res)
        result.seconds = time.perf_counter() - t0
        write_batch_json(result)
        progress.advance(1, failed=len(result.failed))
        if on_result is not None:
            on_result(res)

    if engine == "local":
        progress.start("batch", len(jobs))
        for src, run_dir in jobs:
            if cancelled is not None and cancelled():
                raise KeyboardInterrupt
            finished(run_clip(src, run_dir, cfg, device))
    else:
        from .batch_ray import _run_on_ray

        _run_on_ray(jobs, cfg, address, cpus_per_clip, gpus_per_clip, device, num_cpus, progress, finished,
                    cancelled)
    progress.end()
    order = {str(r): i for i, (_, r) in enumerate(jobs)}
    result.clips.sort(key=lambda c: order[c.run_dir])
    result.seconds = time.perf_counter() - t0
    write_batch_json(result)
    return result


def write_batch_json(result: BatchResult) -> Path:
    """``OUT/batch.json`` (atomic)."""
    path = result.out / "batch.json"
    atomic_write_text(path, json.dumps(result.to_dict(), indent=1, default=_json_default) + "\n")
    return path


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


# -- one clip ------------------------------------------------------------------------------


def run_clip(source: str | Path, run_dir: str | Path, cfg: Config, device: str | None = None) -> ClipResult:
    """Run the pipeline on one clip and describe the outcome; never raises for a failing clip
    (``KeyboardInterrupt`` and ``SystemExit`` pass through)."""
    import socket

    from .pipeline import run_pipeline

    source, run_dir = Path(source), Path(run_dir)
    res = ClipResult(run_dir.name, str(source), str(run_dir), "failed", worker=f"{socket.gethostname()}:{os.getpid()}")
    t0 = time.perf_counter()
    try:
        summary = run_pipeline(source, run_dir, cfg, None, device=device)
    except Exception as exc:  # noqa: BLE001 - a failing clip is reported, the batch goes on
        res.seconds = time.perf_counter() - t0
        res.stage = failed_stage(run_dir, cfg)
        res.error = _one_line(exc)
        if not isinstance(exc, UserError):
            res.traceback = traceback.format_exc()
        return res
    res.status = "ok"
    res.seconds = time.perf_counter() - t0
    res.frames, res.frames_posed = summary.frames, summary.frames_posed
    res.mesh_vertices, res.mesh_triangles = summary.mesh_vertices, summary.mesh_triangles
    res.stages = {s.name: s.status for s in summary.stages}
    res.warnings = list(summary.warnings)
    try:
        res.ate_rmse_m, res.depth = clip_metrics(run_dir, cfg)
    except Exception as exc:  # noqa: BLE001 - a metric failing must not fail a finished clip
        res.error = f"metrics not computed: {_one_line(exc)}"
    return res


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (terminal colour codes of Open3D's errors removed)."""
    text = str(exc) if isinstance(exc, UserError) else f"{type(exc).__name__}: {exc}"
    return " ".join(_ANSI.sub("", text).split()) or type(exc).__name__


def failed_stage(run_dir: Path, cfg: Config) -> str:
    """The stage a failed run stopped in: the first enabled stage without a completion record
    (the runner removes a stage's record before running it and writes it only after its
    outputs); ``setup`` when the run folder was never made (bad source or output folder)."""
    from .pipeline.runner import downstream

    stages_dir = Path(run_dir) / "stages"
    if not stages_dir.is_dir():
        return "setup"
    for s in downstream(cfg, ["ingest"]):  # every enabled stage, in order
        if not (stages_dir / f"{s}.json").is_file():
            return s
    return "export"


def clip_metrics(run_dir: Path, cfg: Config) -> tuple[float | None, dict | None]:
    """(ATE RMSE in metres, final-depth metrics) of a finished run against its GT.

    From ``report.json`` when the report was written (``export.report``), else computed
    here: :func:`ecsv_recon.traj.evaluate.evaluate` (SE3, by index) of the used poses, and
    :class:`ecsv_recon.metrics.depth.DepthErrorSums` of the final depth over every frame,
    GT within fusion's ``depth_max`` (the report's rules).
    """
    from .pipeline.artifacts import final_depth_kind, load_depth, load_input, load_poses
    from .pipeline.rundir import RunDir

    run = RunDir(run_dir)
    kind = final_depth_kind(run, cfg.ttt.enabled)
    report = run.path("report.json")
    if report.is_file():
        m = json.loads(report.read_text())
        ate = (m.get("poses") or {}).get("ape_translation_m", {}) or {}
        dm = (m.get("depth") or {}).get(kind) or None
        depth = None
        if dm:
            depth = {"kind": kind, **{k: dm[k] for k in ("abs_rel", "rmse_m", "delta_lt_1.25", "pixels") if k in dm}}
        return ate.get("rmse"), depth
    seq, poses = load_input(run), load_poses(run)
    ate = None
    if seq.gt_poses is not None and poses.backend != "gt" and poses.use.sum() >= 2:
        from .traj.evaluate import evaluate
        from .traj.io import Trajectory

        est = np.where(poses.use[:, None, None], poses.T_wc, np.nan)
        rep = evaluate(Trajectory.from_poses(est, seq.timestamps, "estimate"),
                       Trajectory.from_poses(seq.gt_poses, seq.timestamps, "gt"), align="se3", associate="index")
        ate = float(rep.ape_trans_m.rmse)
    depth = None
    if seq.gt_depth_paths is not None:
        from .metrics.depth import DepthErrorSums

        depth_max = json.loads(run.path("fusion", "summary.json").read_text())["params"]["depth_max"]
        sums = DepthErrorSums(depth_max, min_depth=0.0)
        for i in range(len(seq)):
            sums.add(load_depth(run, kind, i), seq.gt_depth(i))
        e = sums.result()
        if e.n:
            depth = {"kind": kind, "abs_rel": e.abs_rel, "rmse_m": e.rmse, "delta_lt_1.25": e.delta_acc_1,
                     "pixels": e.n}
    return ate, depth
