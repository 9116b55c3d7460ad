"""Depth metrics of a run: photometric error, temporal inconsistency, and errors against GT
depth or disparity, before (D^0) and after test-time training.

Reads the pipeline's run layout (:mod:`ecsv_recon.pipeline.depth_stages`): the ingested
frames at the processing size, ``depth/initial`` and ``depth/ttt``, the poses of the poses
stage and the TTT flow cache (forward-backward masks of consecutive frames).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..errors import ConfigError, InputError
from ..export.depth import read_depth_exr, read_depth_png, read_pfm
from ..geometry import depth_to_disparity, resize_nearest
from ..io.atomic import atomic_write_text
from ..io.images import read_depth_npy
from ..metrics.depth import (BoundaryErrorSums, DepthErrorSums, PhotometricErrorSums, disparity_errors,
                             sequence_temporal_inconsistency)
from ..sequence import StereoSequence
from .data import FrameReader, MapSequence
from .flow import FlowCache


def _read_depth_file(path: Path) -> np.ndarray:
    if path.suffix == ".exr":
        return read_depth_exr(path)["Z"]
    if path.suffix == ".png":
        return read_depth_png(path)
    if path.suffix == ".npy":
        return read_depth_npy(path)
    if path.suffix == ".pfm":
        return read_pfm(path)
    raise InputError("unknown depth file type", path)


def _frame_maps(folder: Path, n: int, suffixes: tuple[str, ...], what: str, required: bool = False,
                names: Sequence[int] | None = None,
                check: Callable[[np.ndarray], str | None] | None = None) -> "_FrameFiles":
    """Per-frame maps ``NNNNNN<suffix>`` of ``folder`` for frames ``0..n-1`` (file numbers
    ``names[i]``, default ``i``), read on access (None where absent; with ``required`` a
    missing frame is an error, found up front). ``check(map)`` returns what is wrong with a
    map read (an error naming its file), or None."""
    if not folder.is_dir():
        raise InputError(f"{what} folder not found", folder)
    paths = [_find_frame_file(folder, int(names[i]) if names is not None else i, suffixes) for i in range(n)]
    if required and None in paths:
        raise InputError(f"{what} of frame {paths.index(None)} missing", folder)

    def read(i: int) -> np.ndarray | None:
        if paths[i] is None:
            return None
        m = _read_depth_file(paths[i])
        problem = check(m) if check is not None else None
        if problem:
            raise InputError(f"{what}: {problem}", paths[i])
        return m

    return _FrameFiles(paths, read)


class _FrameFiles(MapSequence):
    """Per-frame files read on access; ``count``: how many frames have one."""

    def __init__(self, paths: list[Path | None], read: Callable[[int], np.ndarray | None]) -> None:
        super().__init__(len(paths), read)
        self.count = sum(p is not None for p in paths)


def _size_is(size: tuple[int, int]) -> Callable[[np.ndarray], str | None]:
    """A :func:`_frame_maps` check: the map is ``size = (W, H)``."""
    W, H = size
    return lambda m: None if m.shape[:2] == (H, W) else f"{m.shape[1]}x{m.shape[0]}, expected {W}x{H}"


def _aspect_is(sizes: list[tuple[int, int]], tol: float = 0.02) -> Callable[[np.ndarray], str | None]:
    """A :func:`_frame_maps` check: the map has the aspect of one of ``sizes`` ``(W, H)`` (the
    source's or the processing size's: GT of any resolution is resized to the frames', but GT
    of another aspect shows another view)."""

    def check(m: np.ndarray) -> str | None:
        h, w = m.shape[:2]
        if any(abs((w / h) / (W / H) - 1) <= tol for W, H in sizes):
            return None
        W, H = sizes[0]
        return f"{w}x{h} has another aspect than the {W}x{H} source frames (GT must cover the same view)"

    return check


def _json_safe(x):
    """``x`` with NaN / inf floats as None, so the JSON is valid for strict readers (jq)."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _find_frame_file(folder: Path, i: int, exts: tuple[str, ...]) -> Path | None:
    for e in exts:
        p = folder / f"{i:06d}{e}"
        if p.is_file():
            return p
    return None


