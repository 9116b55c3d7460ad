"""Trajectory evaluator: TUM/KITTI/EuRoC I/O, alignment, APE/RPE (evo) and KITTI errors.

Public API::

    from ecsv_recon.traj import Trajectory, read_trajectory, write_trajectory, evaluate
    report = evaluate(read_trajectory("est.tum"), read_trajectory("gt.txt", times="times.txt"))
    report.ape_trans_m.rmse, report.kitti_short.t_rel_pct, report.to_dict()
"""

from .evaluate import ALIGN_MODES, Stats, TrajectoryReport, evaluate
from .io import FORMATS, Trajectory, detect_format, format_trajectory, read_trajectory, write_trajectory
from .kitti import KittiErrors, kitti_relative_errors, short_segment_errors

__all__ = [
    "ALIGN_MODES",
    "FORMATS",
    "KittiErrors",
    "Stats",
    "Trajectory",
    "TrajectoryReport",
    "detect_format",
    "evaluate",
    "format_trajectory",
    "kitti_relative_errors",
    "read_trajectory",
    "short_segment_errors",
    "write_trajectory",
]
