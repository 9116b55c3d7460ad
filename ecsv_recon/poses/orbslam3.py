"""Metric stereo poses with ORB-SLAM3 (PyPI ``pyorbslam3``, GPL-3.0) in a subprocess.

ORB-SLAM3 ``exit()``s on a missing settings key and can segfault on some settings, so it
runs in a child process (:mod:`ecsv_recon.poses._orbslam3_worker`). Frames are read here
one at a time, converted to grey and streamed through a pipe by a writer thread (the
next frame is read while the child tracks the current one); images are never all in
memory. A crash becomes a :class:`RuntimeError` carrying the tail of the child's log.
The child process and its pipes are :mod:`.orbslam3_process`; this module writes the
settings, retries a crash during tracking and turns the per-frame answers into a
:class:`PoseResult`.

Frames: pyorbslam3 returns ``pose_cw`` (world-to-camera) and ``pose_wc`` (its inverse)
of the left camera in the map frame; we use ``pose_wc`` and re-express each map
(segment) relative to its first tracked frame. Only ``state == OK`` is trusted
(``RECENTLY_LOST`` can carry ``pose_valid=True`` with a garbage pose). A LOST or
NOT_INITIALIZED state between OK frames means ORB-SLAM3 started a new map: the next OK
frame starts a new segment.
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..progress import NullProgress, Progress
from ..rig import StereoRig
from ..sequence import StereoSequence
from .orbslam3_process import (
    LOG_REMOVED_HINT,
    OrbSlam3Crash,
    TrackingRun,
    track_in_child,
)
from .result import PoseResult, rebase_segments, segments_from_runs
from .vocab import resolve_vocabulary

__all__ = ["MIN_LEVEL_SIZE", "NEW_MAP_STATES", "OrbSlam3Crash", "pyramid_levels", "run_orbslam3", "settings_yaml"]

NEW_MAP_STATES = {"LOST", "NOT_INITIALIZED", "SYSTEM_NOT_READY", "NO_IMAGES_YET"}


MIN_LEVEL_SIZE = 48  # px: ORB-SLAM3's extractor needs room for its 19 px border per level
ORB_BORDER = 16  # px: the extractor's keypoint area is the level less 16 px on every side


def pyramid_levels(width: int, height: int, scale: float = 1.2, max_levels: int = 8) -> int:
    """ORB pyramid levels ORB-SLAM3 can extract features on, at most ``max_levels``.

    Each level must keep >= MIN_LEVEL_SIZE px on its short side (smaller, ORB-SLAM3 aborts with
    ``std::length_error``), and its keypoint area, the level less :data:`ORB_BORDER` px on
    every side, must be at least half as wide as it is tall: the extractor's quadtree starts
    with ``round(width / height)`` nodes of that area and crashes (signal 11) on none, so tall
    portrait frames (9:16) get fewer levels. The level sizes are computed as ORBextractor
    computes them (float32 scale factors, ``cvRound``), since one pixel decides.
    """
    levels = 0
    factor = np.float32(1.0)
    for level in range(max_levels):
        if level:
            factor = np.float32(factor * np.float32(scale))
        inv = np.float32(1.0) / factor
        w, h = (int(np.rint(np.float32(n) * inv)) for n in (width, height))
        # C's round(x) >= 1 is x >= 0.5 (halves away from zero)
        if min(w, h) < MIN_LEVEL_SIZE or 2 * (w - 2 * ORB_BORDER) < h - 2 * ORB_BORDER:
            break
        levels += 1
    return levels


def settings_yaml(rig: StereoRig, fps: float, n_features: int = 1200, th_depth: float = 40.0,
                  ini_fast: int = 20, min_fast: int = 7) -> str:
    """ORB-SLAM3 settings (legacy key form) for a rectified stereo rig.

    Images reach ORB-SLAM3 rectified and undistorted (the readers rectify), so the
    distortion is zero and ``Camera.bf = fx * baseline``. The pyramid depth follows the
    image size (see :func:`pyramid_levels`).
    """
    K = rig.K_left
    vals = {
        "Camera.type": '"PinHole"',
        "Camera.fx": K[0, 0], "Camera.fy": K[1, 1], "Camera.cx": K[0, 2], "Camera.cy": K[1, 2],
        "Camera.k1": 0.0, "Camera.k2": 0.0, "Camera.p1": 0.0, "Camera.p2": 0.0, "Camera.k3": 0.0,
        "Camera.width": int(rig.width), "Camera.height": int(rig.height),
        "Camera.fps": float(fps), "Camera.bf": K[0, 0] * rig.baseline, "Camera.RGB": 0,
        "ThDepth": float(th_depth),
        "ORBextractor.nFeatures": int(n_features), "ORBextractor.scaleFactor": 1.2,
        "ORBextractor.nLevels": max(1, pyramid_levels(rig.width, rig.height)), "ORBextractor.iniThFAST": int(ini_fast),
        "ORBextractor.minThFAST": int(min_fast),
        "Viewer.KeyFrameSize": 0.6, "Viewer.KeyFrameLineWidth": 2.0, "Viewer.GraphLineWidth": 1.0,
        "Viewer.PointSize": 2.0, "Viewer.CameraSize": 0.7, "Viewer.CameraLineWidth": 3.0,
        "Viewer.ViewpointX": 0.0, "Viewer.ViewpointY": -100.0, "Viewer.ViewpointZ": -0.1,
        "Viewer.ViewpointF": 2000.0,
    }
    lines = ["%YAML:1.0", "---"]
    for key, v in vals.items():
        if isinstance(v, str):
            lines.append(f"{key}: {v}")
        elif isinstance(v, int):
            lines.append(f"{key}: {v}")
        else:
            lines.append(f"{key}: {float(v):.9f}")
    return "\n".join(lines) + "\n"


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished children."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _check_input(seq: StereoSequence) -> None:
    """At least 2 frames, a rectified row-aligned rig, images large enough for one ORB level."""
    n = len(seq)
    if n < 2:
        raise InputError(f"pose estimation needs at least 2 frames (the sequence has {n})", seq.root)
    rig = seq.rig
    if not rig.rectified:
        raise InputError("orbslam3 needs a rectified rig (the readers rectify EuRoC-style input)", seq.root)
    if not rig.row_aligned:
        raise InputError("orbslam3 expects a rectified rig whose right camera is a pure x shift", seq.root)
    if pyramid_levels(rig.width, rig.height) < 1:
        why = (f"too small for ORB-SLAM3 (needs at least {MIN_LEVEL_SIZE} px on the short side)"
               if min(rig.width, rig.height) < MIN_LEVEL_SIZE else
               f"too narrow for ORB-SLAM3's feature extractor (width - {2 * ORB_BORDER} px must be at least half "
               f"of height - {2 * ORB_BORDER} px)")
        raise InputError(f"images of {rig.width}x{rig.height} px are {why}; use another pose source (colmap-rig)",
                         seq.root)


@contextmanager
def _work_folder(work_dir: Path | None) -> Iterator[tuple[Path, bool]]:
    """``(folder, temporary)``: ``work_dir`` (created) or a temporary folder removed on exit."""
    if work_dir is not None:
        work_dir = Path(work_dir).resolve()  # the child runs in another folder
        work_dir.mkdir(parents=True, exist_ok=True)
        yield work_dir, False
        return
    with tempfile.TemporaryDirectory(prefix="ecsv-orbslam3-") as tmp:
        yield Path(tmp), True


def run_orbslam3(
    seq: StereoSequence,
    *,
    vocab: Path | None = None,
    progress: Progress | None = None,
    work_dir: Path | None = None,
    n_features: int = 1200,
    th_depth: float = 40.0,
    timeout_s: float = 120.0,
    retries: int = 1,
    refine: bool = True,
    min_frame_s: float = 0.0,
    python: str | None = None,
) -> PoseResult:
    """Track ``seq`` with ORB-SLAM3 STEREO.

    Args:
        vocab: DBoW2 text vocabulary (default: the shipped one, see :mod:`.vocab`).
        work_dir: where the settings YAML and ``orbslam3.log`` go (default: a temp dir,
            removed afterwards).
        n_features: ORB features per image; th_depth: ORB-SLAM3's close/far threshold in
            baselines.
        timeout_s: abort if the child sends nothing for this long (seconds).
        refine: replace the per-frame (tracking-time) poses by ORB-SLAM3's final
            trajectory (poses through their reference keyframes after the last local
            bundle adjustment) when the run stayed in one map.
        min_frame_s: pace the feed: each frame takes at least this long (seconds), which
            leaves ORB-SLAM3's mapping thread time on a busy machine (0 = as fast as possible).
        retries: reruns after a crash *during tracking* (ORB-SLAM3 is not deterministic
            and rarely aborts mid-run); a crash while starting is never retried.
        python: interpreter for the child (default: this one).
    Returns:
        :class:`PoseResult`: ``T_wc`` ``(N, 4, 4)`` left camera-to-world in metres, each
        segment (map) relative to its own first tracked frame, NaN rows for untrusted
        frames; timings ``start`` (spawn + vocabulary load), ``track``,
        ``shutdown``, ``total`` (wall seconds) and ``cpu`` (CPU seconds of both processes).
    Raises:
        UserError: no frames / not enough frames tracked to say anything.
        OrbSlam3Crash (a RuntimeError): the ORB-SLAM3 process crashed (message has its log tail).
    """
    progress = progress or NullProgress()
    _check_input(seq)
    vocab_path = resolve_vocabulary(vocab)
    t_start = time.perf_counter()
    with _work_folder(work_dir) as (work, temporary):
        fps = 1.0 / float(np.median(np.diff(seq.timestamps)))
        settings = work / "orbslam3_settings.yaml"
        settings.write_text(settings_yaml(seq.rig, fps, n_features, th_depth))
        log_path = work / "orbslam3.log"
        cpu0 = _cpu_seconds()
        crashes: list[str] = []
        for attempt in range(retries + 1):
            try:
                res = _run(seq, vocab_path, settings, log_path, progress, timeout_s, python or sys.executable,
                           t_start if attempt == 0 else time.perf_counter(), refine, min_frame_s)
            except OrbSlam3Crash as exc:
                if exc.phase != "tracking" or attempt == retries:
                    if temporary:  # the log goes with the temp dir: say so, and how to keep it
                        raise OrbSlam3Crash(str(exc).replace(f"its log {log_path}", f"its log ({LOG_REMOVED_HINT})"),
                                            exc.phase) from None
                    raise
                crashes.append(str(exc).splitlines()[0])
                progress.warn(f"ORB-SLAM3 crashed ({crashes[-1]}); retrying")
                continue
            res.timings["cpu"] = _cpu_seconds() - cpu0
            if crashes:
                res.notes.append(f"ORB-SLAM3 crashed {len(crashes)} time(s) and was rerun "
                                 f"(timings are of the last run): {crashes[0]}")
            return res
        raise AssertionError("unreachable")


def _read_final_trajectory(path: Path, rel_times: np.ndarray) -> dict[int, np.ndarray] | None:
    """Frame index -> ``T_wc`` from ORB-SLAM3's ``SaveTrajectoryTUM`` file.

    Its timestamps carry 6 significant digits, so frames are matched to the nearest
    relative timestamp; None if the file is missing or the match is ambiguous.
    """
    from ..traj.io import read_trajectory

    if not path.is_file():
        return None
    try:
        traj = read_trajectory(path, "tum")
    except InputError:
        return None
    spacing = float(np.min(np.diff(rel_times))) if len(rel_times) > 1 else 1.0
    out: dict[int, np.ndarray] = {}
    for t, T in zip(traj.timestamps, traj.T_wc):
        j = int(np.argmin(np.abs(rel_times - t)))
        precision = 10.0 ** (np.floor(np.log10(max(abs(t), 1e-9))) - 5)  # 6 significant digits
        if abs(rel_times[j] - t) > max(precision, 1e-6) or precision > 0.25 * spacing or j in out:
            return None
        if not np.all(np.isfinite(T)):
            return None
        out[j] = T
    return out


def _run(seq, vocab_path, settings, log_path, progress, timeout_s, python, t_start, refine=True,
         min_frame_s=0.0) -> PoseResult:
    """One ORB-SLAM3 run (:func:`.orbslam3_process.track_in_child`) as a :class:`PoseResult`."""
    run = track_in_child(seq, vocab_path, settings, log_path, progress, timeout_s, python, refine, min_frame_s)
    return _pose_result(seq, run, t_start, refine)


def map_segments(states: list[str], valid: np.ndarray) -> list[tuple[int, int]]:
    """Segments (maps) of the valid frames: a new map starts at the first valid frame after
    a LOST / NOT_INITIALIZED state (:data:`NEW_MAP_STATES`) that followed a valid frame."""
    n = len(states)
    breaks = np.zeros(n, dtype=bool)
    pending = False
    seen_ok = False
    for i, s in enumerate(states):
        if s in NEW_MAP_STATES and seen_ok:
            pending = True
        if valid[i]:
            breaks[i] = pending or not seen_ok
            pending = False
            seen_ok = True
    return segments_from_runs(valid, breaks)


def _refine_with_final(seq: StereoSequence, run: TrackingRun) -> str:
    """Replace ``run.T_wc`` of the valid frames by the final trajectory's when it covers them all; the note."""
    rel_times = np.asarray(seq.timestamps, dtype=np.float64) - float(seq.timestamps[0])
    final = _read_final_trajectory(run.final_path, rel_times) if run.done.get("saved") else None
    idx = np.nonzero(run.valid)[0]
    if final is not None and all(int(i) in final for i in idx):
        for i in idx:
            run.T_wc[i] = final[int(i)]
        return "poses from ORB-SLAM3's final trajectory (after its last local bundle adjustment)"
    return "ORB-SLAM3's final trajectory was not usable: tracking-time poses"


