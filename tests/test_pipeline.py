"""The pipeline: a full run on a tiny synthetic scene, reuse of unchanged stages, --force,
config changes rerunning only what depends on them, run-dir version checks, the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ecsv_recon import RUN_FORMAT_VERSION
from ecsv_recon.config import load_config
from ecsv_recon.errors import InputError, OutputError
from ecsv_recon.pipeline import RunDir, run_pipeline
from ecsv_recon.pipeline.runner import downstream

FAST = ["poses.backend=gt", "ttt.enabled=false", "depth.backend=sgbm", "export.report=false"]


@pytest.fixture(scope="module")
def first_run(tiny_seq, tmp_path_factory):
    run = tmp_path_factory.mktemp("pipe") / "run"
    cfg = load_config(None, FAST)
    summary = run_pipeline(tiny_seq, run, cfg)
    return tiny_seq, run, cfg, summary


def _status(summary):
    return {s.name: s.status for s in summary.stages}


def test_first_run_produces_everything(first_run):
    seq, run, cfg, s = first_run
    assert _status(s) == {"ingest": "ran", "poses": "ran", "flow": "disabled", "depth": "ran", "ttt": "disabled",
                          "depth_export": "ran", "consistency": "ran", "fusion": "ran", "export": "ran"}
    assert s.frames == 4 and s.frames_posed == 4 and s.mesh_vertices > 100
    for rel in ("mesh.ply", "cloud.ply", "transforms.json", "config.yaml", "run.json",
                "export/poses_tum.txt", "export/poses_kitti.txt", "export/colmap/images.txt",
                "consistency/masks/000003.png", "depth/initial/000000.npy", "stages/fusion.json"):
        assert (run / rel).is_file(), rel
    rec = json.loads((run / "stages" / "fusion.json").read_text())
    assert rec["outputs"] and all(len(v) == 2 for v in rec["outputs"].values())
    meta = json.loads((run / "run.json").read_text())
    assert meta["format_version"] == RUN_FORMAT_VERSION
    # per-frame depth is on disk, in metres, at the processing size
    d = np.load(run / "depth" / "initial" / "000000.npy")
    assert d.shape == (120, 160) and d.dtype == np.float32 and 1.0 < np.median(d[d > 0]) < 60


def test_second_call_reuses_every_stage_and_rewrites_nothing(first_run):
    seq, run, cfg, _ = first_run
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file() and p.name not in ("config.yaml", ".lock")}
    s = run_pipeline(seq, run, cfg)
    assert all(v in ("cached", "disabled") for v in _status(s).values())
    after = {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file() and p.name not in ("config.yaml", ".lock")}
    assert after == before


def test_force_reruns_the_stage_and_downstream(first_run):
    seq, run, cfg, _ = first_run
    s = run_pipeline(seq, run, cfg, force=["consistency"])
    st = _status(s)
    assert st["ingest"] == st["poses"] == st["depth"] == "cached"
    assert st["consistency"] == st["fusion"] == st["export"] == "ran"


def test_a_call_that_stops_early_lists_only_its_own_outputs(first_run):
    """``--until depth`` on a finished run: the mesh and report of the earlier call are on disk
    but were not made by this call's settings, so they are not listed as its outputs."""
    seq, run, cfg, _ = first_run
    s = run_pipeline(seq, run, cfg, until="depth")
    assert "mesh" not in s.outputs and "report" not in s.outputs and "config" in s.outputs
    assert "mesh" in run_pipeline(seq, run, cfg).outputs