def evaluate_depth_series(
    seq: StereoSequence,
    depths: Sequence[np.ndarray],
    size: tuple[int, int],
    T_wc: np.ndarray | None,
    cache: FlowCache,
    gt_depths: Sequence[np.ndarray | None] | None = None,
    gt_disp: Sequence[np.ndarray | None] | None = None,
    max_depth: float | None = None,
) -> dict:
    """All metrics of one depth series at working resolution ``size``, one frame at a time.

    Args:
        depths: ``(H, W)`` metres per frame (any indexable sequence, e.g. maps read lazily).
        gt_depths / gt_disp: per frame GT depth (metres) / left disparity (pixels of its own
            resolution), any resolution, None where a frame has none.
    Returns a dict with ``photometric_l1``, ``photometric_l2``, ``temporal_inconsistency``
    (if poses), the GT depth errors (if GT, pixel-weighted over frames) and ``epe``/``d1``.
    """
    W, H = size
    rig = seq.rig.scaled(W, H)
    frames = FrameReader(seq, size, capacity=2)
    depth_sums = DepthErrorSums(max_depth) if gt_depths is not None else None
    boundary = BoundaryErrorSums()
    photo = PhotometricErrorSums()
    epe = d1 = 0.0
    n_disp = 0
    seen_gt = seen_disp = False
    for i in range(len(depths)):
        d = depths[i]
        photo.add(*frames.pair(i), d, rig)
        g = gt_depths[i] if gt_depths is not None else None
        if g is not None:
            seen_gt = True
            g = resize_nearest(g, size)
            depth_sums.add(d, g)
            boundary.add(d, g)
        g = gt_disp[i] if gt_disp is not None else None
        if g is not None:
            seen_disp = True
            gt_d = resize_nearest(g.astype(np.float32), size) * (W / g.shape[1])
            e = disparity_errors(depth_to_disparity(d, rig.focal, rig.baseline), gt_d)
            if e.n:
                epe, d1, n_disp = epe + e.epe * e.n, d1 + e.d1 * e.n, n_disp + e.n
    l1, l2 = photo.result()
    out: dict = {"photometric_l1": l1, "photometric_l2": l2}
    if T_wc is not None:

        def mask_of(k: int) -> np.ndarray:
            key = cache.key_t(k, k + 1)
            pf = cache.load(key, (H, W)) or cache.put(key, seq.frame(k).left, seq.frame(k + 1).left)
            return pf.mask_ab

        out["temporal_inconsistency"] = sequence_temporal_inconsistency(depths, T_wc, rig.K_left, mask_of)
    if seen_gt:
        out.update({f"gt_{k}": v for k, v in depth_sums.result().as_dict().items()})
        out.update({f"gt_{k}": v for k, v in boundary.result().items()})
    if seen_disp:
        out.update(epe=epe / n_disp if n_disp else float("nan"), d1=d1 / n_disp if n_disp else float("nan"))
    return out


def evaluate_depth_run(
    run_dir: str | Path,
    gt: str | Path | None = None,
    gt_disparity: str | Path | None = None,
    max_depth: float | None = None,
) -> dict:
    """Metrics before and after TTT of a run folder (``ecsv-recon depth`` or ``fuse``).

    Args:
        gt: folder of GT depth named by **source** frame index, as ``export/depth/``
            (``SSSSSS.npy``/``.exr``/``.png``, metres or mm PNG, any resolution; of the plate's
            own left camera, the raw one for a rig rectified on the fly); default: the
            sequence's own GT depth if it has one.
        gt_disparity: folder of GT left disparity (``SSSSSS.pfm``/``.npy``, source frame index,
            pixels of that file's resolution).
    Returns:
        ``{"before": {...} (TTT runs), "after": {...}, "frames": N, ...}``; also written to
        ``RUN/depth_metrics.json``.
    """
    from ..config import from_dict
    from ..pipeline.artifacts import exported_camera, final_depth_kind, ingest_info, load_input, load_poses, plate_rectification
    from ..pipeline.rundir import RunDir
    from .plan import ttt_flow_cache

    run_dir = Path(run_dir)
    if max_depth is not None and not max_depth > 0:
        raise ConfigError(f"max_depth must be a positive depth in metres, not {max_depth:g}")
    if not (run_dir / "config.yaml").is_file() or not (run_dir / "stages" / "depth.json").is_file():
        raise InputError("not a run folder with depth (no stages/depth.json); run `ecsv-recon depth` first", run_dir)
    import yaml

    cfg = from_dict(yaml.safe_load((run_dir / "config.yaml").read_text()), str(run_dir / "config.yaml"))
    run = RunDir(run_dir, read_only=True)  # an archived, read-only run can be scored too
    seq = load_input(run)
    n = len(seq)
    size = (seq.rig.width, seq.rig.height)
    poses = load_poses(run) if run.path("poses", "poses.npz").is_file() else None
    T_wc = None if poses is None else np.where(poses.use[:, None, None], poses.T_wc, np.nan)
    kind = final_depth_kind(run, cfg.ttt.enabled)
    folder = lambda k: run_dir / "depth" / k  # noqa: E731
    after = _frame_maps(folder(kind), n, (".npy",), "depth", required=True, check=_size_is(size))
    before = (_frame_maps(folder("initial"), n, (".npy",), "depth before TTT", required=True, check=_size_is(size))
              if kind == "ttt" else None)
    gt_depths = None
    gt_frames = 0
    info = ingest_info(run)
    source_index = info.indices[:n]  # GT folders are numbered as the source's frames
    views = [tuple(info.source_size), size]
    export_gt = None
    if gt is not None:
        gt_depths = _frame_maps(Path(gt), n, (".npy", ".exr", ".png"), "GT depth", names=source_index,
                                check=_aspect_is(views))
        if gt_depths.count == 0:
            raise InputError(f"no GT depth file for any of the {n} frames (named by source frame, e.g. "
                             f"{source_index[0]:06d}.npy)", Path(gt))
        gt_frames = gt_depths.count
        export_gt = gt_depths
        rect = plate_rectification(run)
        if rect is not None:  # the GT of the plate's own, raw camera
            raw_maps = gt_depths
            gt_depths = MapSequence(n, lambda i: None if raw_maps[i] is None else rect.rectify_depth(raw_maps[i]))
            if (exported_camera(run) or {}).get("grid") != "raw":
                export_gt = gt_depths
    elif seq.gt_depth_paths is not None:
        gt_depths = MapSequence(n, seq.gt_depth)
        gt_frames = sum(p is not None for p in seq.gt_depth_paths)
    gt_disp = (None if gt_disparity is None else
               _frame_maps(Path(gt_disparity), n, (".pfm", ".npy"), "GT disparity", names=source_index,
                           check=_aspect_is(views)))
    tcfg = cfg.ttt.trainer_config()
    writable = os.access(run_dir, os.W_OK)
    scratch = None if writable else tempfile.TemporaryDirectory(prefix="ecsv-eval-flow-")
    cache = ttt_flow_cache(run_dir, seq, tcfg) if writable else _scratch_flow_cache(run_dir, seq, tcfg, Path(scratch.name))
    res: dict = {"run": str(run_dir), "frames": n, "size": list(size), "ttt": kind == "ttt",
                 "poses": None if poses is None else poses.backend, "gt_depth_frames": gt_frames,
                 "gt_disparity_frames": 0 if gt_disp is None else gt_disp.count}
    kw = dict(gt_depths=gt_depths, gt_disp=gt_disp, max_depth=max_depth)
    if before is not None:
        res["before"] = evaluate_depth_series(seq, before, size, T_wc, cache, **kw)
    res["after"] = evaluate_depth_series(seq, after, size, T_wc, cache, **kw)
    exported = evaluate_export(run, n, max_depth, export_gt)
    res["notes"] = []
    if exported:
        res["export"] = exported
    elif gt_frames and export_gt is None and exported_camera(run) is not None and not Path(info.source).exists():
        res["notes"].append(f"export/depth not scored: its GT is the source clip's, and {info.source} is gone")
    if before is not None:
        res["ratio_after_before"] = {
            k: res["after"][k] / res["before"][k]
            for k in res["after"]
            if isinstance(res["after"][k], float) and res["before"].get(k) not in (None, 0.0) and np.isfinite(res["before"][k])
        }
    if scratch is not None:
        scratch.cleanup()
    res = _json_safe(res)
    out = run_dir / "depth_metrics.json"
    res["metrics_file"] = str(out) if writable else None
    if writable:
        atomic_write_text(out, json.dumps(res, indent=2))
    return res


