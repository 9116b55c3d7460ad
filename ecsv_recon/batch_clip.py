"""One clip of a batch: run the pipeline into its run folder and say how it went
(:class:`ClipResult`, an entry of ``OUT/batch.json``), whichever engine runs it.
"""

from __future__ import annotations

import json
import os
import re
import socket
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import Config
from .errors import UserError, as_user_error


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




def run_clip(source: str | Path, run_dir: str | Path, cfg: Config, device: str | None = None) -> ClipResult:
    """Run the pipeline on one clip and describe the outcome; never raises for a failing clip
    (``KeyboardInterrupt`` and ``SystemExit`` pass through)."""

    from .pipeline import run_pipeline

    source, run_dir = Path(source), Path(run_dir)
    res = ClipResult(run_dir.name, str(source), str(run_dir), "failed", worker=f"{socket.gethostname()}:{os.getpid()}")
    t0 = time.perf_counter()
    try:
        summary = run_pipeline(source, run_dir, cfg, None, device=device)
    except Exception as exc:  # noqa: BLE001 - a failing clip is reported, the batch goes on
        interrupt = _interrupt_in_chain(exc)
        if interrupt is not None:  # a Ctrl-C a library turned into its own error (Open3D's import: ImportError)
            raise interrupt from None
        res.seconds = time.perf_counter() - t0
        res.stage = getattr(exc, "ecsv_stage", "setup")  # raised before any stage ran: setup
        res.error = _one_line(exc)
        res.frames, res.frames_posed = counts_so_far(run_dir)
        if as_user_error(exc) is None:  # a bug's traceback is kept; a user error's one line says it all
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


def _interrupt_in_chain(exc: BaseException) -> KeyboardInterrupt | None:
    """The ``KeyboardInterrupt`` that ``exc`` was raised from or while handling, if any."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, KeyboardInterrupt):
            return cur
        seen.add(id(cur))
        cur = cur.__cause__ or cur.__context__
    return None


def counts_so_far(run_dir: Path) -> tuple[int, int]:
    """(frames ingested, frames posed) of a run that stopped: from the records of the stages
    that finished (0 where they did not)."""
    from .pipeline.rundir import RunDir

    if not (run_dir / "run.json").is_file():
        return 0, 0
    try:
        run = RunDir(run_dir)
    except UserError:  # the folder itself is what failed (another version, unwritable)
        return 0, 0
    ingest, poses = run.read_record("ingest"), run.read_record("poses")
    return (int(ingest.summary.get("frames", 0)) if ingest else 0), (int(poses.summary.get("posed", 0)) if poses else 0)


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (terminal colour codes of Open3D's errors removed)."""
    user = as_user_error(exc)
    text = str(user) if user is not None else f"{type(exc).__name__}: {exc}"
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
