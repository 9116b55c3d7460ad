"""Metric stereo poses with ORB-SLAM3 (PyPI ``pyorbslam3``, GPL-3.0) in a subprocess.

ORB-SLAM3 ``exit()``s on a missing settings key and can segfault on some settings, so it
runs in a child process (:mod:`ecsv_recon.poses._orbslam3_worker`). Frames are read here
one at a time, converted to grey and streamed through a pipe by a writer thread (the
next frame is read while the child tracks the current one); images are never all in
memory. A crash becomes a :class:`RuntimeError` carrying the tail of the child's log.

Frames: pyorbslam3 returns ``pose_cw`` (world-to-camera) and ``pose_wc`` (its inverse)
of the left camera in the map frame; we use ``pose_wc`` and re-express each map
(segment) relative to its first tracked frame. Only ``state == OK`` is trusted
(``RECENTLY_LOST`` can carry ``pose_valid=True`` with a garbage pose). A LOST or
NOT_INITIALIZED state between OK frames means ORB-SLAM3 started a new map: the next OK
frame starts a new segment.
"""

from __future__ import annotations

import json
import math
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, UserError
from ..progress import NullProgress, Progress
from ..rig import StereoRig
from ..sequence import StereoSequence
from ._orbslam3_worker import HEADER
from .result import PoseResult, rebase_segments, segments_from_runs
from .vocab import resolve_vocabulary

class OrbSlam3Crash(RuntimeError):
    """The ORB-SLAM3 child process died; ``phase`` is ``start``, ``tracking`` or ``shutdown``."""

    def __init__(self, message: str, phase: str) -> None:
        super().__init__(message)
        self.phase = phase


NEW_MAP_STATES = {"LOST", "NOT_INITIALIZED", "SYSTEM_NOT_READY", "NO_IMAGES_YET"}


MIN_LEVEL_SIZE = 48  # px: ORB-SLAM3's extractor needs room for its 19 px border per level


def pyramid_levels(width: int, height: int, scale: float = 1.2, max_levels: int = 8) -> int:
    """ORB pyramid levels whose smallest image keeps >= MIN_LEVEL_SIZE px on its short side.

    ORB-SLAM3 aborts (``std::length_error``) when a level is smaller than its border.
    """
    short = min(width, height)
    if short < MIN_LEVEL_SIZE:
        return 0
    return int(min(max_levels, 1 + math.floor(math.log(short / MIN_LEVEL_SIZE) / math.log(scale))))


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


def _grey(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img, dtype=np.uint8)


def _log_tail(path: Path, n: int = 15) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


