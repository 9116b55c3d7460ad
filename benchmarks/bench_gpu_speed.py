"""CPU against CUDA: the same ``fuse`` run (TTT, fusion, the whole pipeline) timed on both,
and the ratios (issue 14, the GPU path).

The CPU run goes first into ``WORK/run``; the CUDA run follows in the same folder (the CPU
run's records and quality read first), so the stages that do not depend on the device
(ingest, poses, flow) are shared and those that do
(depth, TTT, and everything after them) run again with the networks on the GPU
(``ttt.device=cuda``) and, where Open3D was built with CUDA, the voxel grid too
(``fusion.device=cuda``; otherwise it stays on the CPU and the table says so). Seconds are
the stage records' (``stages/*.json``). Both runs' quality figures are printed, as the GPU
rounds differently (and its TTT is not bit-reproducible: ``grid_sample``'s backward pass
accumulates atomically on CUDA).

Without a CUDA device (torch built for the CPU, or no GPU) it prints why and exits with
status 0 without running anything (``--require-cuda``: status 1). Run::

    .venv/bin/python benchmarks/bench_gpu_speed.py [--frames 20] [--epochs N] [--poses gt] [--set k=v ...]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_fuse_speed import KITTI, fuse_once  # noqa: E402


def cuda_status() -> tuple[bool, bool, str]:
    """(torch sees a CUDA device, Open3D sees one, a line describing them)."""
    import torch

    if not torch.cuda.is_available():
        built = torch.version.cuda or "no CUDA (a CPU build)"
        return False, False, f"torch {torch.__version__} ({built}) sees no CUDA device"
    name = torch.cuda.get_device_name(0)
    try:
        import open3d as o3d

        o3d_cuda = bool(o3d.core.cuda.is_available())
    except Exception:  # noqa: BLE001 - an Open3D without the cuda module counts as no CUDA
        o3d_cuda = False
    return True, o3d_cuda, f"{name}, torch {torch.__version__} CUDA {torch.version.cuda}, Open3D CUDA {o3d_cuda}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", type=Path, default=KITTI)
    ap.add_argument("--poses", choices=("orbslam3", "gt"), default="gt")
    ap.add_argument("--frames", type=int, default=20, help="first N frames (0 = all)")
    ap.add_argument("--epochs", type=int, default=0, help="ttt.epochs (0 = the default)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="override key=value of both runs")
    ap.add_argument("--require-cuda", action="store_true", help="exit 1 instead of 0 when CUDA is absent")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    has_cuda, o3d_cuda, line = cuda_status()
    if not has_cuda:
        print(f"bench_gpu_speed: skipped, {line}")
        sys.exit(1 if args.require_cuda else 0)
    if not args.source.is_dir():
        print(f"bench_gpu_speed: clip not found: {args.source}", file=sys.stderr)
        sys.exit(2)
    common = [f"poses.backend={args.poses}"] + ([f"ingest.end={args.frames}"] if args.frames else [])
    common += ([f"ttt.epochs={args.epochs}"] if args.epochs else []) + args.sets
    tmp = tempfile.TemporaryDirectory() if args.work is None else None
    work = Path(tmp.name) if tmp else args.work
    work.mkdir(parents=True, exist_ok=True)
    try:
        run = work / "run"
        shutil.rmtree(run, ignore_errors=True)
        cpu = fuse_once(args.source, run, common + ["ttt.device=cpu", "fusion.device=cpu"], device=None)
        grid = "cuda" if o3d_cuda else "cpu"
        # the same folder: ingest, poses and flow are reused (their keys do not hold the device)
        gpu = fuse_once(args.source, run, common + ["ttt.device=cuda", f"fusion.device={grid}"], device=None)
    finally:
        if tmp:
            tmp.cleanup()
    print(f"fuse on {args.source.name}, {cpu['frames']} frames, poses {args.poses}; {line}"
          + ("" if o3d_cuda else "; fusion stays on the CPU (this Open3D has no CUDA)"))
    print(f"  {'stage':14s} {'CPU s':>9s} {'CUDA s':>9s} {'CPU/CUDA':>9s}")
    for st in cpu["stages"]:
        a, b = cpu["stages"][st], gpu["stages"][st]
        shared = " (shared)" if b["status"] == "cached" else ""
        ratio = f"{a['seconds'] / b['seconds']:9.2f}x" if b["seconds"] > 0 and not shared else f"{'-':>9s} "
        print(f"  {st:14s} {a['seconds']:9.2f} {b['seconds']:9.2f} {ratio}{shared}")
    print(f"  {'whole fuse':14s} {cpu['seconds']:9.2f} {gpu['seconds']:9.2f} {cpu['seconds'] / gpu['seconds']:9.2f}x"
          f"   ({cpu['seconds_per_frame']:.3f} / {gpu['seconds_per_frame']:.3f} s per frame)")
    for name, r in (("CPU", cpu), ("CUDA", gpu)):
        q = r.get("quality")
        if q:
            print(f"  {name}: photometric L1 ratio {q['photometric_l1_ratio']:.3f}, temporal ratio {q['temporal_ratio']:.3f}")
    if args.json:
        args.json.write_text(json.dumps({"device": line, "cpu": cpu, "cuda": gpu}, indent=2, default=float))


if __name__ == "__main__":
    main()
