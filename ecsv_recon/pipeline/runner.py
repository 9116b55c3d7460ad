"""Runs the stages in order, skipping those whose inputs, config and code are unchanged.

A stage's key is the hash of: its name, its code version (package version + a per-stage
number bumped when its outputs change meaning), the config sections it reads, and the
output digests of the stages it depends on (for ``ingest``: the source folder's listing,
see :func:`ecsv_recon.pipeline.rundir.listing_digest`). It is skipped when the completion
record in ``RUN/stages/`` has that key and its outputs are intact. ``force`` reruns the
named stages and every stage downstream of them.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .. import __version__
from ..config import Config, dump_yaml
from ..errors import ConfigError
from ..io.atomic import atomic_write_text
from ..progress import NullProgress, Progress
from . import stages as S
from .rundir import RunDir, hash_json, listing_digest

#: Bump a stage's number when its outputs change meaning for the same inputs and config.
STAGE_CODE_VERSION = {"ingest": 2, "poses": 2, "flow": 2, "depth": 1, "ttt": 4, "consistency": 1,
                      "fusion": 2, "export": 2}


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
    return {s: True for s in S.STAGES} | {"ttt": cfg.ttt.enabled, "flow": cfg.ttt.enabled and cfg.flow.enabled}


def _deps(cfg: Config) -> dict[str, list[str]]:
    en = _enabled(cfg)
    depth_src = ["depth"] + (["ttt"] if en["ttt"] else [])
    return {
        "ingest": [],
        "poses": ["ingest"],
        "flow": ["ingest", "poses"],
        "depth": ["ingest"],
        "ttt": ["ingest", "poses", "depth"] + (["flow"] if en["flow"] else []),
        "consistency": ["ingest", "poses"] + depth_src,
        "fusion": ["ingest", "poses", "consistency"] + depth_src,
        "export": ["ingest", "poses", "consistency", "fusion"] + depth_src,
    }


def _stage_config(cfg: Config, name: str, device: str) -> dict:
    d = dataclasses.asdict(cfg)
    pick = {
        "ingest": ["ingest"], "poses": ["poses"], "flow": ["ttt", "flow"], "depth": ["depth"],
        "ttt": ["ttt", "depth"], "consistency": ["consistency"], "fusion": ["fusion"], "export": ["export"],
    }[name]
    out = {k: d[k] for k in pick}
    if name == "consistency":
        out["fusion"] = {k: d["fusion"][k] for k in ("depth_max", "max_rel_error")}
    if name == "fusion":
        out["mesh_formats"] = d["export"]["mesh_formats"]
        out["fusion"]["device"] = device or d["fusion"]["device"]
    return out


def downstream(cfg: Config, names: list[str]) -> list[str]:
    """``names`` and every enabled stage that depends on them, in pipeline order."""
    deps = _deps(cfg)
    en = _enabled(cfg)
    hit = set(names)
    for s in S.STAGES:
        if any(d in hit for d in deps[s]):
            hit.add(s)
    return [s for s in S.STAGES if s in hit and (en[s] or s in names)]


def run_pipeline(
    source: str | Path,
    run_dir: str | Path,
    cfg: Config,
    progress: Progress | None = None,
    force: list[str] | None = None,
    device: str | None = None,
    until: str | None = None,
) -> RunSummary:
    """Run (or resume) the pipeline on ``source`` into ``run_dir``.

    Args:
        cfg: the resolved config (saved as ``RUN/config.yaml``).
        force: stage names (or ``all``) to rerun; their downstream stages rerun too.
        device: ``cpu`` or ``cuda`` for the networks and the voxel grid (None: config).
        until: stop after this stage.
    Raises:
        ConfigError: unknown stage name in ``force`` / ``until``; OutputError: bad run dir;
        InputError: bad sequence.
    """
    progress = progress or NullProgress()
    t_start = time.perf_counter()
    force = list(force or [])
    if "all" in force:
        force = list(S.STAGES)
    for s in force + ([until] if until else []):
        if s not in S.STAGES:
            raise ConfigError(f"unknown stage '{s}' (stages: {', '.join(S.STAGES)})", "--force")
    source = Path(source)
    if not source.is_dir():  # before creating the run folder
        from ..errors import InputError

        raise InputError("sequence folder not found" if not source.exists() else "not a folder", source)
    run = RunDir(run_dir, str(source.resolve()))
    atomic_write_text(run.path("config.yaml"), dump_yaml(cfg))
    device = device or cfg.fusion.device
    torch_device = "cuda" if str(device).startswith("cuda") else "cpu"
    en = _enabled(cfg)
    deps = _deps(cfg)
    rerun = set(downstream(cfg, force)) if force else set()
    for s in rerun:
        run.invalidate(s)
    if "ttt" in force:  # a forced TTT trains afresh instead of resuming its last checkpoint
        for name in ("checkpoint.pt", "d0.npy", "d0.json"):
            run.path("ttt", name).unlink(missing_ok=True)

    fns: dict[str, Callable[[], S.StageOutput]] = {
        "ingest": lambda: S.ingest(source, run, cfg.ingest, progress),
        "poses": lambda: S.estimate_poses_stage(run, cfg.poses, progress),
        "flow": lambda: S.compute_flow(run, cfg, torch_device, progress),
        "depth": lambda: S.initial_depth(run, cfg.depth, torch_device, progress),
        "ttt": lambda: S.test_time_training(run, cfg, torch_device, progress),
        "consistency": lambda: S.consistency_stage(run, cfg, progress),
        "fusion": lambda: S.fusion_stage(run, cfg, device, progress),
        "export": lambda: S.export_stage(run, cfg, progress),
    }
    digests: dict[str, str] = {}
    reports: list[StageReport] = []
    for name in S.STAGES:
        if not en[name]:
            reports.append(StageReport(name, "disabled", 0.0))
            continue
        inputs = {d: digests[d] for d in deps[name]}
        if name == "ingest":
            inputs["source"] = str(source.resolve())
            inputs["listing"] = listing_digest(source)
        code = f"{__version__}+{STAGE_CODE_VERSION[name]}"
        conf = _stage_config(cfg, name, device)
        key = hash_json({"stage": name, "code": code, "config": conf, "inputs": inputs})
        rec = run.record_is_current(name, key)
        if rec is not None:
            progress.start(f"{name} (reused)", 0)
            progress.end()
            reports.append(StageReport(name, "cached", 0.0, rec.summary))
            digests[name] = rec.digest
        else:
            run.invalidate(name)
            t0 = time.perf_counter()
            out = fns[name]()
            secs = time.perf_counter() - t0
            rec = run.write_record(name, key, code, conf, inputs, out.files, secs, out.summary)
            reports.append(StageReport(name, "ran", secs, out.summary))
            digests[name] = rec.digest
        if until == name:
            break

    def summ(name: str) -> dict:
        r = run.read_record(name)
        return r.summary if r else {}

    poses, fusion, cons = summ("poses"), summ("fusion"), summ("consistency")
    outputs = {k: run.path(v) for k, v in {
        "mesh": "mesh.ply", "cloud": "cloud.ply", "report": "report.html", "poses_tum": "export/poses_tum.txt",
        "poses_kitti": "export/poses_kitti.txt", "colmap": "export/colmap", "transforms": "transforms.json",
        "config": "config.yaml"}.items() if run.path(v).exists()}
    warnings = list(getattr(progress, "warnings", []))
    return RunSummary(run.root, reports, time.perf_counter() - t_start, int(summ("ingest").get("frames", 0)),
                      int(poses.get("posed", 0)), int(fusion.get("vertices", 0)), int(fusion.get("triangles", 0)),
                      float(cons.get("kept_share", 0.0)), outputs, warnings)