def test_a_rerun_stopped_before_the_export_leaves_no_report_of_the_earlier_run(tiny_seq, tmp_path):
    """Audit of session 19: a rerun with other settings, stopped (or Ctrl-C'd) before the
    export, left the earlier run's report in place, reading as this run's."""
    run = tmp_path / "run"
    with_report = [x for x in FAST if not x.startswith("export.report")]
    run_pipeline(tiny_seq, run, load_config(None, with_report))
    assert (run / "report.html").is_file() and (run / "report_assets").is_dir()
    s = run_pipeline(tiny_seq, run, load_config(None, with_report), until="depth")  # nothing reruns
    assert (run / "report.html").is_file() and _status(s)["depth"] == "cached"
    run_pipeline(tiny_seq, run, load_config(None, with_report + ["depth.block_size=7"]), until="depth")
    assert not any((run / n).exists() for n in ("report.html", "report.md", "report.json", "report_assets"))
    s = run_pipeline(tiny_seq, run, load_config(None, with_report + ["depth.block_size=7"]))
    assert _status(s)["export"] == "ran" and (run / "report.html").is_file() and (run / "report.json").is_file()


def test_changed_key_reruns_only_dependants(first_run):
    seq, run, _, _ = first_run
    cfg = load_config(None, FAST + ["fusion.voxel_size=0.08"])
    st = _status(run_pipeline(seq, run, cfg))
    assert st["consistency"] == st["depth"] == "cached" and st["fusion"] == st["export"] == "ran"
    cfg = load_config(None, FAST + ["fusion.voxel_size=0.08", "depth.block_size=7"])
    st = _status(run_pipeline(seq, run, cfg))
    assert st["poses"] == "cached" and st["depth"] == st["consistency"] == st["fusion"] == "ran"


@pytest.mark.parametrize("setting", ["export.stereo_guide=false", "export.min_confidence=0.5"])
def test_every_setting_the_depth_export_reads_reruns_it(first_run, setting):
    """export.stereo_guide and export.min_confidence were missing from the depth export's key:
    a run given another value reused the files written with the old one."""
    seq, run, _, _ = first_run
    run_pipeline(seq, run, load_config(None, FAST))
    st = _status(run_pipeline(seq, run, load_config(None, FAST + [setting])))
    assert st["depth"] == "cached" and st["depth_export"] == "ran"


def test_missing_output_or_record_reruns_that_stage(first_run):
    seq, run, cfg, _ = first_run
    run_pipeline(seq, run, cfg)
    (run / "mesh.ply").unlink()  # an output gone: fusion is redone
    st = _status(run_pipeline(seq, run, cfg))
    assert st["fusion"] == "ran" and st["consistency"] == "cached"
    (run / "stages" / "depth.json").unlink()  # as after a kill before the record was written
    st = _status(run_pipeline(seq, run, cfg))
    assert st["depth"] == "ran"
    assert st["consistency"] == "cached"  # same depth bytes -> same digest -> downstream reused


def test_downstream_of():
    cfg = load_config(None, ["ttt.enabled=false"])
    assert downstream(cfg, ["depth"]) == ["depth", "depth_export", "consistency", "fusion", "export"]
    assert downstream(cfg, ["poses"]) == ["poses", "depth_export", "consistency", "fusion", "export"]
    cfg = load_config(None, [])
    assert downstream(cfg, ["depth"]) == ["depth", "ttt", "depth_export", "consistency", "fusion", "export"]
    assert downstream(cfg, ["consistency"]) == ["consistency", "fusion", "export"]