def _check_rig(seq: StereoSequence) -> None:
    rig = seq.rig
    if not rig.rectified:
        raise InputError("orbslam3 needs a rectified rig (the readers rectify EuRoC-style input)", seq.root)
    if not rig.row_aligned:
        raise InputError("orbslam3 expects a rectified rig whose right camera is a pure x shift", seq.root)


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
        :class:`PoseResult` with timings ``start`` (spawn + vocabulary load), ``track``,
        ``shutdown``, ``total`` (wall seconds) and ``cpu`` (CPU seconds of both processes).
    Raises:
        UserError: no frames / not enough frames tracked to say anything.
        OrbSlam3Crash (a RuntimeError): the ORB-SLAM3 process crashed (message has its log tail).
    """
    progress = progress or NullProgress()
    n = len(seq)
    if n < 2:
        raise InputError(f"pose estimation needs at least 2 frames (the sequence has {n})", seq.root)
    _check_rig(seq)
    if pyramid_levels(seq.rig.width, seq.rig.height) < 1:
        raise InputError(f"images of {seq.rig.width}x{seq.rig.height} px are too small for ORB-SLAM3 "
                         f"(needs at least {MIN_LEVEL_SIZE} px on the short side)", seq.root)
    vocab_path = resolve_vocabulary(vocab)
    t_start = time.perf_counter()
    tmp = None
    if work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="ecsv-orbslam3-")
        work_dir = Path(tmp.name)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    fps = 1.0 / float(np.median(np.diff(seq.timestamps))) if n > 1 else 10.0
    settings = work_dir / "orbslam3_settings.yaml"
    settings.write_text(settings_yaml(seq.rig, fps, n_features, th_depth))
    log_path = work_dir / "orbslam3.log"
    cpu0 = _cpu_seconds()
    try:
        crashes: list[str] = []
        for attempt in range(retries + 1):
            try:
                res = _run(seq, vocab_path, settings, log_path, progress, timeout_s, python or sys.executable,
                           t_start if attempt == 0 else time.perf_counter(), refine, min_frame_s)
            except OrbSlam3Crash as exc:
                if exc.phase != "tracking" or attempt == retries:
                    if tmp is not None:  # the log goes with the temp dir: say how to keep it
                        msg = str(exc).replace(f"its log {log_path}", "its log (pass work_dir / --keep-work to keep it)")
                        raise OrbSlam3Crash(msg, exc.phase) from None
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
    finally:
        if tmp is not None:
            tmp.cleanup()


def _read_final_trajectory(path: Path, rel_times: np.ndarray) -> dict[int, np.ndarray] | None:
    """Frame index -> ``T_wc`` from ORB-SLAM3's ``SaveTrajectoryTUM`` file.

    Its timestamps carry 6 significant digits, so frames are matched to the nearest
    relative timestamp; None if the file is missing or the match is ambiguous.
    """
    from ..errors import InputError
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
    n = len(seq)
    t0 = float(seq.timestamps[0])
    final_path = log_path.parent / "orbslam3_final.tum"
    if final_path.exists():
        final_path.unlink()
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "2")
    log = open(log_path, "wb")
    proc = subprocess.Popen(
        [python, "-m", "ecsv_recon.poses._orbslam3_worker", str(vocab_path), str(settings),
         str(final_path) if refine else "", repr(float(min_frame_s))],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env,
        cwd=str(Path(__file__).resolve().parents[2]),
    )
    try:
        lines: queue.Queue = queue.Queue()

        def reader() -> None:
            for raw in proc.stdout:
                lines.put(raw)
            lines.put(None)

        write_error: list[BaseException] = []

        def writer() -> None:
            try:
                for i in range(n):
                    fr = seq.frame(i)
                    left, right = _grey(fr.left), _grey(fr.right)
                    h, w = left.shape
                    proc.stdin.write(HEADER.pack(b"FRM1", i, 0, float(fr.timestamp) - t0, h, w))
                    proc.stdin.write(left.tobytes())
                    proc.stdin.write(right.tobytes())
                proc.stdin.write(HEADER.pack(b"END0", 0, 0, 0.0, 0, 0))
                proc.stdin.flush()
            except (BrokenPipeError, OSError) as exc:
                write_error.append(exc)
            except BaseException as exc:  # e.g. InputError from a bad image: re-raised below
                write_error.append(exc)
            finally:
                try:
                    proc.stdin.close()
                except OSError:
                    pass

        threading.Thread(target=reader, daemon=True).start()

        phase = ["start"]

        def fail(why: str) -> OrbSlam3Crash:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()
            for exc in write_error:
                if isinstance(exc, UserError):
                    raise exc
            rc = proc.returncode
            sig = f" (signal {-rc})" if rc is not None and rc < 0 else f" (exit code {rc})"
            return OrbSlam3Crash(f"ORB-SLAM3 process {why}{sig}; last lines of its log {log_path}:\n"
                                 f"{_log_tail(log_path)}", phase[0])

        def next_msg(what: str, wait_s: float = timeout_s) -> dict:
            try:
                raw = lines.get(timeout=wait_s)
            except queue.Empty:
                raise fail(f"sent nothing for {wait_s:.0f} s while {what}") from None
            if raw is None:
                raise fail(f"ended while {what}")
            try:
                return json.loads(raw)
            except ValueError:
                raise fail(f"sent a malformed line while {what}") from None

        progress.start("orbslam3: loading vocabulary", None)
        # the official 139 MB ORBvoc.txt takes tens of seconds to parse
        ready = next_msg("loading the vocabulary and settings", max(timeout_s, 600.0))
        progress.end()
        t_ready = time.perf_counter()
        phase[0] = "tracking"
        wt = threading.Thread(target=writer, daemon=True)
        wt.start()
        T_wc = np.full((n, 4, 4), np.nan)
        valid = np.zeros(n, dtype=bool)
        states = ["NOT_PROCESSED"] * n
        progress.start("orbslam3: tracking", n)
        recent: deque = deque(maxlen=20)
        slam_s = 0.0
        for _ in range(n):
            msg = next_msg("tracking")
            i = int(msg["i"])
            states[i] = msg["state"]
            if msg["state"] == "OK" and msg.get("pose_valid") and "T_wc" in msg:
                T = np.array(msg["T_wc"], dtype=np.float64).reshape(4, 4)
                if np.all(np.isfinite(T)):
                    T_wc[i] = T
                    valid[i] = True
            recent.append(msg["track_s"])
            slam_s += float(msg["track_s"])
            progress.advance(1, ms_per_frame=1000 * float(np.mean(recent)))
        progress.end()
        t_tracked = time.perf_counter()
        phase[0] = "shutdown"
        shutdown_note = None
        try:
            done = next_msg("shutting down")
        except OrbSlam3Crash as exc:  # every frame's pose has arrived: keep them
            done = {}
            shutdown_note = f"ORB-SLAM3 crashed after tracking ({str(exc).splitlines()[0]}): tracking-time poses"
        wt.join(timeout=5)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if not log.closed:
            log.close()
        for exc in write_error:
            if not isinstance(exc, (BrokenPipeError, OSError)):
                raise exc
        t_end = time.perf_counter()

        # segments: a new map starts at the first OK frame after a LOST / NOT_INITIALIZED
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
        segments = segments_from_runs(valid, breaks)
        notes = ["metric scale from the stereo baseline; poses relative to the first tracked frame"]
        if shutdown_note:
            notes.append(shutdown_note)
        elif refine and len(segments) == 1:
            final = _read_final_trajectory(final_path, np.asarray(seq.timestamps, dtype=np.float64) - t0) \
                if done.get("saved") else None
            if final is not None and all(int(i) in final for i in np.nonzero(valid)[0]):
                for i in np.nonzero(valid)[0]:
                    T_wc[i] = final[int(i)]
                notes.append("poses from ORB-SLAM3's final trajectory (after its last local bundle adjustment)")
            else:
                notes.append("ORB-SLAM3's final trajectory was not usable: tracking-time poses")
        T_out = rebase_segments(T_wc, valid, segments)
        if len(segments) > 1:
            notes.append(f"tracking was lost: {len(segments)} segments (maps) with unrelated frames; "
                         "each is relative to its own first frame")
        n_ok = int(valid.sum())
        if n_ok == 0:
            notes.append("no frame was tracked (state OK): 0 frames posed; ORB-SLAM3 initialises on a stereo "
                         "pair with more than 500 matched ORB features (black or textureless frames?)")
        n_rl = sum(s == "RECENTLY_LOST" for s in states)
        if n_rl:
            notes.append(f"{n_rl} frames RECENTLY_LOST (not trusted, marked invalid)")
        timings = {
            "start": t_ready - t_start,
            "vocab_load": float(ready.get("load_s", 0.0)),
            "track": t_tracked - t_ready,
            "shutdown": t_end - t_tracked,
            "slam_track_calls": slam_s,
            "total": t_end - t_start,
        }
        return PoseResult("orbslam3", T_out, valid, states, segments, timings, notes)
    except BaseException:  # Ctrl-C, a bad frame, a crash report: never leave the child running
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if not log.closed:
            log.close()
        raise
