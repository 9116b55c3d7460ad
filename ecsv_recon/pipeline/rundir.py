"""The run directory: layout, version check and per-stage completion records.

Layout of ``RUN/`` (relative paths are fixed; see ``docs/pipeline.md``)::

    run.json                 format version, tool version, source
    config.yaml              the resolved config of the last call
    stages/<stage>.json      completion record of each finished stage
    input/                   ingested frames at processing size (generic layout)
    poses/                   poses.npz (T_wc, valid) + <backend>.{tum,kitti,frames.json,...}
    ttt/                     flow cache, TTT checkpoints (TTT module's work dir)
    depth/initial/ depth/ttt/   per-frame float32 z-depth .npy (metres, 0 = none)
    consistency/             masks/*.png, scores/*.npy, summary.json
    cloud.ply  mesh.ply      consistent cloud, fused mesh (world frame, metres)
    export/                  poses.tum, poses.kitti, colmap/, transforms.json
    report.html report.md    the report

A completion record is written only after every output of the stage exists; it holds
the stage's *key* (a hash of the stage name, its code version, its config and the
digests of its inputs), the size and SHA-256 of each output and their combined digest.
A stage is skipped when its key matches and its outputs still exist with their sizes.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import RUN_FORMAT_VERSION, __version__
from ..errors import OutputError
from ..export.report import REPORT_ASSETS, REPORT_FILES
from ..io.atomic import atomic_write_text

RUN_FORMAT = "ecsv-recon-run"


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while b := fh.read(chunk):
            h.update(b)
    return h.hexdigest()


def hash_json(obj: Any) -> str:
    """Hex SHA-256 of the canonical JSON of ``obj``."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


