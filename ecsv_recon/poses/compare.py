"""Run several pose backends on one sequence and tabulate time and accuracy.

Accuracy comes from :func:`ecsv_recon.traj.evaluate` against the sequence's GT poses
(associated by timestamp): ATE after SE3 and after Sim3 alignment, RPE over one frame,
and the KITTI relative errors (the devkit's 100-800 m segments, or the short-segment
variant on clips shorter than 100 m, labelled as such). A backend whose tracking split
into several maps is evaluated on its largest segment (said in the notes).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..io.atomic import atomic_write_text
from ..progress import NullProgress, Progress
from ..sequence import StereoSequence
from . import estimate_poses
from .result import PoseResult, write_pose_result


@dataclass
class BackendRow:
    """One line of the comparison table (None where not measurable)."""

    backend: str
    total_s: float
    frames: int
    posed: int
    segments: int
    ms_per_frame: float
    speed_ratio: float | None = None  # this backend's time / the reference backend's
    ate_se3_m: float | None = None
    ate_sim3_m: float | None = None
    sim3_scale: float | None = None
    rpe_trans_m: float | None = None
    rpe_rot_deg: float | None = None
    t_rel_pct: float | None = None
    r_rel_deg_per_100m: float | None = None
    kitti_label: str | None = None
    timings: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def evaluate_result(result: PoseResult, seq: StereoSequence) -> dict:
    """Accuracy of ``result`` against ``seq.gt_poses``: dict of the table's metric fields."""
    from ..traj import Trajectory, evaluate
    from ..traj.evaluate import DegenerateAlignmentError

    if seq.gt_poses is None:
        return {}
    res = result
    notes = []
    if len(result.segments) > 1:
        k = result.main_segment()
        res = result.only_segment(k)
        notes.append(f"evaluated on its largest segment {result.segments[k]} of {len(result.segments)}")
    if res.n_valid < 2:
        return {"notes": notes + [f"only {res.n_valid} frames posed: not evaluated"]}
    est = Trajectory(seq.timestamps, res.T_wc, True, result.backend)
    gt = Trajectory(seq.timestamps, seq.gt_poses, True, "GT")
    out: dict = {"notes": notes}
    try:
        se3 = evaluate(est, gt, align="se3")
        sim3 = evaluate(est, gt, align="sim3")
    except DegenerateAlignmentError as exc:  # a static camera, two frames: no fit, but RPE needs none
        try:
            origin = evaluate(est, gt, align="origin")
        except UserError as exc2:
            out["notes"].append(f"not evaluated: {exc2}")
            return out
        if result.backend == "colmap":  # scale-free: its translations are in no unit
            out["notes"].append(f"{exc.reason}: no ATE, scale or RPE translation, RPE rotation only")
            out.update(rpe_rot_deg=origin.rpe_rot_deg.rmse if origin.rpe_rot_deg else None)
            return out
        out["notes"].append(f"{exc.reason}: no ATE or scale, RPE only (it needs no alignment); ATE after "
                            f"aligning the first poses {origin.ape_trans_m.rmse:.4g} m")
        out.update(rpe_trans_m=origin.rpe_trans_m.rmse if origin.rpe_trans_m else None,
                   rpe_rot_deg=origin.rpe_rot_deg.rmse if origin.rpe_rot_deg else None)
        return out
    except UserError as exc:
        out["notes"].append(f"not evaluated: {exc}")
        return out
    # metric results: relative errors after SE3; scale-free mono: after Sim3
    rel = sim3 if result.backend == "colmap" else se3
    kitti = rel.kitti if rel.kitti.n_segments else rel.kitti_short
    out.update(
        ate_se3_m=se3.ape_trans_m.rmse,
        ate_sim3_m=sim3.ape_trans_m.rmse,
        sim3_scale=sim3.align_scale,
        rpe_trans_m=rel.rpe_trans_m.rmse if rel.rpe_trans_m else None,
        rpe_rot_deg=rel.rpe_rot_deg.rmse if rel.rpe_rot_deg else None,
        t_rel_pct=kitti.t_rel_pct,
        r_rel_deg_per_100m=kitti.r_rel_deg_per_100m,
        kitti_label=kitti.label,
    )
    return out


