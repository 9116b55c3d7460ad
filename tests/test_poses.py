"""Pose backends: ORB-SLAM3 against synthetic GT, degenerate input, crashes, files, vocabulary."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from ecsv_recon.errors import ConfigError, InputError
from ecsv_recon.geometry import invert_pose, make_pose
from ecsv_recon.io.generic import write_generic_sequence
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.poses import PoseResult, estimate_poses, load_pose_result, write_pose_result
from ecsv_recon.poses.result import rebase_segments, segments_from_runs
from ecsv_recon.poses.vocab import SHIPPED_VOCAB, build_vocabulary, read_vocab_header, resolve_vocabulary


@pytest.fixture(scope="module")
def street30(tmp_path_factory) -> Path:
    """Synthetic street drive, 30 frames at 416x128 (0.6 m/frame, 17.4 m): enough ORB
    features for ORB-SLAM3's stereo initialisation (> 500), unlike the 208x64 fixture."""
    from ecsv_recon.synth import get_preset, render_sequence

    preset = get_preset("street", frames=30, supersample=1)
    return render_sequence(tmp_path_factory.mktemp("street30") / "seq", preset, seed=3)


@pytest.fixture(scope="module")
def orb_result(street30):
    seq = open_sequence(street30)
    return seq, estimate_poses(seq, "orbslam3")


