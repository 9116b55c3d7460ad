"""``ecsv-recon depth``: the pipeline's stages up to the depth export, in the run folder that
``fuse`` continues; TTT settings in the stage key; eval-depth on the run; CLI errors."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
import yaml
from ecsv_recon_cli.main import app
from typer.testing import CliRunner

from ecsv_recon.config import TTTSection, load_config
from ecsv_recon.export.depth import read_depth_exr, read_pfm
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.pipeline import run_pipeline
from ecsv_recon.ttt.evaluate import evaluate_depth_run

SIZE = (104, 32)
# one epoch at a high rate without warm-up: TTT moves the depth visibly in a few steps
RUN_FLAGS = ["--poses", "gt", "--size", "104x32", "--epochs", "1", "--set", "ttt.lr=0.01", "--set", "ttt.lr_warmup=0"]
SAME_CONFIG = ["poses.backend=gt", "ingest.width=104", "ingest.height=32", "ttt.epochs=1", "ttt.lr=0.01",
               "ttt.lr_warmup=0"]


@pytest.fixture(scope="module")
def depth_run(short_street, tmp_path_factory):
    run = tmp_path_factory.mktemp("depth") / "run"
    r = CliRunner().invoke(app, ["depth", str(short_street), "-o", str(run), *RUN_FLAGS])
    assert r.exit_code == 0, r.output
    return short_street, run


def _status(summary) -> dict[str, str]:
    return {s.name: s.status for s in summary.stages}


def test_depth_writes_the_pipeline_layout(depth_run):
    seq_dir, run = depth_run
    rig = open_sequence(run / "input").rig
    assert (rig.width, rig.height) == SIZE
    src = open_sequence(seq_dir).rig  # 208x64: depth is exported on the plate's own grid
    cam = json.loads((run / "export" / "depth" / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (src.width, src.height)
    assert np.allclose(cam["K"], src.K_left) and cam["baseline_m"] == pytest.approx(src.baseline)
    for i in (0, 11):
        ch = read_depth_exr(run / "export" / "depth" / f"{i:06d}.exr")
        assert set(ch) == {"Z", "confidence"} and ch["Z"].shape == (src.height, src.width)
        assert ch["confidence"].min() >= 0 and ch["confidence"].max() <= 1
        gt = open_sequence(seq_dir).gt_depth(i)
        conf = ch["confidence"]
        assert (conf[gt > 0] > 0.5).mean() > 0.2  # many surface pixels agree with the left-right flow (1 epoch)
        assert conf[gt == 0].mean() < conf[gt > 0].mean()  # the sky: flow agrees, but nothing fixed its depth
        after = np.load(run / "depth" / "ttt" / f"{i:06d}.npy")
        assert (ch["Z"] > 0).all()  # dense: occlusions get a depth, with a low confidence
        assert np.median(ch["Z"]) == pytest.approx(np.median(after), rel=0.05)
        disp = read_pfm(run / "export" / "depth" / f"{i:06d}.pfm")
        assert np.allclose(ch["Z"], src.focal * src.baseline / disp, rtol=1e-4)
        assert (run / "export" / "depth" / f"{i:06d}.png").is_file()
    assert (run / "export" / "depth" / "preview.mp4").stat().st_size > 1000
    # D^0 is computed once, by the depth stage; TTT read it from there
    assert (run / "depth" / "initial" / "000011.npy").is_file() and not (run / "ttt" / "d0.npy").exists()
    # the TTT values used are in config.yaml, defaults included
    used = yaml.safe_load((run / "config.yaml").read_text())["ttt"]
    assert used["epochs"] == 1 and used["lr"] == 0.01 and used["w_a"] == TTTSection().w_a
    assert not (run / "mesh.ply").exists()


def test_fuse_continues_a_depth_run(depth_run):
    seq_dir, run = depth_run
    s = run_pipeline(seq_dir, run, load_config(None, SAME_CONFIG + ["export.report=false"]))
    st = _status(s)
    assert [st[k] for k in ("ingest", "poses", "flow", "depth", "ttt", "depth_export")] == ["cached"] * 6
    assert st["consistency"] == st["fusion"] == st["export"] == "ran"
    assert (run / "mesh.ply").stat().st_size > 0


def test_eval_depth_matches_an_independent_abs_rel(depth_run):
    _, run = depth_run
    m = evaluate_depth_run(run)
    assert m["ttt"] and set(m) >= {"before", "after", "ratio_after_before"}
    for part, kind in (("before", "initial"), ("after", "ttt")):
        assert np.isfinite(m[part]["photometric_l1"]) and np.isfinite(m[part]["temporal_inconsistency"])
        num = den = 0.0
        for i in range(12):
            d = np.load(run / "depth" / kind / f"{i:06d}.npy")
            g = np.load(run / "input" / "depth" / f"{i:06d}.npy")
            ok = np.isfinite(g) & (g > 0) & np.isfinite(d) & (d > 0)
            num += float((np.abs(d[ok] - g[ok]) / g[ok]).sum())
            den += ok.sum()
        assert m[part]["gt_abs_rel"] == pytest.approx(num / den, rel=1e-6)
    assert json.loads((run / "depth_metrics.json").read_text())["after"]["gt_abs_rel"] == m["after"]["gt_abs_rel"]


def test_a_changed_ttt_default_reruns_the_ttt_stage(tiny_seq, tmp_path, monkeypatch):
    """TTT defaults are part of the stage key: changing one (not an override) reruns TTT."""
    over = ["poses.backend=gt", "ttt.epochs=1", "ingest.width=80", "ingest.height=60", "export.report=false",
            "export.depth=false"]
    run = tmp_path / "run"
    assert _status(run_pipeline(tiny_seq, run, load_config(None, over)))["ttt"] == "ran"
    names = [f.name for f in dataclasses.fields(TTTSection)]
    defaults = list(TTTSection.__init__.__defaults__)
    defaults[names.index("w_c")] = 2.0 * TTTSection().w_c
    monkeypatch.setattr(TTTSection.__init__, "__defaults__", tuple(defaults))
    assert TTTSection().w_c == 2.0
    st = _status(run_pipeline(tiny_seq, run, load_config(None, over)))
    assert st["flow"] == st["depth"] == "cached" and st["ttt"] == "ran"


def test_cli_sgbm_no_ttt_and_eval(short_street, tmp_path):
    r = CliRunner().invoke(app, ["depth", str(short_street), "-o", str(tmp_path), "--no-ttt", "--backbone", "sgbm",
                                 "--size", "104x32", "--poses", "gt"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "export" / "depth" / "000000.exr").is_file() and not (tmp_path / "depth" / "ttt").exists()
    r = CliRunner().invoke(app, ["eval-depth", str(tmp_path), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output[r.output.index("{"):])
    assert "before" not in res and res["after"]["gt_abs_rel"] < 0.5
    r = CliRunner().invoke(app, ["eval-depth", str(tmp_path)])
    assert "photometric_l1" in r.output and "delta_exceed" in r.output
    row = next(line.split() for line in r.output.splitlines() if line.startswith("gt_abs_rel"))
    assert float(row[1]) == pytest.approx(res["after"]["gt_abs_rel"], abs=1e-5)  # the export on the plate's grid beside
    assert float(row[2]) == pytest.approx(res["export"]["gt_abs_rel"], abs=1e-5) and "exported = export/depth/" in r.output


def test_cli_errors(short_street, tmp_path, capsys):
    from ecsv_recon_cli.main import main

    cases = [
        (["depth", str(short_street), "-o", str(tmp_path / "a"), "--losses", "lr,zz"], "unknown loss"),
        (["eval-depth", str(tmp_path / "nothing")], "nothing"),
        (["depth", str(short_street), "-o", str(tmp_path / "b"), "--poses", str(tmp_path / "missing.kitti")],
         "missing.kitti"),
        (["depth", str(short_street), "-o", str(tmp_path / "c"), "--backbone", "sgbm"], "--no-ttt"),
    ]
    for argv, text in cases:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2, argv
        err = capsys.readouterr().err
        assert text in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


def test_export_at_the_processing_size_on_request(short_street, tmp_path):
    run = tmp_path / "run"
    cfg = load_config(None, SAME_CONFIG + ["ttt.enabled=false", "export.depth_resolution=processing"])
    run_pipeline(short_street, run, cfg, until="depth_export")
    z = read_depth_exr(run / "export" / "depth" / "000003.exr")["Z"]
    assert np.array_equal(z, np.load(run / "depth" / "initial" / "000003.npy"))
    cam = json.loads((run / "export" / "depth" / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == SIZE


@pytest.mark.parametrize("layout", ["kitti", "generic-4:3"])
def test_export_keeps_the_source_grid_and_aspect(layout, tmp_path):
    """Default processing size (aspect kept, at most 43008 pixels); export on the source grid."""
    from pathlib import Path

    from ecsv_recon.synth import get_preset, render_sequence

    if layout == "kitti":
        clip = Path(__file__).resolve().parents[1] / "examples" / "kitti06_f000-019"
    else:
        clip = render_sequence(tmp_path / "room", get_preset("room", frames=3, supersample=1), seed=1)
    run = tmp_path / "run"
    cfg = load_config(None, ["poses.backend=gt", "ttt.enabled=false", "ingest.end=3", "depth.backend=sgbm",
                             "ingest.no_ttt_size=max_pixels"])
    run_pipeline(clip, run, cfg, until="depth_export")
    src = open_sequence(clip).rig
    proc = open_sequence(run / "input").rig
    assert proc.width * proc.height <= 43008 < src.width * src.height
    assert abs(proc.width / proc.height - src.width / src.height) < 0.01 * src.width / src.height
    assert proc.K_left[0, 0] / proc.K_left[1, 1] == pytest.approx(src.K_left[0, 0] / src.K_left[1, 1], rel=0.01)
    cam = json.loads((run / "export" / "depth" / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (src.width, src.height) and np.allclose(cam["K"], src.K_left)
    names = sorted(p.name for p in (run / "export" / "depth").glob("*.exr"))
    assert names == ["000000.exr", "000001.exr", "000002.exr"]
    for n in names:
        assert read_depth_exr(run / "export" / "depth" / n)["Z"].shape == (src.height, src.width)


def test_eval_depth_scores_the_export_on_the_source_grid(depth_run):
    _, run = depth_run
    m = evaluate_depth_run(run)
    ex = m["export"]
    assert ex["size"] == [208, 64]
    assert 0 < ex["gt_abs_rel"] < 0.5
    for part in ("before", "after", "export"):
        e = m[part]
        assert 0 <= e["gt_boundary_completeness_px"] <= 10.0 and 0 <= e["gt_boundary_accuracy_px"] <= 10.0


def test_depth_on_a_clip_without_ground_truth_uses_slam(tmp_path):
    """No poses.txt, no GT depth: `depth` takes its poses from ORB-SLAM3 (the default)."""
    import shutil

    from ecsv_recon.synth import get_preset, render_sequence

    full = render_sequence(tmp_path / "full", get_preset("street", frames=8, supersample=1), seed=6)
    clip = tmp_path / "clip"
    clip.mkdir()
    for name in ("left", "right", "rig.yaml", "times.txt"):
        (shutil.copytree if (full / name).is_dir() else shutil.copy)(full / name, clip / name)
    assert open_sequence(clip).gt_poses is None
    r = CliRunner().invoke(app, ["depth", str(clip), "-o", str(tmp_path / "run"), "--no-ttt"])
    assert r.exit_code == 0, r.output
    poses = np.load(tmp_path / "run" / "poses" / "poses.npz")
    assert poses["valid"].sum() >= 6 and json.loads((tmp_path / "run" / "poses" / "poses.json").read_text())["backend"] == "orbslam3"
    assert len(list((tmp_path / "run" / "export" / "depth").glob("*.exr"))) == 8


def test_a_single_stereo_pair_without_ground_truth_is_fused(short_street, tmp_path):
    """One frame, no poses.txt: its camera is the world frame (no SLAM needed), TTT trains on its
    left-right pair, and the depth and mesh are written."""
    import shutil

    clip = tmp_path / "pair"
    for side in ("left", "right"):
        (clip / side).mkdir(parents=True)
        shutil.copy(sorted((short_street / side).iterdir())[0], clip / side)
    shutil.copy(short_street / "rig.yaml", clip / "rig.yaml")
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["fuse", str(clip), "-o", str(run), "--set", "ingest.width=104", "--set", "ingest.height=32",
                                 "--set", "ttt.epochs=1"])
    assert r.exit_code == 0, r.output
    poses = np.load(run / "poses" / "poses.npz")
    assert poses["valid"].tolist() == [True] and np.array_equal(poses["T_wc"][0], np.eye(4))
    assert read_depth_exr(run / "export" / "depth" / "000000.exr")["Z"].shape == (64, 208)
    assert (run / "mesh.ply").stat().st_size > 1000


def test_a_copied_run_folder_keeps_its_flow_cache(depth_run, tmp_path):
    """The flow cache's source tag is the input's path inside the run folder, not an absolute one."""
    import shutil

    from ecsv_recon.pipeline.artifacts import load_input
    from ecsv_recon.pipeline.rundir import RunDir
    from ecsv_recon.ttt.plan import ttt_flow_cache

    _, run = depth_run
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    cfg = load_config(None, SAME_CONFIG)
    cache = ttt_flow_cache(copy, load_input(RunDir(copy)), cfg.ttt.trainer_config())
    assert cache.load(cache.key_lr(0)) is not None and cache.load(cache.key_t(0, 1)) is not None


def test_no_ttt_uses_the_sgbm_refined_backbone_by_default(short_street, tmp_path):
    """Without TTT the default backbone is compact-sgbm (the better zero-shot depth): the
    depth stage and the saved config name it."""
    r = CliRunner().invoke(app, ["depth", str(short_street), "-o", str(tmp_path), "--no-ttt", "--size", "104x32",
                                 "--poses", "gt"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "stages" / "depth.json").read_text())["summary"]["backend"] == "compact-sgbm"
    assert yaml.safe_load((tmp_path / "config.yaml").read_text())["depth"]["backend"] == "compact-sgbm"


def test_blank_frames_are_exported_without_depth(tmp_path):
    """Black frames (a lens cap, a dropped signal) have nothing to match: their exported depth
    is 0 with confidence 0 and the summary names them, instead of a made-up 20 m wall."""
    from ecsv_recon.synth import get_preset, render_sequence

    clip = render_sequence(tmp_path / "clip", get_preset("room", frames=5, width=160, height=120, blackout=(2, 3)),
                           seed=0)
    s = run_pipeline(clip, tmp_path / "run", load_config(None, ["poses.backend=gt", "ttt.enabled=false"]),
                     until="depth_export")
    ex = next(st for st in s.stages if st.name == "depth_export").summary
    assert ex["blank_frames"] == [2, 3] and "source frames 2-3" in ex["notes"][-1]
    for i in range(5):
        d = read_depth_exr(tmp_path / "run" / "export" / "depth" / f"{i:06d}.exr")
        assert (d["Z"].max() == 0 and d["confidence"].max() == 0) == (i in (2, 3)), i


def test_eval_depth_gt_folder_is_matched_by_source_frame(tmp_path):
    """With ingest.start / stride the run's frame i is source frame start + i * stride: a GT
    folder (named by source frame, as export/depth/) gives the numbers of the clip's own GT,
    for the processing grid and for the export."""
    from ecsv_recon.synth import get_preset, render_sequence

    clip = render_sequence(tmp_path / "clip", get_preset("street", frames=6, width=208, height=64), seed=3)
    run = tmp_path / "run"
    run_pipeline(clip, run, load_config(None, ["poses.backend=gt", "ttt.enabled=false", "ingest.start=1",
                                               "ingest.stride=2"]), until="depth_export")
    own = evaluate_depth_run(run)
    given = evaluate_depth_run(run, gt=clip / "depth")
    assert own["frames"] == 3
    assert given["after"]["gt_abs_rel"] == pytest.approx(own["after"]["gt_abs_rel"], rel=1e-9)
    assert given["export"]["gt_abs_rel"] == pytest.approx(own["export"]["gt_abs_rel"], rel=1e-9)


def test_eval_depth_bad_inputs_and_a_read_only_run(tiny_seq, tmp_path, monkeypatch):
    """A depth map of another size and GT of another aspect are errors naming the file; a depth
    range with no GT pixel gives null metrics (valid JSON, not NaN); a read-only run is scored
    without writing depth_metrics.json; a missing exported frame is counted."""
    from ecsv_recon.errors import ConfigError, InputError

    run = tmp_path / "run"
    run_pipeline(tiny_seq, run, load_config(None, ["poses.backend=gt", "ttt.enabled=false"]), until="depth_export")
    with pytest.raises(ConfigError, match="positive"):
        evaluate_depth_run(run, max_depth=-5)
    none_in_range = evaluate_depth_run(run, max_depth=0.01)
    assert none_in_range["after"]["gt_abs_rel"] is None and none_in_range["gt_depth_frames"] == 4
    json.loads((run / "depth_metrics.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    (run / "export" / "depth" / "000003.exr").unlink()
    m = evaluate_depth_run(run)
    assert m["export"]["frames_scored"] == 3 and m["export"]["frames_missing"] == [3]
    gt = tmp_path / "gt"
    gt.mkdir()
    np.save(gt / "000001.npy", np.full((100, 100), 5.0, np.float32))
    with pytest.raises(InputError, match=r"000001.npy: GT depth: 100x100 has another aspect"):
        evaluate_depth_run(run, gt=gt)
    good = np.load(run / "depth" / "initial" / "000002.npy")
    np.save(run / "depth" / "initial" / "000002.npy", good[::2, ::2])
    with pytest.raises(InputError, match=r"000002.npy: depth: 80x60, expected 160x120"):
        evaluate_depth_run(run)
    np.save(run / "depth" / "initial" / "000002.npy", good)
    (run / "depth_metrics.json").unlink()
    for f in (run / "flow").rglob("t_*.npz"):  # flows the temporal metric must compute again
        f.unlink()
    before = sorted((str(p), p.stat().st_mtime_ns) for p in run.rglob("*"))
    monkeypatch.setattr(os, "access", lambda path, mode: mode != os.W_OK)  # a read-only folder (root ignores chmod)
    m = evaluate_depth_run(run)
    assert m["metrics_file"] is None and m["after"]["gt_abs_rel"] > 0 and m["after"]["temporal_inconsistency"] > 0
    assert sorted((str(p), p.stat().st_mtime_ns) for p in run.rglob("*")) == before  # nothing written in the run
    monkeypatch.undo()
    gt_src = tmp_path / "gt_src"  # GT at the source size of a run processed at another aspect is the same view
    gt_src.mkdir()
    for i in range(4):
        np.save(gt_src / f"{i:06d}.npy", np.load(tiny_seq / "depth" / f"{i:06d}.npy"))
    stretched = tmp_path / "stretched"
    run_pipeline(tiny_seq, stretched, load_config(None, ["poses.backend=gt", "ttt.enabled=false", "ingest.width=160",
                                                         "ingest.height=112"]), until="depth_export")
    assert evaluate_depth_run(stretched, gt=gt_src)["gt_depth_frames"] == 4


def test_a_few_epochs_of_ttt_without_warm_up_are_warned_about(tiny_seq, tmp_path):
    s = run_pipeline(tiny_seq, tmp_path / "run", load_config(None, ["poses.backend=gt", "ttt.epochs=1",
                                                                     "ttt.lr_warmup=0"]), until="ttt")
    assert any("TTT with 1 epoch(s) and no warm-up" in w and "--no-ttt" in w for w in s.warnings)
    s = run_pipeline(tiny_seq, tmp_path / "warm", load_config(None, ["poses.backend=gt", "ttt.epochs=1"]), until="ttt")
    assert not any("epoch(s)" in w for w in s.warnings)  # the default warm-up: 1 epoch no longer degrades


def test_min_confidence_writes_holes_in_every_depth_file(short_street, tmp_path):
    """``export.min_confidence``: pixels below it are 0 in the EXR, PNG and PFM alike; the
    default keeps the depth dense."""
    from ecsv_recon.export.depth import read_depth_png

    dense, holes = tmp_path / "dense", tmp_path / "holes"
    for run, extra in ((dense, []), (holes, ["export.min_confidence=0.5"])):
        run_pipeline(short_street, run, load_config(None, SAME_CONFIG + ["ttt.enabled=false"] + extra),
                     until="depth_export")
    d = read_depth_exr(dense / "export" / "depth" / "000003.exr")
    h = read_depth_exr(holes / "export" / "depth" / "000003.exr")
    low = d["confidence"] < 0.5
    assert (d["Z"] > 0).all() and 0.02 < low.mean() < 0.98
    assert np.array_equal(h["Z"] == 0, low) and np.array_equal(h["Z"][~low], d["Z"][~low])
    assert np.array_equal(read_depth_png(holes / "export" / "depth" / "000003.png") == 0, low)
    assert np.array_equal(read_pfm(holes / "export" / "depth" / "000003.pfm") == 0, low)


def test_processing_sizes_that_stretch_or_upsample_are_named():
    from ecsv_recon.pipeline.stages import size_notes

    assert size_notes((640, 480), (320, 240)) == []
    up, = size_notes((640, 480), (1280, 960))
    assert "larger than the source's 640x480" in up
    stretch, = size_notes((640, 480), (640, 240))
    assert "changes the source's aspect" in stretch


def test_the_report_repeats_the_warnings_of_the_run(short_street, tmp_path):
    cfg = load_config(None, SAME_CONFIG + ["ttt.enabled=false", "ingest.height=40"])  # 104x40: stretched
    run_pipeline(short_street, tmp_path / "run", cfg)
    for name in ("report.md", "report.html"):
        text = (tmp_path / "run" / name).read_text()
        assert "warning (ingest): processing size 104x40 changes the source&#x27;s aspect".replace(
            "&#x27;", "'" if name == "report.md" else "&#x27;") in text, name


def test_eval_depth_with_a_gt_folder_of_a_raw_rig_reads_it_as_the_raw_cameras(raw_clip, tmp_path):
    """--gt CLIP/depth on a rig rectified on the fly: the files are the raw camera's (as the
    export), so the processing-grid metrics must rectify them first; scored as they are they
    gave AbsRel 0.054 for 0.020. With or without --gt, the same numbers, and still so once the
    clip is gone (the run keeps its rectification in input/rectification.json)."""
    import shutil

    clip = tmp_path / "clip"
    shutil.copytree(raw_clip, clip)
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["depth", str(clip), "-o", str(run), "--no-ttt", "--poses", "gt"])
    assert r.exit_code == 0, r.output
    own = evaluate_depth_run(run)
    given = evaluate_depth_run(run, gt=clip / "depth")
    assert given["after"]["gt_abs_rel"] == pytest.approx(own["after"]["gt_abs_rel"], rel=0.03)
    assert given["export"]["gt_abs_rel"] == pytest.approx(own["export"]["gt_abs_rel"], rel=1e-6)
    clip.rename(tmp_path / "moved")
    gone = evaluate_depth_run(run, gt=tmp_path / "moved" / "depth")
    assert gone["after"]["gt_abs_rel"] == pytest.approx(given["after"]["gt_abs_rel"], rel=1e-6)


def test_eval_depth_says_why_the_export_is_not_scored_when_the_clip_is_gone(tiny_seq, tmp_path):
    import shutil

    clip = tmp_path / "clip"
    shutil.copytree(tiny_seq, clip)
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["depth", str(clip), "-o", str(run), "--no-ttt", "--poses", "gt", "--size", "80x60"])
    assert r.exit_code == 0, r.output
    assert "export" in evaluate_depth_run(run)
    clip.rename(tmp_path / "moved")
    res = evaluate_depth_run(run)
    assert "export" not in res and any("export/depth not scored" in n and "is gone" in n for n in res["notes"])
