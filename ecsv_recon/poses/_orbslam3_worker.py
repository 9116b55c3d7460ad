"""Child process that runs ORB-SLAM3 (pyorbslam3) in STEREO mode.

Run as ``python -m ecsv_recon.poses._orbslam3_worker VOCAB SETTINGS [TRAJ_TUM [MIN_FRAME_S]]``. ORB-SLAM3 may
``exit()`` the process on a missing settings key or crash on odd input, so it never runs
inside the caller's process (see :mod:`ecsv_recon.poses.orbslam3`).

Protocol (binary, little-endian):
- parent -> child on stdin: per frame a header ``struct '<4siidii'`` = (b"FRM1", index,
  0, timestamp, height, width) followed by ``height*width`` bytes of the left grey image
  and as many of the right one; a header with magic ``b"END0"`` ends the stream.
- child -> parent on the original stdout: one JSON object per line: ``{"ready": ...}``
  after the vocabulary is loaded, one ``{"i", "state", "pose_valid", "T_cw", "T_wc",
  "n_points", "track_s"}`` per frame, and ``{"done": ..., "saved": ...}`` at the end, after
  ORB-SLAM3's final trajectory (every tracked frame re-expressed through its reference
  keyframe after the last local bundle adjustment) was written to ``TRAJ_TUM``. ORB-SLAM3's own
  console output goes to stderr (the C++ side writes to fd 1, which is redirected).
"""

from __future__ import annotations

import json
import os
import struct
import sys
import time

HEADER = struct.Struct("<4siidii")


def _read_exact(stream, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = stream.read(n - len(buf))
        if not chunk:
            raise EOFError("input ended in the middle of a frame")
        buf += chunk
    return bytes(buf)


def main(argv: list[str]) -> int:
    import signal

    # a Ctrl-C in the terminal reaches the whole process group: the parent decides what an
    # interrupt means (it kills this child), so this process does not die of it on its own
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    vocab, settings = argv[0], argv[1]
    traj_out = argv[2] if len(argv) > 2 else ""
    min_frame_s = float(argv[3]) if len(argv) > 3 else 0.0
    # Keep a private handle on the real stdout for results; send everything the C++
    # library prints to stderr instead.
    res_fd = os.dup(1)
    os.dup2(2, 1)
    out = os.fdopen(res_fd, "w", buffering=1)

    def send(obj: dict) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    import numpy as np
    import pyorbslam3

    t0 = time.perf_counter()
    slam = pyorbslam3.Slam(vocab, settings, pyorbslam3.Sensor.STEREO, use_viewer=False)
    send({"ready": True, "load_s": time.perf_counter() - t0})
    stdin = sys.stdin.buffer
    n = 0
    any_ok = False  # SaveTrajectoryTUM dereferences the first keyframe: segfaults without one
    while True:
        magic, index, _, ts, h, w = HEADER.unpack(_read_exact(stdin, HEADER.size))
        if magic == b"END0":
            break
        if magic != b"FRM1":
            raise ValueError(f"bad frame header {magic!r}")
        data = _read_exact(stdin, 2 * h * w)
        left = np.frombuffer(data, dtype=np.uint8, count=h * w).reshape(h, w)
        right = np.frombuffer(data, dtype=np.uint8, offset=h * w).reshape(h, w)
        t1 = time.perf_counter()
        r = slam.track_stereo(left, right, ts)
        dt = time.perf_counter() - t1
        if dt < min_frame_s:  # give ORB-SLAM3's mapping thread time, as a live camera would
            time.sleep(min_frame_s - dt)
        state = r.state.name
        any_ok = any_ok or state == "OK"
        msg = {"i": index, "state": state, "pose_valid": bool(r.pose_valid),
               "n_points": int(r.num_tracked_points), "track_s": dt}
        if r.pose_valid:
            msg["T_cw"] = np.asarray(r.pose_cw, dtype=np.float64).reshape(-1).tolist()
            msg["T_wc"] = np.asarray(r.pose_wc, dtype=np.float64).reshape(-1).tolist()
        send(msg)
        n += 1
    t2 = time.perf_counter()
    slam.shutdown()
    saved = False
    if traj_out and any_ok:
        try:
            slam.save_trajectory_tum(traj_out)
            saved = True
        except Exception:  # noqa: BLE001 - the per-frame poses already sent stay usable
            saved = False
    send({"done": True, "frames": n, "shutdown_s": time.perf_counter() - t2, "saved": saved})
    out.close()
    # Skip interpreter teardown: ORB-SLAM3's static destructors are not always clean.
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
