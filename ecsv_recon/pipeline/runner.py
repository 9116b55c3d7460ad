"""Runs the stages in order, skipping those whose inputs, config and code are unchanged.

A stage's key is the hash of: its name, its code version (package version + a per-stage
number bumped when its outputs change meaning), the config sections it reads, and the
output digests of the stages it depends on (for ``ingest``: the source folder's listing,
see :func:`ecsv_recon.pipeline.rundir.listing_digest`). It is skipped when the completion
record in ``RUN/stages/`` has that key and its outputs are intact. ``force`` reruns the
named stages and every stage downstream of them.
"""

from __future__ import annotations

import copy
import dataclasses
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .. import __version__
from ..config import Config, check_config, dump_yaml, resolve_backend
from ..errors import ConfigError
from ..io.atomic import atomic_write_text
from ..progress import NullProgress, Progress, WarningRecorder
from ..ttt.config import FLOW_KEYS, without_later_settings_off
from . import depth_stages as DS
from . import fusion_stages as FS
from . import stages as S
from .artifacts import STAGES
from .rundir import RunDir, hash_json, listing_digest
from .sizing import resolve_size
from .ttt_stage import TTTEngine, test_time_training

#: Bump a stage's number when its outputs change meaning for the same inputs and config
#: (not for changed defaults: every config value, default or not, is in the stage key).
STAGE_CODE_VERSION = {"ingest": 3, "poses": 3, "flow": 6, "depth": 4, "ttt": 5, "depth_export": 11,
                      "consistency": 5, "fusion": 9, "export": 9}
POSE_BACKEND_CODE_VERSION = {"gt": 4, "file": 5}
"""The poses stage's number for backends whose code changed alone (a pose file's gaps: one
segment since 4; a file of a rig rectified on the fly describes its raw camera since 5), so
cached SLAM runs, whose rerun would give other poses, stay cached."""


@dataclass
class StageReport:
    """How one stage went in this call: ``ran``, ``cached`` (reused) or ``disabled``."""

    name: str
    status: str
    seconds: float
    summary: dict = field(default_factory=dict)


@dataclass
class RunSummary:
    """Result of :func:`run_pipeline`."""

    run_dir: Path
    stages: list[StageReport]
    seconds: float
    frames: int
    frames_posed: int
    mesh_vertices: int
    mesh_triangles: int
    kept_share: float
    outputs: dict[str, Path]
    warnings: list[str]

    def stage(self, name: str) -> StageReport:
        return next(s for s in self.stages if s.name == name)


def _enabled(cfg: Config) -> dict[str, bool]:
    return {s: True for s in STAGES} | {"ttt": cfg.ttt.enabled, "flow": cfg.ttt.enabled and cfg.flow.enabled,
                                        "depth_export": cfg.export.depth}


def _deps(cfg: Config) -> dict[str, list[str]]:
    en = _enabled(cfg)
    depth_src = ["depth"] + (["ttt"] if en["ttt"] else [])
    return {
        "ingest": [],
        "poses": ["ingest"],
        "flow": ["ingest", "poses"],
        "depth": ["ingest"],
        "ttt": ["ingest", "poses", "depth"] + (["flow"] if en["flow"] else []),
        "depth_export": ["ingest", "poses"] + depth_src + (["flow"] if en["flow"] else []),
        "consistency": ["ingest", "poses"] + depth_src,
        "fusion": ["ingest", "poses", "consistency"] + depth_src,
        "export": ["ingest", "poses", "consistency", "fusion"] + depth_src + (["depth_export"] if en["depth_export"]
                                                                               else []),
    }


#: Config sections whose values (all of them, defaults included) enter each stage's key.
DEPTH_EXPORT_KEYS = ("depth", "depth_npy", "depth_resolution", "images", "min_confidence", "stereo_guide")
"""The ``export`` settings the depth export reads (the rest are the export stage's)."""

_STAGE_SECTIONS = {
    "ingest": ["ingest"], "poses": ["poses"], "flow": ["flow"], "depth": ["depth"], "ttt": ["ttt", "depth"],
    "depth_export": ["depth"], "consistency": ["consistency", "depth"], "fusion": ["fusion", "depth"],
    "export": ["export", "ttt"],
}