def _scratch_flow_cache(run_dir: Path, seq: StereoSequence, cfg, scratch: Path) -> FlowCache:
    """The flow cache of a read-only run: in ``scratch``, holding links to the run's own
    cached flows of the same settings; the flows it lacks are computed there."""
    from .plan import ttt_flow_cache

    cache = ttt_flow_cache(scratch, seq, cfg)
    own = run_dir / cache.root.relative_to(scratch)
    meta = own / "source.json"
    if meta.is_file() and meta.read_text() == (cache.root / "source.json").read_text():
        for f in own.glob("*.npz"):
            (cache.root / f.name).symlink_to(f.resolve())
    return cache


def evaluate_export(run, n: int, max_depth: float | None, gt_maps: Sequence[np.ndarray | None] | None = None
                     ) -> dict | None:
    """GT depth errors and boundary errors of ``export/depth/SSSSSS.exr`` on its own grid
    (the source's, by default) against ``gt_maps`` (per ingested frame) or the source
    sequence's GT depth at that grid (the raw camera's on a raw plate grid); None when there
    is no export or no GT at its size."""
    from ..export.depth import read_depth_exr
    from ..pipeline.artifacts import exported_camera, ingest_info, plate_sequence, source_sequence

    folder = run.path("export", "depth")
    camera = exported_camera(run)
    if camera is None:
        return None
    raw = camera.get("grid") == "raw"
    src = None
    if gt_maps is None:
        src = plate_sequence(run) if raw else source_sequence(run)
    if gt_maps is None and (src is None or src.gt_depth_paths is None):
        return None
    sums, boundary = DepthErrorSums(max_depth), BoundaryErrorSums()
    size, scored, missing = None, 0, []
    for i, s_idx in enumerate(ingest_info(run).indices[:n]):
        path = folder / f"{s_idx:06d}.exr"
        if not path.is_file():
            missing.append(s_idx)
            continue
        z, g = read_depth_exr(path)["Z"], (src.gt_depth(i, rectified=not raw) if src is not None else gt_maps[i])
        if g is None:
            continue
        if z.shape != g.shape:  # exported at the processing size: its GT is the ingested one
            return None
        size = [z.shape[1], z.shape[0]]
        sums.add(z, g)
        boundary.add(z, g)
        scored += 1
    if size is None:
        return None
    out = {"size": size, "frames_scored": scored, "frames_missing": missing,
           **{f"gt_{k}": v for k, v in sums.result().as_dict().items()}}
    out.update({f"gt_{k}": v for k, v in boundary.result().items()})
    return out
