"""The pipeline's stages as plain functions: each reads its inputs from the run directory,
writes its outputs there atomically and returns a typed result listing its files.

This module holds the first two, ingest and poses; the depth stages are in
:mod:`.depth_stages`, consistency, fusion and export in :mod:`.fusion_stages`. The runner
(:mod:`ecsv_recon.pipeline.runner`) decides which stages run; each function can also be
called on its own from Python on a run directory whose upstream stages are complete.
Frames are read one at a time (never all images in memory); per-frame depth, masks and
scores live on disk.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import IngestConfig, PosesConfig
from ..errors import InputError
from ..geometry import resize_nearest
from ..io.atomic import atomic_path, atomic_write_text
from ..progress import NullProgress, Progress
from .artifacts import IngestInfo, ingest_info, load_input, lost_ranges, plate_rectification, source_sequence
from .rundir import RunDir


@dataclass
class StageOutput:
    """What a stage wrote (absolute paths) and a short JSON-able summary."""

    files: list[Path]
    summary: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- helpers


def frame_indices(n: int, cfg: IngestConfig, source: Path) -> list[int]:
    """Source frame indices selected by ``start``/``end``/``stride``."""
    end = n if cfg.end is None else min(cfg.end, n)
    idx = list(range(max(cfg.start, 0), end, cfg.stride))
    if not idx:
        raise InputError(f"no frames selected (sequence has {n}; start={cfg.start}, end={cfg.end})", source)
    return idx


# ----------------------------------------------------------------------------- ingest


def processing_size(source_size: tuple[int, int], cfg: IngestConfig) -> tuple[int, int]:
    """``(W, H)`` the pipeline works at: ``width``/``height`` when given (one of them: the
    other follows the source aspect), else the source size scaled down, aspect kept, to at
    most ``max_pixels`` pixels (never up)."""
    sw, sh = source_size
    if cfg.width or cfg.height:
        w = cfg.width or int(round(sw * cfg.height / sh))
        h = cfg.height or int(round(sh * cfg.width / sw))
        return w, h
    if cfg.max_pixels is None or sw * sh <= cfg.max_pixels:
        return sw, sh
    s = (cfg.max_pixels / (sw * sh)) ** 0.5
    return max(8, int(sw * s)), max(8, int(sh * s))  # rounded down: never above the budget


def ingest(source: str | Path, run: RunDir, cfg: IngestConfig, progress: Progress | None = None,
           size_note: str | None = None) -> StageOutput:
    """Read the source sequence, select frames, resize to the processing size and write
    ``RUN/input/`` (left/right PNGs, rig.yaml scaled with :meth:`StereoRig.scaled`,
    times.txt, GT poses and depth if the source has them; GT depth resampled nearest to the pixel centres).
    ``size_note``: how the size was chosen (:mod:`ecsv_recon.pipeline.sizing`), kept in the summary."""
    import cv2

    from ..io.checks import check_channels, validate_stereo_order
    from ..io.generic import write_generic_sequence
    from ..io.readers import open_sequence

    progress = progress or NullProgress()
    source = Path(source)
    seq = open_sequence(source, cfg.layout)
    for doubt in seq.rig.calibration_warnings() + validate_stereo_order(seq, vertical_fatal=False):
        progress.warn(doubt)
    idx = frame_indices(len(seq), cfg, source)
    sw, sh = seq.rig.width, seq.rig.height
    w, h = processing_size((sw, sh), cfg)
    rig = seq.rig.scaled(w, h) if (w, h) != (sw, sh) else seq.rig
    out = run.path("input")
    if cfg.width or cfg.height:  # a size the user gave (the budget's own rounding is not stretching)
        for note in size_notes((sw, sh), (w, h)):
            progress.warn(note)

    def resize(img: np.ndarray) -> np.ndarray:
        if img.shape[1] == w and img.shape[0] == h:
            return img
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if w < img.shape[1] else cv2.INTER_LINEAR)

    progress.start("ingest", len(idx))

    def frames():
        channels = None  # all grey or all colour, as `info` checks
        for i in idx:
            f = seq.frame(i)
            channels = check_channels(seq, f, channels)
            progress.advance(1)
            yield resize(f.left), resize(f.right)

    depths = None
    if seq.gt_depth_paths is not None:
        depths = (resize_nearest(seq.gt_depth(i), (w, h)) for i in idx)
    poses = None if seq.gt_poses is None else seq.gt_poses[idx]
    write_generic_sequence(out, rig, frames(), np.asarray(seq.timestamps)[idx], poses, depths)
    progress.end()
    gt_mesh = source / "gt_mesh.ply"
    info = IngestInfo(str(source.resolve()), seq.layout, idx, (sw, sh), (w, h), poses is not None,
                      depths is not None, str(gt_mesh.resolve()) if gt_mesh.is_file() else None,
                      seq.rectification is not None, getattr(seq.source, "bits", None))
    atomic_write_text(out / "source.json", json.dumps(dataclasses.asdict(info), indent=1))
    files = [out / "rig.yaml", out / "times.txt", out / "source.json"]
    if seq.rectification is not None:  # the raw camera, for the exports, without the source
        files.append(out / "rectification.json")
        atomic_write_text(files[-1], json.dumps(seq.rectification.to_dict(), indent=1))
    files += [out / d / f"{k:06d}.png" for d in ("left", "right") for k in range(len(idx))]
    if poses is not None:
        files.append(out / "poses.txt")
    if depths is not None:
        files += [out / "depth" / f"{k:06d}.npy" for k in range(len(idx))]
    return StageOutput(files, {"frames": len(idx), "size": [w, h], "source_size": [sw, sh], "layout": seq.layout,
                               "gt_poses": poses is not None, "gt_depth": depths is not None, "notes": seq.notes,
                               **({"size_choice": size_note} if size_note else {})})


# ----------------------------------------------------------------------------- poses




def _pose_result(run: RunDir, cfg: PosesConfig, progress: Progress):
    """The :class:`ecsv_recon.poses.result.PoseResult` of ``cfg.backend`` for the ingested frames."""
    from ..poses.result import PoseResult

    seq = load_input(run)
    info = ingest_info(run)
    n = len(seq)
    if cfg.backend in ("gt", "file"):
        doubt = None  # a pose file's doubtful fit to the images
        if cfg.backend == "gt":
            if seq.gt_poses is None:
                raise InputError("the sequence has no ground-truth poses (poses.backend=gt); use a SLAM backend",
                                 info.source)
            T, note = seq.gt_poses.copy(), "ground-truth poses from the sequence"
        else:
            T, note = _poses_from_file(seq, info, cfg.file)
            doubt = _check_pose_file(run, T, Path(cfg.file or ""), cfg.options.get("check", True))
            if doubt:
                progress.warn(doubt)
            T, raw_note = _file_poses_of_the_rectified_camera(run, T)
            note += raw_note
        progress.advance(n)
        ok = np.all(np.isfinite(T.reshape(n, -1)), axis=1)
        posed = np.flatnonzero(ok)
        # one world frame for the whole file: frames without a pose leave a gap, not a new map
        segments = [(int(posed[0]), int(posed[-1]))] if len(posed) else []
        return PoseResult(cfg.backend, T, ok, ["OK" if v else "NO_POSE" for v in ok], segments, {"total": 0.0},
                          [note] + ([doubt] if doubt else []))
    if n == 1:  # a single stereo pair: nothing moves, so no backend is needed
        progress.advance(1)
        return PoseResult(cfg.backend, np.eye(4)[None], np.ones(1, bool), ["OK"], [(0, 0)], {"total": 0.0},
                          ["one frame: its camera is the world frame (identity pose)"])
    from ..poses import estimate_poses
    from ..poses.orbslam3 import OrbSlam3Crash

    pseq = source_sequence(run) if cfg.source_resolution else seq
    options = dict(cfg.options)
    if cfg.backend == "orbslam3":  # its settings and log stay in the run, for a crash's message
        options.setdefault("work_dir", run.path("poses", "orbslam3"))
    try:
        return estimate_poses(pseq, backend=cfg.backend, progress=progress, **options)
    except OrbSlam3Crash as exc:  # a crash of the child on this clip's frames: the user can pick another source
        fix = "--poses gt (the clip has ground-truth poses)" if info.gt_poses else "--poses colmap-rig"
        raise InputError(f"{str(exc).splitlines()[0].rstrip(':')}; this clip needs another pose source: {fix}",
                         info.source) from exc


def _poses_from_file(seq, info: IngestInfo, path: str | None) -> tuple[np.ndarray, str]:
    """``(N, 4, 4)`` T_wc of the ingested frames from a TUM/KITTI/EuRoC file (KITTI rows: one per
    ingested frame, or one per source frame, then the ingested ones are picked)."""
    from ..traj.io import read_trajectory
    from ..ttt.posesource import poses_of_frames

    p = Path(path or "")
    if not p.is_file():
        raise InputError("pose file not found", p)
    T, by_source_row = poses_of_frames(read_trajectory(p), np.asarray(seq.timestamps, np.float64), p,
                                       np.asarray(info.indices))
    return T, f"poses from {p}" + (" (rows of the selected frames)" if by_source_row else "")


def _check_pose_file(run: RunDir, T_file: np.ndarray, path: Path, check: bool) -> str | None:
    """Refuse a pose file whose matrices fit the images only when read another way (world-to-
    camera, OpenGL axes, other units: :mod:`ecsv_recon.poses.check`); a file that fits no way
    gets a warning, returned. ``check`` False (``--set poses.options.check=false``) skips it."""
    from ..poses.check import pose_file_verdict, pose_image_agreement

    if not check:
        return None
    rect = plate_rectification(run)
    verdict = pose_file_verdict(pose_image_agreement(source_sequence(run), T_file,
                                                     None if rect is None else rect.T_rect_raw))
    if verdict is None:
        return None
    message, refuse = verdict
    if refuse:
        raise InputError(f"{message} (--set poses.options.check=false uses them as they are)", path)
    return f"{path}: {message}"


def _file_poses_of_the_rectified_camera(run: RunDir, T_wc: np.ndarray) -> tuple[np.ndarray, str]:
    """A pose file describes the plate's own left camera, as the exports do: for a rig rectified
    on the fly, the raw one, turned into the rectified camera the pipeline works in
    (``T_w_rect = T_w_raw @ T_rect_raw^-1``, as the sequence's GT poses are). ``(T, note)``."""
    rect = plate_rectification(run)
    if rect is None:
        return T_wc, ""
    return T_wc @ np.linalg.inv(rect.T_rect_raw), " (the raw left camera's, turned into the rectified one)"


ASPECT_TOLERANCE = 0.01
"""A processing size whose aspect differs from the source's by more than this gets a warning."""


def size_notes(source: tuple[int, int], size: tuple[int, int]) -> list[str]:
    """Warnings for a processing ``size (W, H)`` that upsamples or stretches the ``source`` frames."""
    (sw, sh), (w, h) = source, size
    notes = []
    if w > sw or h > sh:
        notes.append(f"processing size {w}x{h} is larger than the source's {sw}x{sh}: upsampled frames add "
                     "pixels to compute, not detail")
    if abs((w / h) / (sw / sh) - 1) > ASPECT_TOLERANCE:
        notes.append(f"processing size {w}x{h} changes the source's aspect ({sw}x{sh}): the network sees "
                     "stretched frames; pick a size of the source's aspect")
    return notes


def estimate_poses_stage(run: RunDir, cfg: PosesConfig, progress: Progress | None = None,
                         required: bool = True) -> StageOutput:
    """Poses from the sequence's ground truth (``gt``), a trajectory file (``file``, TUM/KITTI/
    EuRoC, ``poses.file``) or a pose backend of :mod:`ecsv_recon.poses` (``orbslam3``,
    ``colmap-rig``, ``colmap``), written to ``RUN/poses/``:
    ``poses.npz`` (``T_wc``, ``valid``, ``use``) and the backend's files
    (:func:`ecsv_recon.poses.result.write_pose_result`). Later stages use only frames with a
    valid pose in the segment with the most valid frames (others are in another frame)."""
    from ..poses.result import PoseResult, write_pose_result

    progress = progress or NullProgress()
    seq = load_input(run)
    n = len(seq)
    refused = False
    progress.start(f"poses ({cfg.backend})", n)
    try:
        result = _pose_result(run, cfg, progress)
    except InputError as exc:  # ``required`` False: the run reads no pose (depth without TTT)
        if required:
            raise
        progress.warn(f"no poses: {exc}; this run does not need them")
        refused = True
        result = PoseResult(cfg.backend, np.full((n, 4, 4), np.nan), np.zeros(n, bool), ["NO_POSE"] * n, [],
                            {"total": 0.0}, [f"no poses ({exc})"])
    files = list(write_pose_result(result, run.root, seq.timestamps).values())
    valid = np.asarray(result.valid, bool) & np.all(np.isfinite(result.T_wc.reshape(n, -1)), axis=1)
    use = valid.copy()
    notes = list(result.notes)
    main = result.main_segment() if result.segments else None
    if main is not None and len(result.segments) > 1:
        a, b = result.segments[main]
        use[:a] = False
        use[b + 1:] = False
        notes.append(f"{len(result.segments)} tracked segments (tracking was lost and restarted in a new map); "
                     f"fusing the largest, frames {a}-{b}: the others' poses are in other frames")
        progress.warn(notes[-1])
    if result.backend == "colmap" and valid.any():
        notes.append(MONO_SCALE_WARNING)
        progress.warn(MONO_SCALE_WARNING)
    motion = motion_warning(result.T_wc[use], seq.rig.baseline) if result.backend != "colmap" else None
    if motion:
        notes.append(motion)
        progress.warn(motion)
    T = np.where(valid[:, None, None], result.T_wc, np.nan)
    npz = run.path("poses", "poses.npz")
    with atomic_path(npz) as tmp:
        np.savez(tmp, T_wc=T, valid=valid, use=use,
                 segments=np.asarray(result.segments, np.int64).reshape(-1, 2))
    meta = run.path("poses", "poses.json")
    atomic_write_text(meta, json.dumps({"backend": result.backend, "notes": notes,
                                        "segments": [list(s) for s in result.segments]}, indent=1))
    progress.end()
    if int(use.sum()) < min(2, n) and not refused:
        progress.warn(pose_failure_message(result.backend, int(valid.sum()), n, ingest_info(run).gt_poses))
    lost = lost_ranges(valid)
    return StageOutput(files + [npz, meta], {"backend": result.backend, "frames": n, "posed": int(valid.sum()),
                                             "used": int(use.sum()), "segments": len(result.segments),
                                             "lost_ranges": lost, "notes": notes, "refused": refused})


MONO_SCALE_WARNING = ("poses.backend colmap is monocular: its poses are in arbitrary units, yet TTT's temporal loss "
                      "and the fusion take them as metres beside the metric stereo depth; --poses colmap-rig or "
                      "orbslam3 give metric poses (colmap is the scale-free baseline of compare-poses)")
"""The warning of a run on mono COLMAP poses (an audit fused a street on them without a word:
its path 1.85x too long)."""


def pose_failure_message(backend: str, posed: int, frames: int, has_gt: bool) -> str:
    """What to tell the user when ``backend`` posed fewer than two of ``frames`` frames: the
    likely cause and the flag that gets poses anyway."""
    cause = {"orbslam3": "ORB-SLAM3 starts on a stereo pair with more than 500 matched ORB features: black, "
                         "textureless or very small frames?",
             "file": "its rows are all NaN or none matches a frame"}.get(backend, "too little texture or overlap?")
    fix = ("the clip has ground-truth poses: rerun with --poses gt" if has_gt else
           "try --poses colmap-rig, or give a trajectory with --set poses.backend=file --set poses.file=PATH")
    return f"{backend} posed {posed} of {frames} frames ({cause}); {fix}"


def motion_warning(T_wc: np.ndarray, baseline: float) -> str | None:
    """A message when the posed frames ``(N, 4, 4)`` barely move or only rotate, else None.

    Stereo still gives metric depth per frame, but temporal pairs then carry no parallax:
    L^T cannot correct depth (a pure rotation maps pixels by a homography, whatever the
    depth), and the multi-view consistency check only compares stereo depth with itself.
    """
    if len(T_wc) < 2:
        return None
    centres = T_wc[:, :3, 3]
    travel = float(np.linalg.norm(centres - centres[0], axis=1).max())
    cos = (np.einsum("nij,ij->n", T_wc[:, :3, :3], T_wc[0, :3, :3]) - 1.0) / 2.0
    turn = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())
    if travel >= 0.5 * baseline:
        return None
    if turn < 2.0:
        return (f"the camera hardly moves ({travel:.3f} m, {turn:.1f} deg over {len(T_wc)} frames): temporal "
                "consistency has no parallax to work with; depth and mesh come from stereo alone")
    return (f"the camera rotates in place ({turn:.0f} deg, {travel:.3f} m of travel): temporal pairs carry no "
            "parallax, so L^T cannot correct depth; depth and mesh come from stereo alone")


