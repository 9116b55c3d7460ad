"""The ORB-SLAM3 child process of :func:`.orbslam3.run_orbslam3`: spawn, stream, collect.

The child (:mod:`ecsv_recon.poses._orbslam3_worker`) reads frames from its stdin: a
:data:`~._orbslam3_worker.HEADER` (``FRM1``, index, 0, time relative to the first frame
in s, height, width) followed by the grey ``(H, W)`` uint8 left and right images, then an
``END0`` header. It answers one JSON line per message: a ``ready`` line after loading
the vocabulary, one line per frame (``i``, ``state``, ``pose_valid``, ``T_wc`` as 16
row-major numbers of the left camera's camera-to-world pose in the map frame,
``track_s``), and a last line after shutdown (``saved``: the final trajectory file was
written). Its stderr goes to a log file whose tail a :class:`OrbSlam3Crash` carries.

Frames are read and converted here one at a time by a writer thread (the next frame is
read while the child tracks the current one); a reader thread queues the child's lines so
that every wait has a timeout.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import UserError
from ..progress import Progress
from ..sequence import StereoSequence
from ._orbslam3_worker import HEADER

#: what a crash message says in place of the log's path when the log went with a temporary folder
LOG_REMOVED_HINT = "removed with the temporary work folder; pass work_dir to keep it"


class OrbSlam3Crash(RuntimeError):
    """The ORB-SLAM3 child process died; ``phase`` is ``start``, ``tracking`` or ``shutdown``."""

    def __init__(self, message: str, phase: str) -> None:
        super().__init__(message)
        self.phase = phase


@dataclass
class TrackingRun:
    """What one ORB-SLAM3 run sent back, per frame, before segments and refinement.

    ``T_wc``: ``(N, 4, 4)`` left camera-to-world in ORB-SLAM3's map frame at tracking time,
    NaN where the frame is not trusted; ``valid``: ``(N,)`` bool, state ``OK`` with a
    finite pose; ``states``: ORB-SLAM3's tracking state per frame. ``ready`` / ``done``:
    the child's start and shutdown messages (``done`` is empty after a crash at shutdown,
    which ``shutdown_note`` then describes). ``slam_s``: summed ``track_s`` of the frames.
    ``t_ready``, ``t_tracked``, ``t_end``: ``time.perf_counter()`` after the vocabulary
    load, after the last frame, after shutdown. ``final_path``: where the child saves its
    final trajectory (TUM, times relative to the first frame).
    """

    T_wc: np.ndarray
    valid: np.ndarray
    states: list[str]
    ready: dict
    final_path: Path
    done: dict = field(default_factory=dict)
    shutdown_note: str | None = None
    slam_s: float = 0.0
    t_ready: float = 0.0
    t_tracked: float = 0.0
    t_end: float = 0.0


def _grey(img: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 grey of an RGB ``(H, W, 3)`` or grey image."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img, dtype=np.uint8)


def _log_tail(path: Path, n: int = 15) -> str:
    """The last ``n`` lines of the child's log ("" if unreadable)."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


