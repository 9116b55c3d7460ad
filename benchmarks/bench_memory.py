"""Peak memory of ``ecsv-recon fuse`` against sequence length.

Renders synthetic sequences of 50 and 500 frames (160x120, GT poses, compact depth,
TTT 1 epoch) and runs ``fuse`` on each in a fresh process, reading that process's peak
RSS from the kernel (``wait4``). Prints both and their ratio. ``--preset room`` (a handheld
orbit in a closed room) keeps the scene's extent, hence the voxel grid, the same for both
lengths, so its ratio isolates the growth with the number of frames; ``street`` drives ten
times further in 500 frames, so its TSDF grid grows too.

Usage: python benchmarks/bench_memory.py [--preset street|room] [--frames 50 500] [--work DIR]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ecsv_recon.synth import get_preset, render_sequence

FUSE_ARGS = ["--poses", "gt", "--set", "ttt.epochs=1", "--set", "ingest.width=160", "--set", "ingest.height=120",
             "--set", "export.report=false"]


def peak_rss_mib(cmd: list[str]) -> tuple[float, float]:
    """Run ``cmd``; return (its peak resident set size in MiB, wall seconds)."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{proc.stderr.read().decode()[-2000:]}")
    return usage.ru_maxrss / 1024.0, time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[50, 500])
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--preset", default="street", choices=["street", "room"])
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_memory_"))
    exe = [sys.executable, "-m", "ecsv_recon_cli", "fuse"]
    rows = []
    for n in args.frames:
        seq = work / f"{args.preset}_{n}"
        if not (seq / "rig.yaml").exists():
            render_sequence(seq, get_preset(args.preset, frames=n, width=160, height=120, supersample=1), seed=0)
        rss, secs = peak_rss_mib(exe + [str(seq), "-o", str(work / f"run_{args.preset}_{n}")] + FUSE_ARGS)
        rows.append((n, rss, secs))
        print(f"{n:5d} frames: peak RSS {rss:8.1f} MiB, {secs:7.1f} s", flush=True)
    (n0, r0, _), (n1, r1, _) = rows[0], rows[-1]
    print(f"frames x{n1 / n0:.1f} -> peak RSS x{r1 / r0:.2f}")


if __name__ == "__main__":
    main()
