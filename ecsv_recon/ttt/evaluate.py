"""Depth metrics of a run: photometric error, temporal inconsistency, and errors against GT
depth or disparity, before (D^0) and after test-time training.

Reads the pipeline's run layout (:mod:`ecsv_recon.pipeline.depth_stages`): the ingested
frames at the processing size, ``depth/initial`` and ``depth/ttt``, the poses of the poses
stage and the TTT flow cache (forward-backward masks of consecutive frames).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError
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
                names: Sequence[int] | None = None) -> MapSequence:
    """Per-frame maps ``NNNNNN<suffix>`` of ``folder`` for frames ``0..n-1`` (file numbers
    ``names[i]``, default ``i``), read on access (None where absent; with ``required`` a
    missing frame is an error, found up front)."""
    if not folder.is_dir():
        raise InputError(f"{what} folder not found", folder)
    paths = [_find_frame_file(folder, int(names[i]) if names is not None else i, suffixes) for i in range(n)]
    if required and None in paths:
        raise InputError(f"{what} of frame {paths.index(None)} missing", folder)
    return MapSequence(n, lambda i: _read_depth_file(paths[i]) if paths[i] else None)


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
            (``SSSSSS.npy``/``.exr``/``.png``, metres or mm PNG, any resolution); default: the
            sequence's own GT depth if it has one.
        gt_disparity: folder of GT left disparity (``SSSSSS.pfm``/``.npy``, source frame index,
            pixels of that file's resolution).
    Returns:
        ``{"before": {...} (TTT runs), "after": {...}, "frames": N, ...}``; also written to
        ``RUN/depth_metrics.json``.
    """
    from ..config import from_dict
    from ..pipeline.artifacts import final_depth_kind, ingest_info, load_input, load_poses
    from ..pipeline.rundir import RunDir
    from .plan import ttt_flow_cache

    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file() or not (run_dir / "stages" / "depth.json").is_file():
        raise InputError("not a run folder with depth (no stages/depth.json); run `ecsv-recon depth` first", run_dir)
    import yaml

    cfg = from_dict(yaml.safe_load((run_dir / "config.yaml").read_text()), str(run_dir / "config.yaml"))
    run = RunDir(run_dir)
    seq = load_input(run)
    n = len(seq)
    size = (seq.rig.width, seq.rig.height)
    poses = load_poses(run) if run.path("poses", "poses.npz").is_file() else None
    T_wc = None if poses is None else np.where(poses.use[:, None, None], poses.T_wc, np.nan)
    kind = final_depth_kind(run, cfg.ttt.enabled)
    folder = lambda k: run_dir / "depth" / k  # noqa: E731
    after = _frame_maps(folder(kind), n, (".npy",), "depth", required=True)
    before = _frame_maps(folder("initial"), n, (".npy",), "depth before TTT", required=True) if kind == "ttt" else None
    gt_depths = None
    source_index = ingest_info(run).indices[:n]  # GT folders are numbered as the source's frames
    if gt is not None:
        gt_depths = _frame_maps(Path(gt), n, (".npy", ".exr", ".png"), "GT depth", names=source_index)
        if all(p is None for p in gt_depths):
            raise InputError(f"no GT depth file for any of the {n} frames (named by source frame, e.g. "
                             f"{source_index[0]:06d}.npy)", Path(gt))
    elif seq.gt_depth_paths is not None:
        gt_depths = MapSequence(n, seq.gt_depth)
    gt_disp = (None if gt_disparity is None else
               _frame_maps(Path(gt_disparity), n, (".pfm", ".npy"), "GT disparity", names=source_index))
    tcfg = cfg.ttt.trainer_config()
    cache = ttt_flow_cache(run_dir, seq, tcfg)
    res: dict = {"run": str(run_dir), "frames": n, "size": list(size), "ttt": kind == "ttt",
                 "poses": None if poses is None else poses.backend}
    kw = dict(gt_depths=gt_depths, gt_disp=gt_disp, max_depth=max_depth)
    if before is not None:
        res["before"] = evaluate_depth_series(seq, before, size, T_wc, cache, **kw)
    res["after"] = evaluate_depth_series(seq, after, size, T_wc, cache, **kw)
    exported = evaluate_export(run, n, max_depth, gt_depths if gt is not None else None)
    if exported:
        res["export"] = exported
    if before is not None:
        res["ratio_after_before"] = {
            k: res["after"][k] / res["before"][k]
            for k in res["after"]
            if isinstance(res["after"][k], float) and res["before"].get(k) not in (None, 0.0) and np.isfinite(res["before"][k])
        }
    atomic_write_text(run_dir / "depth_metrics.json", json.dumps(res, indent=2, default=float))
    return res


def evaluate_export(run, n: int, max_depth: float | None, gt_maps: Sequence[np.ndarray | None] | None = None
                     ) -> dict | None:
    """GT depth errors and boundary errors of ``export/depth/SSSSSS.exr`` on its own grid
    (the source's, by default) against ``gt_maps`` (per ingested frame) or the source
    sequence's GT depth at that grid; None when there is no export or no GT at its size."""
    from ..export.depth import read_depth_exr
    from ..pipeline.artifacts import ingest_info, source_sequence

    folder = run.path("export", "depth")
    if not (folder / "camera.json").is_file():
        return None
    src = source_sequence(run) if gt_maps is None else None
    if src is not None and src.gt_depth_paths is None:
        return None
    sums, boundary = DepthErrorSums(max_depth), BoundaryErrorSums()
    size = None
    for i, s_idx in enumerate(ingest_info(run).indices[:n]):
        path = folder / f"{s_idx:06d}.exr"
        if not path.is_file():
            continue
        z, g = read_depth_exr(path)["Z"], (src.gt_depth(i) if src is not None else gt_maps[i])
        if g is None:
            continue
        if z.shape != g.shape:  # exported at the processing size: its GT is the ingested one
            return None
        size = [z.shape[1], z.shape[0]]
        sums.add(z, g)
        boundary.add(z, g)
    if size is None:
        return None
    out = {"size": size, **{f"gt_{k}": v for k, v in sums.result().as_dict().items()}}
    out.update({f"gt_{k}": v for k, v in boundary.result().items()})
    return out
