"""Windowed TTT against one TTT run over the whole clip, on the same clip in the same process.

Runs the pipeline up to the depth export (``ecsv-recon depth``) once with ``ttt.window=0``
and, in a copy of that run folder (ingest, poses, flow and D^0 reused), once per
``--window``; prints for each the TTT seconds, the photometric L1 and temporal
inconsistency after/before TTT, AbsRel after/before where the clip has GT depth, and the
temporal inconsistency at the window borders against inside the windows (for the whole-clip
run: at the same frame pairs, the clip's own border/inside ratio).

Clips: ``--clip kitti`` (the shared KITTI 06 clip, 51 frames, GT poses) or ``--clip
synthetic`` (a rendered street or room with exact GT depth, ``--preset``, ``--frames``).

Usage::

    nice -n 10 .venv/bin/python benchmarks/bench_ttt_windows.py --clip synthetic --preset room \\
        --frames 48 --window 16 --overlap 4 [--epochs 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti_odom_06_f000-050"


def _clip(args, work: Path) -> Path:
    if args.clip == "kitti":
        return KITTI
    from ecsv_recon.synth import get_preset, render_sequence

    seq = work / f"{args.preset}_{args.frames}"
    if not (seq / "rig.yaml").exists():
        w, h = (512, 384) if args.preset == "room" else (768, 224)
        render_sequence(seq, get_preset(args.preset, frames=args.frames, width=w, height=h), seed=args.seed)
    return seq


def _run(seq: Path, run: Path, overrides: list[str]) -> tuple[dict, float]:
    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline
    from ecsv_recon.ttt.evaluate import evaluate_depth_run

    t0 = time.perf_counter()
    summary = run_pipeline(seq, run, load_config(None, overrides), until="depth_export")
    secs = time.perf_counter() - t0
    return {"metrics": evaluate_depth_run(run), "ttt": summary.stage("ttt").summary,
            "ttt_s": summary.stage("ttt").seconds}, secs


def _ratios(res: dict) -> dict:
    r = res["metrics"].get("ratio_after_before", {})
    return {k: r.get(k) for k in ("photometric_l1", "temporal_inconsistency", "gt_abs_rel") if r.get(k) is not None}


def _whole_borders(run: Path, windows: list[list[int]]) -> dict:
    """Border/inside figures of the whole-clip run's depth at the windowed run's frame pairs."""
    from ecsv_recon.pipeline.artifacts import load_depth, load_input, load_poses
    from ecsv_recon.pipeline.rundir import RunDir
    from ecsv_recon.ttt.data import MapSequence
    from ecsv_recon.ttt.windows import border_consistency

    rd = RunDir(run)
    seq, poses = load_input(rd), load_poses(rd)
    T = np.where(poses.use[:, None, None], poses.T_wc, np.nan)
    wins = [tuple(w) for w in windows]
    return {k: border_consistency(MapSequence(len(seq), lambda i, k=k: load_depth(rd, k, i)), T, seq.rig.K_left, wins)
            for k in ("initial", "ttt")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", choices=["kitti", "synthetic"], default="synthetic")
    ap.add_argument("--preset", choices=["street", "room"], default="room")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", type=int, nargs="+", default=[16])
    ap.add_argument("--overlap", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--set", dest="set_", action="append", default=[], help="extra config override")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_ttt_windows_"))
    seq = _clip(args, work)
    base = ["poses.backend=gt", f"ttt.epochs={args.epochs}", "export.depth_resolution=processing", *args.set_]
    whole_run = work / "run_whole"
    whole, secs = _run(seq, whole_run, base + ["ttt.window=0"])
    rows = {"whole": {"ratios": _ratios(whole), "ttt_s": whole["ttt_s"], "total_s": secs}}
    print(f"clip {seq}: {whole['metrics']['frames']} frames, {args.epochs} epochs", flush=True)
    print(f"whole clip: TTT {whole['ttt_s']:.0f} s, after/before {rows['whole']['ratios']}", flush=True)
    for w in args.window:
        run = work / f"run_w{w}"
        if not run.exists():
            shutil.copytree(whole_run, run, ignore=shutil.ignore_patterns("ttt", "export"))
            shutil.rmtree(run / "depth" / "ttt", ignore_errors=True)
        res, secs = _run(seq, run, base + [f"ttt.window={w}", f"ttt.window_overlap={args.overlap}"])
        windows = res["ttt"].get("windows") or [[0, res["metrics"]["frames"]]]
        row = {"windows": windows, "ratios": _ratios(res), "ttt_s": res["ttt_s"],
               "borders": res["ttt"].get("border_consistency"), "whole_borders": _whole_borders(whole_run, windows)}
        rows[f"window {w}"] = row
        b, wb = row["borders"] or {}, row["whole_borders"]
        print(f"window {w} (overlap {args.overlap}, {len(windows)} windows): TTT {res['ttt_s']:.0f} s "
              f"({res['ttt_s'] / max(whole['ttt_s'], 1e-9):.2f}x whole), after/before {row['ratios']}", flush=True)
        if b:
            print(f"  temporal inconsistency border/inside: windowed {b['ttt']['border']:.4f}/{b['ttt']['inside']:.4f}"
                  f" = {b['ttt']['ratio']:.3f}; whole clip at the same pairs {wb['ttt']['ratio']:.3f}; "
                  f"D^0 {wb['initial']['ratio']:.3f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    sys.exit(main())