class _Child:
    """One running ORB-SLAM3 child: its pipes, its log and the errors of the writer thread."""

    def __init__(self, argv: list[str], log_path: Path, timeout_s: float) -> None:
        env = dict(os.environ)
        env.setdefault("OMP_NUM_THREADS", "2")
        self.log_path = log_path
        self.timeout_s = timeout_s
        self.log = open(log_path, "wb")
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, env=env,
                                     cwd=str(Path(__file__).resolve().parents[2]))
        self.lines: queue.Queue = queue.Queue()
        self.write_error: list[BaseException] = []
        self.phase = "start"
        threading.Thread(target=self._read_lines, daemon=True).start()

    def _read_lines(self) -> None:
        for raw in self.proc.stdout:
            self.lines.put(raw)
        self.lines.put(None)

    def start_writer(self, seq: StereoSequence, t0: float) -> threading.Thread:
        """Stream every frame of ``seq`` (times relative to ``t0`` s) to the child, in a thread."""
        thread = threading.Thread(target=self._write_frames, args=(seq, t0), daemon=True)
        thread.start()
        return thread

    def _write_frames(self, seq: StereoSequence, t0: float) -> None:
        stdin = self.proc.stdin
        try:
            for i in range(len(seq)):
                fr = seq.frame(i)
                left, right = _grey(fr.left), _grey(fr.right)
                h, w = left.shape
                stdin.write(HEADER.pack(b"FRM1", i, 0, float(fr.timestamp) - t0, h, w))
                stdin.write(left.tobytes())
                stdin.write(right.tobytes())
            stdin.write(HEADER.pack(b"END0", 0, 0, 0.0, 0, 0))
            stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            self.write_error.append(exc)
        except BaseException as exc:  # e.g. InputError from a bad image: re-raised by fail() / finish()
            self.write_error.append(exc)
        finally:
            try:
                stdin.close()
            except OSError:
                pass

    def fail(self, why: str) -> OrbSlam3Crash:
        """The crash to raise after the child stopped answering (a bad frame's UserError is raised instead)."""
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.close()
        for exc in self.write_error:
            if isinstance(exc, UserError):
                raise exc
        rc = self.proc.returncode
        sig = f" (signal {-rc})" if rc is not None and rc < 0 else f" (exit code {rc})"
        return OrbSlam3Crash(f"ORB-SLAM3 process {why}{sig}; last lines of its log {self.log_path}:\n"
                             f"{_log_tail(self.log_path)}", self.phase)

    def next_msg(self, what: str, wait_s: float | None = None) -> dict:
        """The child's next JSON message; silence for ``wait_s`` (default ``timeout_s``), EOF or garbage is a crash."""
        wait_s = self.timeout_s if wait_s is None else wait_s
        try:
            raw = self.lines.get(timeout=wait_s)
        except queue.Empty:
            raise self.fail(f"sent nothing for {wait_s:.0f} s while {what}") from None
        if raw is None:
            raise self.fail(f"ended while {what}")
        try:
            return json.loads(raw)
        except ValueError:
            raise self.fail(f"sent a malformed line while {what}") from None

    def finish(self, writer: threading.Thread) -> None:
        """Wait for the writer and the child to end; re-raise a writer error that is not a closed pipe."""
        writer.join(timeout=5)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if not self.log.closed:
            self.log.close()
        for exc in self.write_error:
            if not isinstance(exc, (BrokenPipeError, OSError)):
                raise exc

    def kill(self) -> None:
        """Never leave the child running (Ctrl-C, a bad frame, a crash report)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self.log.closed:
            self.log.close()


def _collect_frames(child: _Child, n: int, progress: Progress) -> tuple[np.ndarray, np.ndarray, list[str], float]:
    """Read the ``n`` per-frame messages: ``T_wc`` (n, 4, 4), ``valid`` (n,), states, summed SLAM seconds."""
    T_wc = np.full((n, 4, 4), np.nan)
    valid = np.zeros(n, dtype=bool)
    states = ["NOT_PROCESSED"] * n
    progress.start("orbslam3: tracking", n)
    recent: deque = deque(maxlen=20)
    slam_s = 0.0
    for _ in range(n):
        msg = child.next_msg("tracking")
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
    return T_wc, valid, states, slam_s


def track_in_child(seq: StereoSequence, vocab_path: Path, settings: Path, log_path: Path, progress: Progress,
                   timeout_s: float, python: str, refine: bool = True, min_frame_s: float = 0.0) -> TrackingRun:
    """Run ORB-SLAM3 STEREO on every frame of ``seq`` in a child process, once.

    ``settings``: the ORB-SLAM3 settings YAML; ``log_path``: the child's stderr (its
    folder also receives ``orbslam3_final.tum`` when ``refine``). Raises
    :class:`OrbSlam3Crash` when the child dies or stays silent for ``timeout_s`` before
    every frame's pose has arrived; a crash at shutdown only sets ``shutdown_note``.
    """
    final_path = log_path.parent / "orbslam3_final.tum"
    if final_path.exists():
        final_path.unlink()
    progress.start("orbslam3: loading vocabulary", None)  # before the child exists: an interrupt names this stage
    child = _Child([python, "-m", "ecsv_recon.poses._orbslam3_worker", str(vocab_path), str(settings),
                    str(final_path) if refine else "", repr(float(min_frame_s))], log_path, timeout_s)
    try:
        # the official 139 MB ORBvoc.txt takes tens of seconds to parse
        ready = child.next_msg("loading the vocabulary and settings", max(timeout_s, 600.0))
        progress.end()
        run = TrackingRun(np.empty((0, 4, 4)), np.zeros(0, bool), [], ready, final_path, t_ready=time.perf_counter())
        child.phase = "tracking"
        writer = child.start_writer(seq, float(seq.timestamps[0]))
        run.T_wc, run.valid, run.states, run.slam_s = _collect_frames(child, len(seq), progress)
        run.t_tracked = time.perf_counter()
        child.phase = "shutdown"
        try:
            run.done = child.next_msg("shutting down")
        except OrbSlam3Crash as exc:  # every frame's pose has arrived: keep them
            run.shutdown_note = f"ORB-SLAM3 crashed after tracking ({str(exc).splitlines()[0]}): tracking-time poses"
        child.finish(writer)
        run.t_end = time.perf_counter()
        return run
    except BaseException:
        child.kill()
        raise
