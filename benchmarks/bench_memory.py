"""Peak memory and seconds per frame of ``ecsv-recon fuse`` against the clip's length.

Renders synthetic sequences (``--frames``, default 50, 500 and 2,000, at ``--size``,
default 384x112, GT poses) and runs ``fuse`` on each in a fresh process, reading that
process's peak RSS from the kernel (``wait4``) and each stage's seconds from its record.
TTT runs over windows (``--window``, ``--overlap``; ``--window 0``: one run over the clip)
for ``--epochs`` (default 1: the cost per frame of TTT scales with the epochs, the shape of
the curve does not). Prints per length the peak RSS of the per-frame stages (ingest to
consistency, one process) and of fusion and export (a second process on the same run
folder: their memory follows the surface seen, the TSDF grid and the mesh), seconds per
frame per stage, the temporal inconsistency at the window borders against inside the
windows, and the ratios of the last length to the first.

``--preset room`` (the default: a hand-held orbit in a closed room) keeps the scene's
extent, hence the voxel grid, the same for every length, so the ratio isolates the growth
with the number of frames; ``street`` drives further the longer the clip, so its TSDF grid
grows too.

Usage: python benchmarks/bench_memory.py [--frames 50 500 2000] [--preset room|street]
       [--size 384x112] [--window 50] [--overlap 10] [--epochs 1] [--set KEY=VALUE ...] [--work DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ecsv_recon.synth import get_preset, render_sequence

STAGES = ("ingest", "poses", "flow", "depth", "ttt", "depth_export", "consistency", "fusion", "export")


def peak_rss_mib(cmd: list[str]) -> tuple[float, float]:
    """Run ``cmd``; return (its peak resident set size in MiB, wall seconds)."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{proc.stderr.read().decode()[-2000:]}")
    return usage.ru_maxrss / 1024.0, time.perf_counter() - start


def stage_seconds(run: Path) -> dict[str, float]:
    """Seconds of each stage that ran, from its record ``RUN/stages/<stage>.json``."""
    out = {}
    for s in STAGES:
        p = run / "stages" / f"{s}.json"
        if p.is_file():
            out[s] = float(json.loads(p.read_text())["seconds"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[50, 500, 2000])
    ap.add_argument("--preset", default="room", choices=["street", "room"])
    ap.add_argument("--size", default="384x112")
    ap.add_argument("--window", type=int, default=50)
    ap.add_argument("--overlap", type=int, default=10)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--set", dest="set_", action="append", default=[], help="extra config override for fuse")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.lower().split("x"))
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_memory_"))
    exe = [sys.executable, "-m", "ecsv_recon_cli", "fuse"]
    flags = ["--poses", "gt", "--set", f"ttt.epochs={args.epochs}", "--set", f"ttt.window={args.window}",
             "--set", f"ttt.window_overlap={args.overlap}"] + [x for kv in args.set_ for x in ("--set", kv)]
    rows = []
    for n in args.frames:
        seq = work / f"{args.preset}_{n}_{w}x{h}"
        if not (seq / "rig.yaml").exists():
            render_sequence(seq, get_preset(args.preset, frames=n, width=w, height=h, supersample=1), seed=0)
        run = work / f"run_{args.preset}_{n}_{w}x{h}_w{args.window}"
        # two processes: the per-frame stages, then fusion and export (whose memory follows the
        # surface the clip has seen, the TSDF grid and the mesh, not the number of frames)
        rss_frames, secs_frames = peak_rss_mib(exe + [str(seq), "-o", str(run), "--until", "consistency"] + flags)
        rss_fusion, secs_fusion = peak_rss_mib(exe + [str(seq), "-o", str(run)] + flags)
        rss, secs = max(rss_frames, rss_fusion), secs_frames + secs_fusion
        stages = stage_seconds(run)
        mesh = json.loads((run / "stages" / "fusion.json").read_text())["summary"]
        ttt = json.loads((run / "stages" / "ttt.json").read_text())["summary"]
        border = (ttt.get("border_consistency") or {}).get("ttt")
        rows.append({"frames": n, "peak_rss_mib": rss, "peak_rss_frame_stages_mib": rss_frames,
                     "peak_rss_fusion_export_mib": rss_fusion, "mesh_vertices": mesh["vertices"],
                     "wall_s": secs, "s_per_frame": secs / n,
                     "stage_s_per_frame": {k: v / n for k, v in stages.items()}, "border": border,
                     "windows": len(ttt.get("windows") or [[0, n]])})
        per = " ".join(f"{k} {v / n:.3f}" for k, v in stages.items())
        bc = f"; border/inside {border['border']:.4f}/{border['inside']:.4f} = {border['ratio']:.3f}" if border else ""
        print(f"{n:5d} frames: peak RSS {rss_frames:7.1f} MiB per-frame stages, {rss_fusion:7.1f} MiB fusion + export "
              f"({mesh['vertices']} mesh vertices), {secs:7.1f} s ({secs / n:.3f} s/frame; {per}){bc}", flush=True)
    a, b = rows[0], rows[-1]
    print(f"frames x{b['frames'] / a['frames']:.1f} -> peak RSS of the per-frame stages "
          f"x{b['peak_rss_frame_stages_mib'] / a['peak_rss_frame_stages_mib']:.2f}, of fusion + export "
          f"x{b['peak_rss_fusion_export_mib'] / a['peak_rss_fusion_export_mib']:.2f} (mesh vertices "
          f"x{b['mesh_vertices'] / max(a['mesh_vertices'], 1):.1f}), s/frame x{b['s_per_frame'] / a['s_per_frame']:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
