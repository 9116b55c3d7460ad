"""Degenerate footage: tracking loss mid-clip, a static camera, pure rotation."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from ecsv_recon.config import load_config
from ecsv_recon.geometry import make_pose
from ecsv_recon.pipeline import RunDir, run_pipeline
from ecsv_recon.pipeline.artifacts import load_poses, lost_ranges
from ecsv_recon.pipeline.stages import motion_warning
from ecsv_recon.synth import get_preset, render_sequence


def _yaw(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_motion_warning_static_rotation_and_driving():
    static = np.tile(np.eye(4), (10, 1, 1))
    assert "hardly moves" in motion_warning(static, baseline=0.5)
    rotating = np.stack([make_pose(_yaw(3.0 * i), [0.001 * i, 0, 0]) for i in range(10)])
    assert "rotates in place (27 deg" in motion_warning(rotating, baseline=0.5)
    driving = np.stack([make_pose(np.eye(3), [0, 0, 0.8 * i]) for i in range(10)])
    assert motion_warning(driving, baseline=0.5) is None
    assert motion_warning(static[:1], baseline=0.5) is None


def test_lost_ranges():
    valid = np.array([1, 0, 0, 1, 1, 0, 1, 0], bool)
    assert lost_ranges(valid) == [[1, 2], [5, 5], [7, 7]]
    assert lost_ranges(np.ones(4, bool)) == []


def test_tracking_gap_is_flagged_segmented_and_reported(tmp_path):
    """Black frames 10-13 in a 26-frame drive: ORB-SLAM3 loses track and starts a new map.

    The lost frames get no pose (never filled in), only the largest tracked segment is
    fused, and the report lists the lost range.
    """
    preset = get_preset("street", frames=26, width=416, height=128, supersample=1, blackout=(10, 13))
    seq = render_sequence(tmp_path / "seq", preset, seed=4)
    cfg = load_config(None, ["poses.backend=orbslam3", "ttt.enabled=false", "depth.backend=sgbm",
                             "ingest.width=416", "ingest.height=128"])
    summary = run_pipeline(seq, tmp_path / "run", cfg)
    poses = load_poses(RunDir(tmp_path / "run"))
    assert not poses.valid[10:14].any()
    assert np.isnan(poses.T_wc[10:14]).all()
    assert poses.valid[:10].sum() >= 8 and poses.valid[14:].sum() >= 9
    assert len(poses.segments) >= 2
    a, b = max(poses.segments, key=lambda s: poses.valid[s[0]:s[1] + 1].sum())
    used = np.nonzero(poses.use)[0]
    assert used.min() >= a and used.max() <= b  # only the largest segment is fused
    assert used.max() < 10 or used.min() > 13  # never across the gap
    kitti = np.loadtxt(tmp_path / "run" / "export" / "poses_kitti.txt")  # the exports: the fused segment only
    assert np.array_equal(np.isfinite(kitti).all(1), poses.use)
    states = json.loads((tmp_path / "run" / "poses" / "orbslam3.frames.json").read_text())
    rows = states["frames"] if isinstance(states, dict) else states
    assert all(not r["valid"] for r in rows[10:14])
    report = (tmp_path / "run" / "report.md").read_text()
    lost = re.search(r"tracking lost \(no pose, not fused\) for frames ([0-9, -]+):", report)
    assert lost, report
    spans = [tuple(map(int, s.split("-"))) if "-" in s else (int(s), int(s)) for s in lost.group(1).split(", ")]
    assert any(a <= 10 and 13 <= b for a, b in spans), spans  # the black frames 10-13 are in a lost range
    assert summary.mesh_vertices > 0


def test_slam_that_poses_nothing_names_the_cause_and_the_flag(tmp_path, capsys):
    """A 96x72 clip is too small for ORB-SLAM3 to start: the poses stage warns, and fuse stops
    with one line that names --poses gt (the clip has GT poses), not only "no valid pose"."""
    from ecsv_recon_cli.main import main

    clip = render_sequence(tmp_path / "tiny", get_preset("room", frames=4, width=96, height=72), seed=0)
    with pytest.raises(SystemExit) as exc:
        main(["fuse", str(clip), "-o", str(tmp_path / "run"), "--no-ttt"])
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert "orbslam3 posed 0 of 4 frames" in err and "rerun with --poses gt" in err
    assert "ecsv-recon: error:" in err.splitlines()[-1] and "nothing to fuse" in err.splitlines()[-1]


def test_a_slam_crash_is_one_line_naming_another_pose_source(tmp_path, monkeypatch):
    """ORB-SLAM3 can die on a clip's frames (a 100x1000 portrait: signal 11); that ended in a
    traceback and exit 1. It is an input problem with a way out."""
    import ecsv_recon.poses as poses_pkg
    from ecsv_recon.errors import InputError
    from ecsv_recon.poses.orbslam3 import OrbSlam3Crash

    def crash(*args, **kwargs):
        raise OrbSlam3Crash("ORB-SLAM3 process ended while tracking (signal 11); last lines of its log x:\n...",
                            "tracking")

    monkeypatch.setattr(poses_pkg, "estimate_poses", crash)
    clip = render_sequence(tmp_path / "clip", get_preset("room", frames=3, width=96, height=72), seed=0)
    with pytest.raises(InputError, match=r"signal 11.*another pose source: --poses gt") as exc:
        run_pipeline(clip, tmp_path / "run", load_config(None, ["poses.backend=orbslam3", "ttt.enabled=false"]))
    assert "\n" not in str(exc.value)
