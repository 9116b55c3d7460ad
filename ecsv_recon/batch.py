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
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .batch_clip import ClipResult, clip_metrics, failed_stage, run_clip  # noqa: F401 (public here too)
from .batch_ray import RAY_MISSING, RayMissingError, run_on_ray  # noqa: F401
from .config import Config
from .errors import ConfigError, OutputError
from .io.atomic import atomic_write_text
from .progress import NullProgress, Progress

ENGINES = ("local", "ray")
BATCH_FORMAT_VERSION = 1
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
    state: str = "running"
    """``running`` (written when the batch starts), ``finished``, or ``interrupted`` (Ctrl-C,
    SIGTERM, or an error of the batch itself): a watcher never takes a stopped batch for done."""

    @property
    def failed(self) -> list[ClipResult]:
        return [c for c in self.clips if not c.ok]

    def to_dict(self) -> dict:
        return {"format_version": BATCH_FORMAT_VERSION, "state": self.state, "engine": self.engine, "address": self.address,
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
    if out.exists() and not out.is_dir():
        raise OutputError("is a file, not a folder", out)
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

    write_batch_json(result)  # a previous batch's "all done" must not stand while this one runs
    try:
        if engine == "local":
            progress.start("batch", len(jobs))
            for src, run_dir in jobs:
                if cancelled is not None and cancelled():
                    raise KeyboardInterrupt
                finished(run_clip(src, run_dir, cfg, device))
        else:
            run_on_ray(jobs, cfg, address, cpus_per_clip, gpus_per_clip, device, num_cpus, progress, finished,
                       cancelled)
    except BaseException:
        result.state, result.seconds = "interrupted", time.perf_counter() - t0
        write_batch_json(result)
        raise
    progress.end()
    order = {str(r): i for i, (_, r) in enumerate(jobs)}
    result.clips.sort(key=lambda c: order[c.run_dir])
    result.seconds, result.state = time.perf_counter() - t0, "finished"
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