@dataclass
class StageRecord:
    """Completion record of a stage (``stages/<name>.json``)."""

    stage: str
    key: str
    code_version: str
    config: Any
    inputs: dict[str, str]
    outputs: dict[str, list]  # relpath -> [size, sha256]
    digest: str
    seconds: float
    finished_at: float
    summary: dict

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class RunDir:
    """A run directory, created (or reopened) with a version check.

    Raises:
        OutputError: the folder is not writable, holds other files and no ``run.json``, or
            was written by an incompatible run-format version.
    """

    def __init__(self, root: str | Path, source: str | None = None, read_only: bool = False) -> None:
        """``read_only``: open an existing run to read it (``eval-depth`` of an archived run):
        it must hold ``run.json``; nothing is created and the folder need not be writable."""
        self.root = Path(root)
        meta_path = self.root / "run.json"
        adopted = False
        if self.root.exists() and not self.root.is_dir():
            raise OutputError("output path exists and is not a folder", self.root)
        if read_only and not meta_path.is_file():
            raise OutputError("not an ecsv-recon run folder (no run.json)", self.root)
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, json.JSONDecodeError):
                raise OutputError("run.json is unreadable; remove the run folder or choose another", meta_path) from None
            version = meta.get("format_version") if isinstance(meta, dict) else None
            if meta.get("format") != RUN_FORMAT or version != RUN_FORMAT_VERSION:
                raise OutputError(
                    f"run folder was written by an incompatible version (run format {version!r}, this "
                    f"ecsv-recon {__version__} reads format {RUN_FORMAT_VERSION}); use a new -o folder "
                    "or delete this one",
                    self.root,
                )
            self.meta = meta
            if source is not None and meta.get("source") not in (None, source):
                if any((self.root / "stages").glob("*.json*")):
                    raise OutputError(f"run folder holds a run of another clip ({meta['source']}); choose a new -o "
                                      "folder or delete this one", self.root)
                # nothing was computed for that clip (its input was refused): the folder is this clip's
                self.meta = dict(meta, source=source, created_at=time.time())
                adopted = True
        else:
            if self.root.is_dir() and not _a_run_being_created(self.root):
                raise OutputError(
                    "folder is not empty and is not an ecsv-recon run folder (no run.json); "
                    "choose a new or empty -o folder",
                    self.root,
                )
            try:
                self.root.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise OutputError(f"cannot create the run folder ({exc.strerror})", self.root) from None
            self.meta = {"format": RUN_FORMAT, "format_version": RUN_FORMAT_VERSION,
                         "created_by": __version__, "source": source, "created_at": time.time()}
        if read_only:
            return
        if not os.access(self.root, os.W_OK):
            raise OutputError("run folder is not writable", self.root)
        if adopted or not meta_path.is_file():
            atomic_write_text(meta_path, json.dumps(self.meta, indent=2))
        (self.root / "stages").mkdir(exist_ok=True)

    def path(self, *parts: str) -> Path:
        """``RUN/<parts...>``."""
        return self.root.joinpath(*parts)

    def rel(self, path: Path) -> str:
        return Path(path).resolve().relative_to(self.root.resolve()).as_posix()

    # -- records -------------------------------------------------------------------------

    def record_path(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.json"

    def read_record(self, stage: str) -> StageRecord | None:
        """The completion record of ``stage``, or None if absent or unreadable."""
        p = self.record_path(stage)
        if not p.is_file():
            return None
        try:
            return StageRecord(**json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError, TypeError):
            return None

    def record_is_current(self, stage: str, key: str) -> StageRecord | None:
        """The record if its key is ``key`` and every output still exists with its size."""
        rec = self.read_record(stage)
        if rec is None or rec.key != key:
            return None
        for rel, (size, _sha) in rec.outputs.items():
            p = self.root / rel
            try:
                if p.stat().st_size != size:
                    return None
            except OSError:
                return None
        return rec

    def write_record(self, stage: str, key: str, code_version: str, config: Any, inputs: dict[str, str],
                     outputs: list[Path], seconds: float, summary: dict) -> StageRecord:
        """Hash the outputs (all must exist) and write the record atomically."""
        table: dict[str, list] = {}
        for p in sorted(set(Path(o) for o in outputs)):
            if not p.is_file():
                raise OutputError("stage output missing after the stage finished", p)
            table[self.rel(p)] = [p.stat().st_size, sha256_file(p)]
        digest = hash_json(table)
        rec = StageRecord(stage, key, code_version, config, inputs, table, digest, seconds, time.time(), summary)
        atomic_write_text(self.record_path(stage), json.dumps(rec.to_dict(), indent=1, default=str))
        return rec

    @contextlib.contextmanager
    def lock(self):
        """Hold an exclusive lock on ``RUN/.lock`` (``flock``, released when the process ends,
        however it ends) while a pipeline call writes here; a second process on the same
        folder gets :class:`OutputError` instead of mixing its stages with the first's."""
        import fcntl

        f = open(self.root / ".lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            pid = f.read().strip()
            f.close()
            raise OutputError(f"run folder is in use by another ecsv-recon process{f' (pid {pid})' if pid else ''}; "
                              "wait for it to end or choose another -o folder", self.root) from None
        try:
            f.truncate(0)
            f.write(str(os.getpid()))
            f.flush()
            yield self
        finally:
            f.close()

    def remove_temporaries(self) -> list[Path]:
        """Delete the half-written temporary files (``.<stem>.<random>.tmp<suffix>``, see
        :func:`ecsv_recon.io.atomic.atomic_path`) that an interrupted run left; returns them.
        Call only while no other process writes into this run folder."""
        stale = [p for p in self.root.rglob(".*.tmp*") if p.is_file() and ".tmp" in p.name]
        for p in stale:
            p.unlink(missing_ok=True)
        return stale

    def previous_path(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.json.previous"

    def invalidate(self, stage: str) -> None:
        """Retire ``stage``'s record so that it reruns; it is kept as ``<stage>.json.previous``
        (until the stage finishes again) so that :meth:`remove_previous_outputs` knows what
        the earlier run wrote."""
        p = self.record_path(stage)
        if p.is_file():
            os.replace(p, self.previous_path(stage))

    def retire_report(self) -> None:
        """Delete the report (``report.html``, ``.md``, ``.json``, ``report_assets/``) once a stage
        it describes reruns: a rerun stopped before the export must not leave a report of the
        earlier run that reads as this one's. The export stage writes it again."""
        for name in REPORT_FILES:
            self.path(name).unlink(missing_ok=True)
        shutil.rmtree(self.path(REPORT_ASSETS), ignore_errors=True)

    def remove_previous_outputs(self, stage: str, keep: list[Path]) -> list[Path]:
        """Delete the outputs of ``stage``'s retired record that are not in ``keep`` (this run's
        outputs) and the retired record itself; returns the deleted files."""
        prev = self.previous_path(stage)
        try:
            old = json.loads(prev.read_text()).get("outputs", {}) if prev.is_file() else {}
        except (OSError, json.JSONDecodeError, AttributeError):
            old = {}
        root = self.root.resolve()
        kept = {Path(k).resolve() for k in keep}
        removed = []
        for rel in old:
            p = (root / rel).resolve()
            if p.is_relative_to(root) and p not in kept and p.is_file():
                p.unlink()
                removed.append(p)
        prev.unlink(missing_ok=True)
        return removed


def _a_run_being_created(root: Path) -> bool:
    """Whether a folder without ``run.json`` is empty, or holds only what a new run writes before
    it (``.lock``, an empty ``stages/``, a temporary of ``run.json``): another process creating
    it this moment (its lock then says so), or a first write that a kill cut short."""
    for p in root.iterdir():
        leftover = (p.name == ".lock" or (p.name == "stages" and p.is_dir() and not any(p.iterdir()))
                    or (p.name.startswith(".run.") and ".tmp" in p.name))
        if not leftover:
            return False
    return True


def listing_digest(root: Path, small_limit: int = 1 << 16) -> str:
    """Digest of a source folder: every file's relative path, size and mtime, and the
    contents of small files (calibration, poses, timestamps)."""
    entries = []
    root = Path(root)
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(filenames):
            p = Path(dirpath) / name
            try:
                st = p.stat()
            except OSError:
                continue
            item = [p.relative_to(root).as_posix(), st.st_size, st.st_mtime_ns]
            if st.st_size <= small_limit and p.suffix.lower() in (".txt", ".yaml", ".yml", ".csv", ".json"):
                item.append(sha256_file(p))
            entries.append(item)
    return hash_json(entries)