def _stage_config(cfg: Config, name: str, grid_device: str, torch_device: str) -> dict:
    d = dataclasses.asdict(cfg)
    out = {k: d[k] for k in _STAGE_SECTIONS[name]}
    if name == "depth":  # D^0 of a learned net is f B / max(d, ttt.min_disparity)
        out["min_disparity"] = d["ttt"]["min_disparity"]
    if name in ("flow", "depth_export"):  # only the settings of the flow it reads
        out["ttt"] = without_later_settings_off({k: d["ttt"][k] for k in ("enabled", *FLOW_KEYS)})
    if name == "depth_export":
        out["export"] = {k: d["export"][k] for k in DEPTH_EXPORT_KEYS}
    if name == "consistency":
        out["fusion"] = {k: d["fusion"][k] for k in ("depth_max", "max_rel_error", "scene_share")}
    if name == "fusion":
        out["mesh_formats"] = d["export"]["mesh_formats"]
        out["fusion"]["device"] = grid_device
    if name in ("depth", "ttt"):  # the networks' results depend (in the last bits) on the device
        out["device"] = torch_device
    return out


def downstream(cfg: Config, names: list[str]) -> list[str]:
    """``names`` and every enabled stage that depends on them, in pipeline order."""
    deps = _deps(cfg)
    en = _enabled(cfg)
    hit = set(names)
    for s in STAGES:
        if any(d in hit for d in deps[s]):
            hit.add(s)
    return [s for s in STAGES if s in hit and (en[s] or s in names)]


def _check_request(source: Path, force: list[str], until: str | None) -> list[str]:
    """``force`` with ``all`` expanded; ConfigError for an unknown stage, InputError for a bad source."""
    from ..errors import InputError

    force = list(STAGES) if "all" in force else list(force)
    for s in force + ([until] if until else []):
        if s not in STAGES:
            raise ConfigError(f"unknown stage '{s}' (stages: {', '.join(STAGES)})")
    if not source.is_dir():  # before creating the run folder
        raise InputError("sequence folder not found" if not source.exists() else "not a folder", source)
    return force


def run_pipeline(
    source: str | Path,
    run_dir: str | Path,
    cfg: Config,
    progress: Progress | None = None,
    force: list[str] | None = None,
    device: str | None = None,
    until: str | None = None,
    engine: TTTEngine | None = None,
) -> RunSummary:
    """Run (or resume) the pipeline on ``source`` into ``run_dir``.

    Args:
        cfg: the resolved config (saved as ``RUN/config.yaml``).
        force: stage names (or ``all``) to rerun; their downstream stages rerun too.
        device: ``cpu`` or ``cuda`` for the networks and the voxel grid (None: ``ttt.device``
            for the networks, ``fusion.device`` for the grid).
        until: stop after this stage.
        engine: where the TTT windows run (``ttt.window > 0``; default one after another here).
    Raises:
        ConfigError: a setting out of range or unknown (:func:`check_config`), an unknown stage name
            in ``force`` / ``until``; OutputError: bad run dir;
        InputError: bad sequence.
    """
    progress = WarningRecorder(progress or NullProgress())
    t_start = time.perf_counter()
    cfg = check_config(resolve_backend(copy.deepcopy(cfg)))
    source = Path(source)
    force = _check_request(source, list(force or []), until)
    torch_device = "cuda" if str(device or cfg.ttt.device).startswith("cuda") else "cpu"
    size_choice = resolve_size(cfg, source, torch_device)
    run = RunDir(run_dir, str(source.resolve()))
    with run.lock():  # one writer per run folder
        run.remove_temporaries()  # what an interrupted run was writing; its stage reruns
        atomic_write_text(run.path("config.yaml"), dump_yaml(cfg))
        grid_device = device or cfg.fusion.device
        en, deps = _enabled(cfg), _deps(cfg)
        # depth without TTT (``depth --no-ttt``) reads no pose: a backend that refuses the clip must not stop it
        poses_needed = en["ttt"] or until is None or STAGES.index(until) > STAGES.index("depth_export")
        forced = set(downstream(cfg, force)) if force else set()
        if "ttt" in force:  # a forced TTT trains afresh instead of resuming its last checkpoint or windows
            run.path("ttt", "checkpoint.pt").unlink(missing_ok=True)
            shutil.rmtree(run.path("ttt", "windows"), ignore_errors=True)
        key_of: dict[str, str] = {}
        fns: dict[str, Callable[[], S.StageOutput]] = {
            "ingest": lambda: S.ingest(source, run, cfg.ingest, progress,
                                       size_choice.describe() if size_choice else None),
            "poses": lambda: S.estimate_poses_stage(run, cfg.poses, progress, required=poses_needed),
            "flow": lambda: DS.compute_flow(run, cfg, torch_device, progress),
            "depth": lambda: DS.initial_depth(run, cfg, torch_device, progress),
            "ttt": lambda: test_time_training(run, cfg, torch_device, progress, key_of["ttt"], engine),
            "depth_export": lambda: DS.export_depth_stage(run, cfg, torch_device, progress),
            "consistency": lambda: FS.consistency_stage(run, cfg, progress),
            "fusion": lambda: FS.fusion_stage(run, cfg, grid_device, progress),
            "export": lambda: FS.export_stage(run, cfg, progress),
        }
        digests: dict[str, str] = {}
        reports: list[StageReport] = []
        for name in STAGES:
            if not en[name]:
                reports.append(StageReport(name, "disabled", 0.0))
            else:
                inputs = {d: digests[d] for d in deps[name]}
                if name == "ingest":
                    inputs["source"] = str(source.resolve())
                    inputs["listing"] = listing_digest(source)
                version = (POSE_BACKEND_CODE_VERSION.get(cfg.poses.backend, STAGE_CODE_VERSION[name])
                           if name == "poses" else STAGE_CODE_VERSION[name])
                code = f"{__version__}+{version}"
                conf = _stage_config(cfg, name, grid_device, torch_device)
                key_of[name] = hash_json({"stage": name, "code": code, "config": conf, "inputs": inputs})
                retry = name == "poses" and poses_needed and _poses_were_refused(run)  # by a run that needed none
                report, digests[name] = _run_stage(run, name, key_of[name], code, conf, inputs, fns[name], progress,
                                                   reuse=name not in forced and not retry)
                reports.append(report)
            if until == name:
                break
        return _summary(run, reports, time.perf_counter() - t_start, progress)


