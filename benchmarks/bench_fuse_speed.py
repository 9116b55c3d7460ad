"""End-to-end speed of ``ecsv-recon fuse`` on the shared KITTI clip, per stage, against
today's configuration in the same run (issue 14), with TTT's quality figures.

Two pipeline runs on ``../shared/data/kitti_odom_06_f000-050`` (51 frames, 1226x370 ->
384x112) with ``--config kitti``:

- **baseline**: the configuration before issue 14 (:data:`TODAY`: whole network adapted,
  float32, 20 epochs x all pairs), whatever the defaults are now;
- **candidate**: the current defaults plus ``--set`` overrides.

The candidate then runs in the baseline's run folder (the baseline's records and quality
read first), so the stages both configurations share (ingest, poses, flow, D^0: their keys
do not read the settings that differ) are reused, not rerun; their seconds are the
baseline's, from its ``stages/*.json`` records, and are marked ``*`` (shared) in the table. Both runs see the same
poses (ORB-SLAM3 is not deterministic) and the same flow. ``--no-share`` runs the candidate
from scratch instead. Seconds per frame are the sum of the stage records' seconds over the
frames; quality: :func:`ecsv_recon.ttt.evaluate.evaluate_depth_run` of each run
(photometric L1 and temporal inconsistency after / before TTT; the temporal one with the
run's own poses). Targets (issue 14): <= 2 s per frame end to end, L1 ratio <= 0.8,
temporal ratio <= 0.6.

Run (the full clip takes ~10 min for the baseline on 2 cores)::

    .venv/bin/python benchmarks/bench_fuse_speed.py [--poses orbslam3|gt] [--frames N] [--epochs N]
        [--set ttt.freeze=none ...] [--baseline-set ...] [--skip-baseline] [--json out.json] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti_odom_06_f000-050"

TODAY = ["ttt.freeze=none", "ttt.autocast=none", "ttt.step_budget=0", "ttt.epochs=20", "ttt.lr=1.28e-3",
         "ttt.lr_schedule=constant", "ttt.channels_last=false", "ttt.parallel_halves=false", "ttt.row_crop=1",
         "ttt.edge_source=d0", "ttt.memory_cache_mb=0"]
"""The TTT settings before issue 14 (the slow configuration), as overrides."""


def _cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (ORB-SLAM3 runs in one)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def fuse_once(source: Path, run_dir: Path, overrides: list[str], device: str | None = None) -> dict:
    """One ``fuse`` (``--config kitti`` + ``overrides``) into ``run_dir``: the stages' seconds
    and status, the frames, and the depth metrics before / after TTT. ``device``: as
    ``fuse --device`` (None: ``ttt.device`` for the networks, ``fusion.device`` for the grid)."""
    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline
    from ecsv_recon.ttt.evaluate import evaluate_depth_run

    cfg = load_config("kitti", overrides)
    t0, c0 = time.perf_counter(), _cpu_seconds()
    summary = run_pipeline(source, run_dir, cfg, device=device)
    wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    stages = {}
    for s in summary.stages:
        rec_path = run_dir / "stages" / f"{s.name}.json"
        rec = json.loads(rec_path.read_text()) if rec_path.is_file() else {}
        stages[s.name] = {"status": s.status, "seconds": float(rec.get("seconds", 0.0)), "summary": rec.get("summary", {})}
    out = {"overrides": overrides, "frames": summary.frames, "wall_s": wall, "cpu_s": cpu, "stages": stages,
           "seconds": sum(v["seconds"] for v in stages.values())}
    out["seconds_per_frame"] = out["seconds"] / max(summary.frames, 1)
    if cfg.ttt.enabled:
        m = evaluate_depth_run(run_dir)
        r = m.get("ratio_after_before", {})
        out["quality"] = {"photometric_l1_before": m["before"]["photometric_l1"],
                          "photometric_l1_after": m["after"]["photometric_l1"],
                          "photometric_l1_ratio": r.get("photometric_l1"),
                          "temporal_before": m["before"].get("temporal_inconsistency"),
                          "temporal_after": m["after"].get("temporal_inconsistency"),
                          "temporal_ratio": r.get("temporal_inconsistency")}
        ttt_rec = json.loads((run_dir / "stages" / "ttt.json").read_text())
        out["ttt_seconds"] = ttt_rec.get("summary", {}).get("seconds", {})
        out["ttt_epochs"] = ttt_rec.get("summary", {}).get("epochs")
    return out


def _print_table(runs: dict[str, dict]) -> None:
    """Seconds per frame of every stage of each run, and the candidate / baseline ratio."""
    names = list(runs)
    stage_names = list(next(iter(runs.values()))["stages"])
    print(f"  {'s per frame':14s}" + "".join(f"{n:>20s}" for n in names) + ("     ratio" if len(names) == 2 else ""))
    shared = False
    for st in stage_names:
        row, vals = f"  {st:14s}", []
        for n in names:
            s = runs[n]["stages"].get(st, {"seconds": 0.0, "status": "disabled"})
            mark = {"cached": "*", "disabled": "-"}.get(s["status"], " ")
            shared |= mark == "*"
            row += f"{s['seconds'] / max(runs[n]['frames'], 1):19.3f}{mark}"
            vals.append(s["seconds"])
        if len(vals) == 2 and vals[0] > 0:
            row += f"   {vals[1] / vals[0]:7.3f}x"
        print(row)
    row = f"  {'end to end':14s}" + "".join(f"{runs[n]['seconds_per_frame']:19.3f} " for n in names)
    if len(names) == 2:
        row += f"   {runs[names[1]]['seconds'] / runs[names[0]]['seconds']:7.3f}x"
    print(row + "   (target <= 2 s per frame)")
    print(f"  {'CPU s (call)':14s}" + "".join(f"{runs[n]['cpu_s']:19.1f} " for n in names)
          + "   (this call's CPU seconds, children included: on a loaded machine steadier than wall time;"
          + " shared stages cost the candidate none)")
    if shared:
        print("  * shared: the baseline's stage reused (same key), its recorded seconds counted; - disabled")
    for n in names:
        q = runs[n].get("quality")
        if q:
            print(f"  {n}: photometric L1 {q['photometric_l1_before']:.4f} -> {q['photometric_l1_after']:.4f} "
                  f"(ratio {q['photometric_l1_ratio']:.3f}, target <= 0.8); temporal inconsistency "
                  f"{q['temporal_before']:.4f} -> {q['temporal_after']:.4f} (ratio {q['temporal_ratio']:.3f}, "
                  f"target <= 0.6); TTT {runs[n]['ttt_epochs']} epochs, train {runs[n]['ttt_seconds'].get('train_s', 0):.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", type=Path, default=KITTI, help="the clip (default: the shared KITTI 06 clip)")
    ap.add_argument("--poses", choices=("orbslam3", "gt"), default="orbslam3")
    ap.add_argument("--frames", type=int, default=0, help="only the first N frames (ingest.end; 0 = all)")
    ap.add_argument("--epochs", type=int, default=0, help="ttt.epochs of both runs (0 = each run's own)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="candidate override key=value")
    ap.add_argument("--baseline-set", action="append", default=[], help="baseline override on top of TODAY")
    ap.add_argument("--skip-baseline", action="store_true", help="only the candidate")
    ap.add_argument("--no-share", action="store_true", help="candidate from scratch (no stages reused)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--work", type=Path, default=None, help="keep the run folders here (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if not args.source.is_dir():
        print(f"clip not found: {args.source}", file=sys.stderr)
        sys.exit(2)
    common = [f"poses.backend={args.poses}"] + ([f"ingest.end={args.frames}"] if args.frames else [])
    epochs = [f"ttt.epochs={args.epochs}"] if args.epochs else []
    tmp = tempfile.TemporaryDirectory() if args.work is None else None
    work = Path(tmp.name) if tmp else args.work
    work.mkdir(parents=True, exist_ok=True)
    runs: dict[str, dict] = {}
    try:
        if not args.skip_baseline:
            base_dir = work / "baseline"
            runs["baseline (today)"] = fuse_once(args.source, base_dir, common + TODAY + epochs + args.baseline_set,
                                                 args.device)
        # sharing: the candidate runs in the baseline's folder (after the baseline's records and
        # quality were read), so the shared stages are reused there and TTT reads the same flow
        # cache (its key holds the input folder's path: a copied folder would recompute it)
        cand_dir = work / "baseline" if runs and not args.no_share else work / "candidate"
        if cand_dir.name == "candidate":
            shutil.rmtree(cand_dir, ignore_errors=True)
        runs["candidate"] = fuse_once(args.source, cand_dir, common + epochs + args.sets, args.device)
    finally:
        if tmp:
            tmp.cleanup()
    print(f"fuse on {args.source.name}, --config kitti, poses {args.poses}, {runs['candidate']['frames']} frames, "
          f"device {args.device}, load average {os.getloadavg()[0]:.1f} (2-core machine: see docs/depth_ttt.md, Speed)")
    print(f"  candidate overrides: {' '.join(args.sets) or '(current defaults)'}")
    _print_table(runs)
    if args.json:
        args.json.write_text(json.dumps(runs, indent=2, default=float))


if __name__ == "__main__":
    main()