def compare_poses(
    seq: StereoSequence,
    run_dir: Path,
    backends: tuple[str, ...] = ("orbslam3", "colmap-rig"),
    *,
    vocab: Path | None = None,
    progress: Progress | None = None,
    keep_work: bool = False,
) -> list[BackendRow]:
    """Run ``backends`` on ``seq``, write their pose files and ``compare_poses.{md,json}``.

    The speed ratio is each backend's total wall time over the first backend's.
    ``keep_work``: keep each backend's scratch folder under ``RUN/work/<backend>``.
    """
    progress = progress or NullProgress()
    run_dir = Path(run_dir)
    rows: list[BackendRow] = []
    for b in backends:
        work = run_dir / "work" / b if keep_work else None
        res = estimate_poses(seq, b, vocab=vocab if b == "orbslam3" else None, progress=progress, work_dir=work)
        write_pose_result(res, run_dir, seq.timestamps)
        total = float(res.timings.get("total", math.nan))
        row = BackendRow(b, total, len(res), res.n_valid, len(res.segments),
                         1000.0 * total / max(len(res), 1), timings=dict(res.timings), notes=list(res.notes))
        ev = evaluate_result(res, seq)
        row.notes += ev.pop("notes", [])
        for k, v in ev.items():
            setattr(row, k, v)
        rows.append(row)
    base = rows[0].total_s if rows else math.nan
    for r in rows:
        r.speed_ratio = r.total_s / base if base and base > 0 else None
    write_comparison(rows, run_dir, seq)
    return rows


def _fmt(v, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def comparison_markdown(rows: list[BackendRow], seq: StereoSequence) -> str:
    """The comparison as a markdown table with a legend."""
    lines = [
        f"# Pose backends on `{seq.root}` ({len(seq)} frames, {seq.rig.width}x{seq.rig.height})",
        "",
        "| backend | time (s) | ms/frame | x time of " + (rows[0].backend if rows else "-")
        + " | frames posed | segments | ATE SE3 (m) | ATE Sim3 (m) | Sim3 scale | RPE (m/frame) "
        "| RPE (deg/frame) | t_rel (%) | r_rel (deg/100 m) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.backend} | {r.total_s:.2f} | {r.ms_per_frame:.1f} | {_fmt(r.speed_ratio, '.1f')} "
            f"| {r.posed}/{r.frames} | {r.segments} | {_fmt(r.ate_se3_m, '.4f')} | {_fmt(r.ate_sim3_m, '.4f')} "
            f"| {_fmt(r.sim3_scale, '.4f')} | {_fmt(r.rpe_trans_m, '.4f')} | {_fmt(r.rpe_rot_deg, '.4f')} "
            f"| {_fmt(r.t_rel_pct, '.2f')} | {_fmt(r.r_rel_deg_per_100m, '.2f')} |"
        )
    lines += ["", "Time: wall clock end to end (orbslam3: process start and vocabulary load included)."]
    labels = {r.kitti_label for r in rows if r.kitti_label}
    if labels:
        lines.append(f"t_rel / r_rel: {', '.join(sorted(labels))}.")
    if seq.gt_poses is None:
        lines.append("The sequence has no ground-truth poses: accuracy columns are n/a.")
    for r in rows:
        for note in r.notes:
            lines.append(f"- {r.backend}: {note}")
    return "\n".join(lines) + "\n"


def write_comparison(rows: list[BackendRow], run_dir: Path, seq: StereoSequence) -> dict[str, Path]:
    """Write ``RUN/compare_poses.md`` and ``RUN/compare_poses.json`` atomically."""
    run_dir = Path(run_dir)
    md, js = run_dir / "compare_poses.md", run_dir / "compare_poses.json"
    data = {
        "sequence": str(seq.root),
        "frames": len(seq),
        "image_size": [seq.rig.width, seq.rig.height],
        "gt": seq.gt_poses is not None,
        "rows": [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                  for k, v in r.__dict__.items()} for r in rows],
    }
    atomic_write_text(md, comparison_markdown(rows, seq))
    atomic_write_text(js, json.dumps(data, indent=2, default=_json_default) + "\n")
    return {"md": md, "json": js}


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))