def _poses_were_refused(run: RunDir) -> bool:
    """Whether the recorded poses stage went on without poses when the backend refused the clip
    (a run that read none, ``depth --no-ttt``): a run that needs poses tries again."""
    record = run.read_record("poses")
    return record is not None and bool(record.summary.get("refused"))


def _run_stage(run: RunDir, name: str, key: str, code: str, conf: dict, inputs: dict,
               fn: Callable[[], S.StageOutput], progress: WarningRecorder, reuse: bool = True
               ) -> tuple[StageReport, str]:
    """Reuse the stage's record when it is current (and ``reuse``), else run ``fn`` and record
    it: (report, output digest). Outputs of the stage's previous run that this run did not
    write again (frames of a longer selection, say) are removed, so no folder mixes runs. The
    stage's warnings are kept in its record and given again when it is reused."""
    rec = run.record_is_current(name, key) if reuse else None
    if rec is not None:
        progress.start(f"{name} (reused)", 0)
        progress.end()
        for message in rec.summary.get("warnings", []):
            progress.warn(message)
        progress.take()
        return StageReport(name, "cached", 0.0, rec.summary), rec.digest
    run.invalidate(name)
    if name != "export":
        run.retire_report()
    progress.take()
    t0 = time.perf_counter()
    progress.begin_stage(name)
    try:
        out = fn()
    except Exception as exc:
        exc.ecsv_stage = name  # which stage failed, for callers that report it (batch)
        raise
    secs = time.perf_counter() - t0
    warnings = progress.take()
    if warnings:
        out.summary["warnings"] = warnings
    run.remove_previous_outputs(name, out.files)
    rec = run.write_record(name, key, code, conf, inputs, out.files, secs, out.summary)
    return StageReport(name, "ran", secs, out.summary), rec.digest


def _summary(run: RunDir, reports: list[StageReport], seconds: float, progress: Progress) -> RunSummary:
    def summ(name: str) -> dict:
        r = run.read_record(name)
        return r.summary if r else {}

    poses, fusion, cons = summ("poses"), summ("fusion"), summ("consistency")
    current = {r.name for r in reports if r.status in ("ran", "cached")} | {"config"}
    outputs = {k: run.path(v) for k, (stage, v) in {  # only what a stage of this call stands behind
        "mesh": ("fusion", "mesh.ply"), "cloud": ("consistency", "cloud.ply"), "report": ("export", "report.html"),
        "poses_tum": ("export", "export/poses_tum.txt"), "poses_kitti": ("export", "export/poses_kitti.txt"),
        "depth": ("depth_export", "export/depth"), "colmap": ("export", "export/colmap"),
        "transforms": ("export", "transforms.json"), "config": ("config", "config.yaml")}.items()
        if stage in current and run.path(v).exists()}
    warnings = list(getattr(progress, "warnings", []))
    return RunSummary(run.root, reports, seconds, int(summ("ingest").get("frames", 0)),
                      int(poses.get("posed", 0)), int(fusion.get("vertices", 0)), int(fusion.get("triangles", 0)),
                      float(cons.get("kept_share", 0.0)), outputs, warnings)