def _pose_result(seq: StereoSequence, run: TrackingRun, t_start: float, refine: bool) -> PoseResult:
    """Segments, optional refinement, notes and timings (s) of one run; ``T_wc`` rebased per segment."""
    segments = map_segments(run.states, run.valid)
    notes = ["metric scale from the stereo baseline; poses relative to the first tracked frame"]
    if run.shutdown_note:
        notes.append(run.shutdown_note)
    elif refine and len(segments) == 1:
        notes.append(_refine_with_final(seq, run))
    T_out = rebase_segments(run.T_wc, run.valid, segments)
    if len(segments) > 1:
        notes.append(f"tracking was lost: {len(segments)} segments (maps) with unrelated frames; "
                     "each is relative to its own first frame")
    if int(run.valid.sum()) == 0:
        notes.append("no frame was tracked (state OK): 0 frames posed; ORB-SLAM3 initialises on a stereo "
                     "pair with more than 500 matched ORB features (black or textureless frames?)")
    n_rl = sum(s == "RECENTLY_LOST" for s in run.states)
    if n_rl:
        notes.append(f"{n_rl} frames RECENTLY_LOST (not trusted, marked invalid)")
    timings = {
        "start": run.t_ready - t_start,
        "vocab_load": float(run.ready.get("load_s", 0.0)),
        "track": run.t_tracked - run.t_ready,
        "shutdown": run.t_end - run.t_tracked,
        "slam_track_calls": run.slam_s,
        "total": run.t_end - t_start,
    }
    return PoseResult("orbslam3", T_out, run.valid, run.states, segments, timings, notes)