def test_run_dir_checks(tmp_path):
    bad = tmp_path / "old"
    bad.mkdir()
    (bad / "run.json").write_text(json.dumps({"format": "ecsv-recon-run", "format_version": RUN_FORMAT_VERSION + 7}))
    with pytest.raises(OutputError, match="incompatible version"):
        RunDir(bad)
    other = tmp_path / "photos"
    other.mkdir()
    (other / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(OutputError, match="not an ecsv-recon run folder"):
        RunDir(other)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        RunDir(f)
    # what a new run writes before run.json: another process creating it now, or a first write
    # a kill cut short (audit of session 20: refused as "not an ecsv-recon run folder")
    started = tmp_path / "started"
    (started / "stages").mkdir(parents=True)
    (started / ".lock").write_text("")
    (started / ".run.k3j9x.tmp.json").write_text('{"format": "ecsv-r')
    RunDir(started, "/some/clip")
    assert json.loads((started / "run.json").read_text())["source"] == "/some/clip"


def test_run_folder_of_another_clip_is_refused(tiny_seq, tmp_path):
    run_pipeline(tiny_seq, tmp_path / "r", load_config(None, FAST), until="ingest")
    other = tmp_path / "other"
    shutil.copytree(tiny_seq, other)
    with pytest.raises(OutputError, match=r"holds a run of another clip \(.*tiny"):
        run_pipeline(other, tmp_path / "r", load_config(None, FAST), force=["all"])


def test_a_folder_whose_clip_was_refused_takes_another_clip(tiny_seq, tmp_path):
    """Swapped views are refused at ingest; the folder, where nothing was computed, then takes
    the right clip (it was refused as "a run of another clip")."""
    swapped = tmp_path / "swapped"
    shutil.copytree(tiny_seq, swapped)
    (swapped / "left").rename(swapped / "l")
    (swapped / "right").rename(swapped / "left")
    (swapped / "l").rename(swapped / "right")
    with pytest.raises(InputError, match="left and right views look swapped"):
        run_pipeline(swapped, tmp_path / "r", load_config(None, FAST), until="ingest")
    run_pipeline(tiny_seq, tmp_path / "r", load_config(None, FAST), until="ingest")
    assert json.loads((tmp_path / "r" / "run.json").read_text())["source"] == str(Path(tiny_seq).resolve())


def test_a_shorter_selection_removes_the_earlier_runs_extra_frames(tiny_seq, tmp_path):
    """Rerunning with fewer frames (or --force) leaves no frame of the earlier run behind."""
    run = tmp_path / "r"
    run_pipeline(tiny_seq, run, load_config(None, FAST), until="depth_export")
    assert (run / "export" / "depth" / "000003.exr").is_file()
    s = run_pipeline(tiny_seq, run, load_config(None, FAST + ["ingest.end=2"]), until="depth_export")
    assert s.frames == 2
    for folder in ("input/left", "input/right", "depth/initial"):
        assert sorted(p.name for p in (run / folder).iterdir()) == ["000000.png", "000001.png"] if "input" in folder \
            else ["000000.npy", "000001.npy"], folder
    assert sorted(p.stem for p in (run / "export" / "depth").glob("*.exr")) == ["000000", "000001"]
    assert not list((run / "stages").glob("*.previous"))
    s = run_pipeline(tiny_seq, run, load_config(None, FAST + ["ingest.end=2"]), force=["all"], until="depth")
    assert {st.name: st.status for st in s.stages}["ingest"] == "ran"
    assert (run / "input" / "left" / "000001.png").is_file() and not list((run / "stages").glob("*.previous"))


def test_unknown_force_stage_and_missing_gt_poses(tiny_seq, tmp_path):
    from ecsv_recon.errors import ConfigError, InputError

    with pytest.raises(ConfigError, match="unknown stage"):
        run_pipeline(tiny_seq, tmp_path / "r", load_config(None, FAST), force=["meshing"])
    seq = tmp_path / "nogt"
    shutil.copytree(tiny_seq, seq)
    (seq / "poses.txt").unlink()
    with pytest.raises(InputError, match="no ground-truth poses"):
        run_pipeline(seq, tmp_path / "r2", load_config(None, FAST))


def test_cli_fuse_end_to_end_and_errors(tiny_seq, tmp_path, capsys):
    from ecsv_recon_cli.main import main

    run = tmp_path / "cli_run"
    main(["fuse", str(tiny_seq), "-o", str(run), "--poses", "gt", "--no-ttt", "--set", "depth.backend=sgbm",
          "--set", "export.report=false"])
    out = capsys.readouterr().out
    assert "mesh" in out and (run / "mesh.ply").is_file() and not (run / "report.html").exists()
    for args, needle in ((["--set", "fusion.voxel=1"], "fusion.voxel"), (["--config", "nosuch"], "nosuch"),
                         (["--poses", "magic"], "magic"), (["--force", "x"], "unknown stage")):
        with pytest.raises(SystemExit) as exc:
            main(["fuse", str(tiny_seq), "-o", str(run), "--no-ttt", "--set", "depth.backend=sgbm"] + args)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err


@pytest.mark.slow
def test_kitti_clip_mesh_agrees_with_cloud_and_rerun_is_fast(kitti_clip, tmp_path):
    """The shared KITTI clip with ORB-SLAM3 poses and SGBM depth (about 2 minutes here)."""
    run = tmp_path / "kitti"
    cfg = load_config("kitti", ["poses.backend=orbslam3", "ttt.enabled=false", "depth.backend=sgbm"])
    s = run_pipeline(kitti_clip, run, cfg)
    assert s.frames == 51 and s.frames_posed >= 45
    fusion = json.loads((run / "fusion" / "summary.json").read_text())
    agree = fusion["mesh_vs_cloud"]
    assert agree["within_2_voxels"] > 0.9 and agree["median_m"] < fusion["params"]["voxel_size"]
    assert s.mesh_triangles > 10_000
    report = json.loads((run / "report.json").read_text())
    assert report["poses"]["ape_translation_m"]["rmse"] < 1.0
    s2 = run_pipeline(kitti_clip, run, cfg)
    assert all(v in ("cached", "disabled") for v in _status(s2).values())


@pytest.mark.slow
def test_ttt_stage_runs_resumes_and_reruns_when_forced(tiny_seq, tmp_path):
    """Compact backbone (shipped weights) + one TTT epoch on the 4-frame scene."""
    from ecsv_recon.depth import SHIPPED_COMPACT

    if not SHIPPED_COMPACT.is_file():
        pytest.skip("no shipped compact weights")
    run = tmp_path / "ttt"
    cfg = load_config(None, ["poses.backend=gt", "depth.backend=compact", "ttt.epochs=1", "export.depth_previews=2"])
    s = run_pipeline(tiny_seq, run, cfg)
    st = _status(s)
    assert st["flow"] == st["ttt"] == "ran"
    assert s.stage("ttt").summary["epochs"] == 1
    assert (run / "depth" / "ttt" / "000003.npy").is_file()
    assert json.loads((run / "stages" / "consistency.json").read_text())["summary"]["depth"] == "ttt"
    assert "after TTT" in (run / "report.html").read_text()
    st = _status(run_pipeline(tiny_seq, run, cfg))
    assert all(v == "cached" for v in st.values())
    st = _status(run_pipeline(tiny_seq, run, cfg, force=["ttt"]))
    assert st["flow"] == st["depth"] == "cached" and st["ttt"] == st["fusion"] == "ran"


def test_pipeline_with_gt_depth_and_poses_is_accurate(tiny_seq, tmp_path):
    """The whole path (ingest, consistency masks, fusion, report metrics) on exact input."""
    cfg = load_config(None, ["poses.backend=gt", "ttt.enabled=false", "depth.backend=gt", "export.depth_previews=1",
                             "export.colmap=false", "export.nerfstudio=false", "export.depth=false"])
    run_pipeline(tiny_seq, tmp_path / "gt", cfg)
    m = json.loads((tmp_path / "gt" / "report.json").read_text())
    assert m["consistency"]["kept_share"] > 0.7  # the rest: seen by fewer than 2 of the 3 others
    s1, s2 = m["mesh"]["tau_1_voxel"], m["mesh"]["tau_2_voxel"]
    assert s1["precision"] >= 0.95 and s2["precision"] >= 0.99
    # recall counts every GT pixel the cameras saw; the masks keep only multi-view-consistent ones
    assert s2["recall"] >= 0.9 * m["consistency"]["kept_share"]
    assert m["depth"]["initial"]["abs_rel"] < 1e-6
    # GT depth as the depth: every GT edge is found where it is
    assert m["depth"]["initial"]["boundary_completeness_px"] == 0.0
    assert m["depth"]["initial"]["boundary_accuracy_px"] == 0.0


def test_a_reused_stage_gives_its_warnings_again(tmp_path):
    """A rerun that reuses every stage still says what was wrong (batch.json listed none)."""
    from ecsv_recon.synth import get_preset, render_sequence

    clip = render_sequence(tmp_path / "clip", get_preset("room", frames=4, width=160, height=120, blackout=(1, 1)),
                           seed=0)
    cfg = load_config(None, FAST + ["export.report=false"])
    first = run_pipeline(clip, tmp_path / "run", cfg, until="depth_export")
    again = run_pipeline(clip, tmp_path / "run", cfg, until="depth_export")
    assert any("blank" in w for w in first.warnings)
    assert all(s.status in ("cached", "disabled") for s in again.stages)
    assert again.warnings == first.warnings


def test_pose_file_with_a_missing_row_keeps_the_frames_on_both_sides(tiny_seq, tmp_path):
    """A trajectory file is one world frame: a frame without a pose is left out alone, not
    taken for a new map that cuts off the frames before it (they were dropped from fusion
    and every export)."""
    from ecsv_recon.traj.io import read_trajectory

    gt = read_trajectory(tiny_seq / "poses.txt")
    rows = [" ".join(f"{v:.9g}" for v in T[:3].ravel()) for T in gt.T_wc]
    rows[1] = " ".join(["nan"] * 12)
    (tmp_path / "est.kitti").write_text("\n".join(rows) + "\n")
    run = tmp_path / "r"
    cfg = load_config(None, FAST + ["poses.backend=file", f"poses.file={tmp_path / 'est.kitti'}"])
    s = run_pipeline(tiny_seq, run, cfg, until="poses")
    assert s.frames_posed == 3
    poses = np.load(run / "poses" / "poses.npz")
    assert poses["use"].tolist() == [True, False, True, True]
    assert poses["segments"].tolist() == [[0, 3]]


def test_depth_without_ttt_needs_no_poses_but_fusion_does(tmp_path):
    """Audit of session 19: `depth --no-ttt` reads no pose, yet a pose backend refusing the clip
    (ORB-SLAM3 on 40-row frames, no GT) stopped it with exit 2; `fuse` must still refuse."""
    from ecsv_recon.progress import NullProgress
    from ecsv_recon.synth import get_preset, render_sequence

    clip = render_sequence(tmp_path / "thin", get_preset("street", frames=3, width=160, height=40), seed=3)
    (clip / "poses.txt").unlink()
    cfg = load_config(None, ["ttt.enabled=false"])

    class Warnings(NullProgress):
        def __init__(self):
            self.seen: list[str] = []

        def warn(self, message: str) -> None:
            self.seen.append(message)

    progress = Warnings()
    run_pipeline(clip, tmp_path / "run", cfg, progress, until="depth_export")
    assert len(list((tmp_path / "run" / "export" / "depth").glob("*.exr"))) == 3
    assert any("too small for ORB-SLAM3" in w and "does not need them" in w for w in progress.seen)
    with pytest.raises(InputError, match="too small for ORB-SLAM3"):
        run_pipeline(clip, tmp_path / "run", cfg)


def test_a_run_on_scale_free_mono_colmap_poses_warns(tiny_seq, tmp_path, monkeypatch):
    """Audit of session 20: ``fuse --poses colmap`` (monocular, arbitrary units) fused the metric
    stereo depth on its poses without a word on the terminal. COLMAP itself is stood in for by
    the clip's GT poses at half scale, as mono COLMAP might return them."""
    import ecsv_recon.poses as poses_pkg
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.poses.result import PoseResult

    T = np.asarray(open_sequence(tiny_seq).gt_poses).copy()
    T[:, :3, 3] *= 0.5
    n = len(T)
    monkeypatch.setattr(poses_pkg, "estimate_poses", lambda seq, backend, **kw: PoseResult(
        backend, T, np.ones(n, bool), ["OK"] * n, [(0, n - 1)], {"total": 0.0}, ["monocular COLMAP: scale-free"]))
    s = run_pipeline(tiny_seq, tmp_path / "run", load_config(None, FAST[1:] + ["poses.backend=colmap"]), until="poses")
    assert any("colmap is monocular" in w and "colmap-rig" in w for w in s.warnings)
    s = run_pipeline(tiny_seq, tmp_path / "gt", load_config(None, FAST), until="poses")
    assert not any("monocular" in w for w in s.warnings)