def _umeyama(est: np.ndarray, gt: np.ndarray, scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """``gt ~ s R est + t`` for ``(N, 3)`` point sets."""
    me, mg = est.mean(0), gt.mean(0)
    H = (est - me).T @ (gt - mg) / len(est)
    U, S, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    s = float(np.trace(np.diag(S) @ D) / ((est - me) ** 2).sum(1).mean()) if scale else 1.0
    return R, mg - s * R @ me, s


# ----------------------------------------------------------------------------- orbslam3


def test_orbslam3_poses_match_gt_metric(orb_result):
    seq, res = orb_result
    assert res.backend == "orbslam3"
    assert res.n_valid == len(seq) == 30, "".join(s[0] for s in res.states)
    assert res.states == ["OK"] * 30
    assert res.segments == [(0, 29)]
    gt = invert_pose(seq.gt_poses[0]) @ seq.gt_poses  # GT relative to its first frame
    est = res.T_wc
    # first tracked frame is the origin
    np.testing.assert_allclose(est[0], np.eye(4), atol=1e-9)
    # SE3-aligned ATE (no scale correction): metric. ORB-SLAM3's mapping threads make runs
    # differ (8 runs: ATE 0.04-0.10 m, scale 0.997-1.014), so the bound is 0.2 m, 1.1 % of
    # the 17.4 m path; a wrong scale or direction is off by metres
    R, t, _ = _umeyama(est[:, :3, 3], gt[:, :3, 3], scale=False)
    ate = np.sqrt(np.mean(np.sum((est[:, :3, 3] @ R.T + t - gt[:, :3, 3]) ** 2, axis=1)))
    assert ate < 0.2, ate
    # scale: Sim3 scale within 3 % of 1, path length within 3 % (scale-free or mis-scaled
    # poses are off by far more)
    _, _, s = _umeyama(est[:, :3, 3], gt[:, :3, 3], scale=True)
    assert abs(s - 1) < 0.03, s
    length = lambda P: np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum()  # noqa: E731
    assert abs(length(est) / length(gt) - 1) < 0.03


def test_orbslam3_direction_is_camera_to_world(orb_result):
    """T_wc (not T_cw): camera centres move forward (+z of the first camera) like the GT,
    and relative rotations agree with the GT's."""
    seq, res = orb_result
    gt = invert_pose(seq.gt_poses[0]) @ seq.gt_poses
    # unaligned: camera centre of the last frame is ~17.4 m ahead, as in the GT. Unaligned, a
    # small heading error at the start moves the end sideways (CI once saw 0.56 m of lateral
    # drift from ORB-SLAM3's thread timing), so the bound is 1 m; T_cw is off by > 10 m (below)
    assert res.T_wc[-1, 2, 3] == pytest.approx(gt[-1, 2, 3], abs=0.4)
    assert np.linalg.norm(res.T_wc[-1, :3, 3] - gt[-1, :3, 3]) < 1.0
    # T_cw would put the centre at -R^T t: check that interpretation is far off
    wrong = invert_pose(res.T_wc[-1])[:3, 3]
    assert np.linalg.norm(wrong - gt[-1, :3, 3]) > 10
    # relative rotations over 10 frames (6 m) agree within 1.5 degrees
    for i in range(0, 20, 5):
        d_est = invert_pose(res.T_wc[i]) @ res.T_wc[i + 10]
        d_gt = invert_pose(gt[i]) @ gt[i + 10]
        cos = (np.trace(d_est[:3, :3].T @ d_gt[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1.5


def test_orbslam3_timings(orb_result):
    _, res = orb_result
    for key in ("start", "vocab_load", "track", "shutdown", "total"):
        assert res.timings[key] >= 0
    assert res.timings["total"] >= res.timings["start"] + res.timings["track"] - 1e-6


def _write_seq(path: Path, rig, frames, n: int | None = None) -> Path:
    frames = list(frames)
    return write_generic_sequence(path, rig, frames, np.arange(len(frames)) / 10.0)


def test_single_frame_is_a_clear_error(street30, tmp_path):
    seq = open_sequence(street30)
    f = seq.frame(0)
    one = open_sequence(_write_seq(tmp_path / "one", seq.rig, [(f.left, f.right)]))
    for backend in ("orbslam3", "colmap"):
        with pytest.raises(InputError, match="at least 2 frames"):
            estimate_poses(one, backend)


def test_vocab_for_colmap_is_a_config_error(street30, tmp_path, capsys):
    """The library names its option; the CLI names its flag (both before any backend runs)."""
    from ecsv_recon.errors import ConfigError
    from ecsv_recon_cli.main import main

    seq = open_sequence(street30)
    with pytest.raises(ConfigError) as info:
        estimate_poses(seq, "colmap", vocab=tmp_path / "voc.txt")
    assert str(info.value) == "the vocab option applies to the orbslam3 backend only, not colmap"
    with pytest.raises(SystemExit) as exit_info:
        main(["poses", str(street30), "-o", str(tmp_path / "run"), "--backend", "colmap-rig",
              "--vocab", str(tmp_path / "voc.txt")])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip() == ("ecsv-recon: error: --vocab: applies to --backend orbslam3, "
                                               "not colmap-rig")


def test_two_identical_frames_give_zero_motion(street30, tmp_path):
    seq = open_sequence(street30)
    f = seq.frame(0)
    res = estimate_poses(open_sequence(_write_seq(tmp_path / "same", seq.rig, [(f.left, f.right)] * 2)))
    # either both tracked at the same place (the true answer), or nothing: never a made-up motion
    if res.n_valid == 2:
        np.testing.assert_allclose(res.T_wc[1], np.eye(4), atol=1e-4)
    else:
        assert res.n_valid == 0


@pytest.mark.parametrize("w, h, needle", [(40, 32, "too small"), (300, 640, "too narrow.*another pose source")])
def test_frames_orbslam3_cannot_take_are_rejected(tmp_path, w, h, needle):
    from ecsv_recon.rig import StereoRig

    rig = StereoRig.rectified_pair(w, w, (w - 1) / 2, (h - 1) / 2, 0.2, w, h)
    img = np.full((h, w), 128, np.uint8)
    seq = open_sequence(_write_seq(tmp_path / "clip", rig, [(img, img)] * 3))
    with pytest.raises(InputError, match=needle):
        estimate_poses(seq)


def test_portrait_clip_is_tracked(tmp_path):
    """9:16 portrait frames: ORB-SLAM3 crashed on them with the default 8 pyramid levels."""
    from ecsv_recon.synth import get_preset, render_sequence

    preset = get_preset("room", frames=6, width=360, height=640, supersample=1)
    seq = open_sequence(render_sequence(tmp_path / "portrait", preset, seed=1))
    res = estimate_poses(seq, "orbslam3")
    assert res.n_valid == 6, "".join(s[0] for s in res.states)
    step = np.linalg.norm(np.diff(res.T_wc[:, :3, 3], axis=0), axis=1)
    gt_step = np.linalg.norm(np.diff(seq.gt_poses[:, :3, 3], axis=0), axis=1)
    assert np.allclose(step, gt_step, atol=0.01)  # metric, as the GT


def test_crash_while_starting_is_a_clean_error(monkeypatch, street30):
    """A settings file missing a key makes ORB-SLAM3 abort: we get a RuntimeError with its log."""
    import ecsv_recon.poses.orbslam3 as orb

    good = orb.settings_yaml
    monkeypatch.setattr(orb, "settings_yaml", lambda *a, **k: "\n".join(
        ln for ln in good(*a, **k).splitlines() if not ln.startswith("Camera.bf")) + "\n")
    with pytest.raises(orb.OrbSlam3Crash) as info:
        estimate_poses(open_sequence(street30))
    assert info.value.phase == "start"
    assert "ORB-SLAM3 process ended while loading" in str(info.value)
    # the log went with the temporary folder: the library names its parameter, not a CLI flag
    assert "its log (removed with the temporary work folder; pass work_dir to keep it)" in str(info.value)
    assert "--keep-work" not in str(info.value)
    assert "config file" in str(info.value)  # ORB-SLAM3's own message, from the log tail


def test_crash_while_tracking_is_retried_then_reported(monkeypatch, short_street):
    """An 8-level ORB pyramid on 208x64 images aborts ORB-SLAM3 (std::length_error) on the
    first frame; it is retried once and then reported with the log tail."""
    import ecsv_recon.poses.orbslam3 as orb

    monkeypatch.setattr(orb, "pyramid_levels", lambda *a, **k: 8)
    with pytest.raises(orb.OrbSlam3Crash) as info:
        estimate_poses(open_sequence(short_street))
    assert info.value.phase == "tracking"
    # the abort's own line; when two of its threads abort at once the log ends in
    # "terminate called recursively" instead (seen once in CI)
    assert "length_error" in str(info.value) or "terminate called" in str(info.value)
    assert "signal 6" in str(info.value)


def test_relative_work_folder_keeps_the_log(monkeypatch, short_street, tmp_path):
    """A relative ``work_dir`` (``poses -o run --keep-work``) or vocabulary failed while loading
    the settings: the child runs in another folder."""
    import ecsv_recon.poses.orbslam3 as orb

    from ecsv_recon.poses.vocab import resolve_vocabulary

    seq = open_sequence(short_street)
    (tmp_path / "v").mkdir()
    (tmp_path / "v" / "voc.txt").symlink_to(resolve_vocabulary())
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(orb, "pyramid_levels", lambda *a, **k: 8)  # a crash while tracking, as above
    with pytest.raises(orb.OrbSlam3Crash) as info:  # a relative vocabulary too
        estimate_poses(seq, work_dir=Path("rel") / "work", vocab=Path("v") / "voc.txt")
    assert info.value.phase == "tracking"
    assert (tmp_path / "rel" / "work" / "orbslam3.log").stat().st_size > 0


def test_pipeline_crash_message_names_the_kept_log(monkeypatch, short_street, tmp_path):
    import ecsv_recon.poses.orbslam3 as orb
    from ecsv_recon.config import load_config
    from ecsv_recon.pipeline import run_pipeline

    monkeypatch.setattr(orb, "pyramid_levels", lambda *a, **k: 8)
    with pytest.raises(InputError, match="another pose source") as info:
        run_pipeline(short_street, tmp_path / "run", load_config(None, ["ttt.enabled=false"]))
    log = tmp_path / "run" / "poses" / "orbslam3" / "orbslam3.log"
    assert str(log) in str(info.value) and "work_dir" not in str(info.value)
    assert log.stat().st_size > 0


def test_pyramid_levels_follow_image_size():
    from ecsv_recon.poses.orbslam3 import pyramid_levels, settings_yaml
    from ecsv_recon.rig import StereoRig

    assert pyramid_levels(1226, 370) == 8
    assert pyramid_levels(208, 64) == 2
    assert pyramid_levels(40, 40) == 0
    # portrait frames: ORB-SLAM3 crashed (signal 11) on 360x640 with 7 or 8 levels, ran with 6;
    # 380x640 ran with 8; 300x640 crashed with any number; 324x592 crashed with 4 (level 3 is
    # 187 px wide in ORB-SLAM3's float32, 188 in float64), ran with 3; 332x632 ran with 1 (an
    # area ratio of exactly 0.5 at level 0), crashed with 2
    assert pyramid_levels(360, 640) == 6
    assert pyramid_levels(380, 640) == 8
    assert pyramid_levels(300, 640) == 0
    assert pyramid_levels(324, 592) == 3
    assert pyramid_levels(332, 632) == 1
    rig = StereoRig.rectified_pair(700, 700, 600, 180, 0.54, 1226, 370)
    text = settings_yaml(rig, 10.0)
    assert "Camera.bf: 378.000000000" in text
    assert "ORBextractor.nLevels: 8" in text


def test_unknown_backend_and_option():
    with pytest.raises(ConfigError, match="unknown pose backend"):
        estimate_poses(None, "vins")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- result files


def _toy_result() -> tuple[PoseResult, np.ndarray]:
    n = 6
    T = np.stack([make_pose(np.eye(3), [0.1 * i, 0, 1.0 * i]) for i in range(n)])
    valid = np.array([True, True, False, True, True, True])
    T[~valid] = np.nan
    states = ["OK", "OK", "RECENTLY_LOST", "OK", "OK", "OK"]
    res = PoseResult("orbslam3", T, valid, states, [(0, 1), (3, 5)], {"track": 0.5, "total": 1.25},
                     ["two maps"])
    return res, np.arange(n) * 0.1 + 100.0


def test_write_and_load_round_trip(tmp_path):
    res, ts = _toy_result()
    paths = write_pose_result(res, tmp_path, ts)
    back = load_pose_result(tmp_path, "orbslam3")
    assert back.states == res.states and back.segments == res.segments and back.notes == res.notes
    np.testing.assert_array_equal(back.valid, res.valid)
    np.testing.assert_allclose(back.T_wc[res.valid], res.T_wc[res.valid], atol=1e-8)
    assert np.isnan(back.T_wc[2]).all()
    assert back.timings == res.timings
    # TUM: only valid frames, readable by the trajectory evaluator
    from ecsv_recon.traj import read_trajectory

    tum = read_trajectory(paths["tum"])
    assert len(tum) == 5
    np.testing.assert_allclose(tum.timestamps, ts[res.valid])
    np.testing.assert_allclose(tum.T_wc, res.T_wc[res.valid], atol=1e-8)
    # KITTI: one row per frame, NaN for the invalid one
    rows = paths["kitti"].read_text().splitlines()
    assert len(rows) == 6 and rows[2].split() == ["nan"] * 12
    kit = read_trajectory(paths["kitti"])
    assert len(kit) == 6 and list(kit.valid) == list(res.valid)
    frames = json.loads(paths["frames"].read_text())
    assert [f["segment"] for f in frames["frames"]] == [0, 0, -1, 1, 1, 1]
    assert frames["frames"][2] == {"index": 2, "timestamp": pytest.approx(100.2), "state": "RECENTLY_LOST",
                                   "valid": False, "segment": -1}
    assert json.loads(paths["timing"].read_text())["seconds"]["total"] == 1.25


def test_load_detects_tampering(tmp_path):
    res, ts = _toy_result()
    paths = write_pose_result(res, tmp_path, ts)
    rows = paths["kitti"].read_text().splitlines()
    paths["kitti"].write_text("\n".join(rows[:-1]) + "\n")
    with pytest.raises(InputError, match="rows"):
        load_pose_result(tmp_path, "orbslam3")
    with pytest.raises(InputError, match="not found"):
        load_pose_result(tmp_path, "colmap")


def test_segments_and_rebase():
    valid = np.array([False, True, True, False, True, True, False])
    breaks = np.array([False, True, False, False, True, False, False])
    segs = segments_from_runs(valid, breaks)
    assert segs == [(1, 2), (4, 5)]
    assert segments_from_runs(valid, np.zeros(7, bool)) == [(1, 5)]
    T = np.stack([make_pose(np.eye(3), [0, 0, i]) for i in range(7)])
    out = rebase_segments(T, valid, segs)
    np.testing.assert_allclose(out[1], np.eye(4))
    np.testing.assert_allclose(out[4], np.eye(4))
    assert out[5, 2, 3] == pytest.approx(1.0)
    assert np.isnan(out[0]).all() and np.isnan(out[3]).all()
    res = PoseResult("x", out, valid, ["OK"] * 7, segs)
    assert res.main_segment() == 0
    only = res.only_segment(1)
    assert list(only.valid) == [False, False, False, False, True, True, False]


# ----------------------------------------------------------------------------- vocabulary


def test_vocabulary_format_and_determinism():
    rng = np.random.default_rng(0)
    centres = rng.integers(0, 256, (6, 32), dtype=np.uint8)
    descs = []
    for _ in range(8):  # 8 "images", descriptors near 6 centres with a few flipped bits
        d = centres[rng.integers(0, 6, 200)].copy()
        flips = rng.integers(0, 256, (200, 3))
        bits = np.unpackbits(d, axis=1)
        for r in range(200):
            bits[r, flips[r]] ^= 1
        descs.append(np.packbits(bits, axis=1))
    a = build_vocabulary(descs, k=3, L=3, seed=1)
    b = build_vocabulary(descs, k=3, L=3, seed=1)
    ta = a.to_text()
    assert ta == b.to_text()
    lines = ta.split("\n")
    assert lines[0] == "3 3 0 0" and not ta.endswith("\n")
    assert len(lines) - 1 == len(a.parents)
    for node, line in enumerate(lines[1:], start=1):
        vals = line.split()
        assert len(vals) == 35
        parent, leaf = int(vals[0]), int(vals[1])
        assert parent < node  # parents come first
        assert all(0 <= int(v) <= 255 for v in vals[2:34])
        if leaf:
            assert float(vals[34]) > 0
    assert a.n_words >= 6


def test_shipped_vocabulary_is_small_and_valid(tmp_path, monkeypatch):
    assert SHIPPED_VOCAB.stat().st_size < 4e6
    assert read_vocab_header(SHIPPED_VOCAB)[:2] == (10, 4)
    monkeypatch.setenv("ECSV_RECON_CACHE", str(tmp_path))
    path = resolve_vocabulary()
    assert path.parent == tmp_path and path.suffix == ".txt"
    assert path.read_bytes() == gzip.decompress(SHIPPED_VOCAB.read_bytes())
    assert resolve_vocabulary() == path  # cached
    with pytest.raises(InputError, match="not found"):
        resolve_vocabulary(tmp_path / "nope.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("hello world\n")
    with pytest.raises(InputError, match="DBoW2"):
        resolve_vocabulary(bad)


# ----------------------------------------------------------------------------- CLI


def test_cli_poses_writes_files(street30, tmp_path, capsys):
    from ecsv_recon_cli.main import main

    main(["poses", str(street30), "-o", str(tmp_path / "run")])
    out = capsys.readouterr().out
    assert "orbslam3: posed 30/30 frames" in out
    res = load_pose_result(tmp_path / "run", "orbslam3")
    assert res.n_valid == 30


def test_cli_black_frames_exit_2(street30, tmp_path, capsys):
    from ecsv_recon_cli.main import main

    seq = open_sequence(street30)
    black = np.zeros((seq.rig.height, seq.rig.width), np.uint8)
    path = _write_seq(tmp_path / "black", seq.rig, [(black, black)] * 3)
    with pytest.raises(SystemExit) as info:
        main(["poses", str(path), "-o", str(tmp_path / "run")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "posed no frame of 3 (states: NOT_INITIALIZED x3)" in err and "500" in err
    # the files still say what happened: 0 frames posed, no made-up trajectory
    res = load_pose_result(tmp_path / "run", "orbslam3")
    assert res.n_valid == 0 and not res.valid.any() and np.isnan(res.T_wc).all()
    assert res.segments == [] and set(res.states) == {"NOT_INITIALIZED"}
    assert any("0 frames posed" in n for n in res.notes)
    assert (tmp_path / "run" / "poses" / "orbslam3.tum").read_text().count("\n") == 1  # header only


# ----------------------------------------------------------------------------- colmap (slow)


@pytest.mark.slow
def test_colmap_rig_is_metric_and_mono_is_scale_free(street30, tmp_path):
    """~1-2 min: COLMAP with the stereo rig recovers the metric GT; mono only up to scale."""
    seq = open_sequence(street30)
    gt = invert_pose(seq.gt_poses[0]) @ seq.gt_poses
    rig = estimate_poses(seq, "colmap-rig", work_dir=tmp_path / "rig")
    assert rig.n_valid == 30 and rig.states == ["OK"] * 30
    np.testing.assert_allclose(rig.T_wc[0], np.eye(4), atol=1e-9)
    assert rig.T_wc[-1, 2, 3] == pytest.approx(gt[-1, 2, 3], abs=0.2)  # camera-to-world, metric
    R, t, _ = _umeyama(rig.T_wc[:, :3, 3], gt[:, :3, 3], scale=False)
    ate = np.sqrt(np.mean(np.sum((rig.T_wc[:, :3, 3] @ R.T + t - gt[:, :3, 3]) ** 2, axis=1)))
    assert ate < 0.05, ate
    for key in ("export", "extract", "match", "map", "total", "cpu"):
        assert rig.timings[key] >= 0

    mono = estimate_poses(seq, "colmap")
    assert mono.n_valid >= 28
    assert any("scale-free" in n for n in mono.notes)
    v = mono.valid
    R, t, s = _umeyama(mono.T_wc[v, :3, 3], gt[v, :3, 3], scale=True)
    ate = np.sqrt(np.mean(np.sum((s * mono.T_wc[v, :3, 3] @ R.T + t - gt[v, :3, 3]) ** 2, axis=1)))
    assert ate < 0.10, ate


@pytest.mark.slow
def test_compare_poses_table(street30, tmp_path):
    """~1-2 min: compare-poses writes one table with both backends evaluated against GT."""
    from ecsv_recon.poses.compare import compare_poses

    seq = open_sequence(street30)
    rows = compare_poses(seq, tmp_path, ("orbslam3", "colmap-rig"))
    data = json.loads((tmp_path / "compare_poses.json").read_text())
    assert [r["backend"] for r in data["rows"]] == ["orbslam3", "colmap-rig"]
    assert rows[0].speed_ratio == 1.0 and rows[1].speed_ratio > 1.0
    for r in rows:  # ORB-SLAM3's runs differ: ATE 0.04-0.10 m (test_orbslam3_poses_match_gt_metric)
        assert r.posed == 30 and r.ate_se3_m < 0.2 and abs(r.sim3_scale - 1) < 0.02
    md = (tmp_path / "compare_poses.md").read_text()
    assert "| orbslam3 |" in md and "| colmap-rig |" in md
    assert (tmp_path / "poses" / "colmap-rig.kitti").is_file()


@pytest.mark.slow
def test_orbslam3_on_kitti_clip(kitti_clip):
    """The issue's target on the shared KITTI 06 clip: all 51 frames, ATE (SE3) <= 0.10 m."""
    seq = open_sequence(kitti_clip)
    res = estimate_poses(seq)
    from ecsv_recon.poses.compare import evaluate_result

    ev = evaluate_result(res, seq)
    assert res.n_valid == 51
    assert ev["ate_se3_m"] <= 0.10
    assert abs(ev["sim3_scale"] - 1) < 0.02


def test_unreadable_frame_mid_sequence_names_the_file(street30, tmp_path):
    """A frame that cannot be read while streaming stops the child and raises the reader's
    InputError (naming the file), not a crash report."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(street30, bad)
    (bad / "right" / "000005.png").write_bytes(b"garbage")
    with pytest.raises(InputError, match="000005.png"):
        estimate_poses(open_sequence(bad))


def test_cli_shows_a_crash_as_a_message(monkeypatch, street30, tmp_path, capsys):
    import ecsv_recon.poses.orbslam3 as orb
    from ecsv_recon_cli.main import main

    good = orb.settings_yaml
    monkeypatch.setattr(orb, "settings_yaml", lambda *a, **k: "\n".join(
        ln for ln in good(*a, **k).splitlines() if not ln.startswith("ThDepth")) + "\n")
    with pytest.raises(SystemExit) as info:
        main(["poses", str(street30), "-o", str(tmp_path / "run")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "ORB-SLAM3 process ended while loading" in err
    assert "its log (removed with the temporary work folder; rerun with --keep-work to keep it)" in err


def test_compare_of_a_static_camera_keeps_the_rpe(tiny_seq):
    """A camera that does not move gives no SE3 / Sim3 fit, but the RPE needs none: it was
    dropped with the ATE, every column n/a."""
    from ecsv_recon.poses.compare import evaluate_result
    from ecsv_recon.poses.result import PoseResult

    seq = open_sequence(tiny_seq)
    n = len(seq)
    seq.gt_poses = np.tile(np.eye(4), (n, 1, 1))
    est = seq.gt_poses.copy()
    est[:, 0, 3] = 0.01 * np.arange(n)  # drifts 1 cm per frame
    res = PoseResult("orbslam3", est, np.ones(n, bool), ["OK"] * n, [(0, n - 1)], {"total": 0.0}, [])
    ev = evaluate_result(res, seq)
    assert ev["rpe_trans_m"] == pytest.approx(0.01, rel=1e-6) and "ate_se3_m" not in ev
    assert any("RPE only" in note for note in ev["notes"])
