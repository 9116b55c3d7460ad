"""TTT over windows of frames: the window plan, the blend across overlaps, the border
figure, and the ``ttt`` stage with windows (reuse, equality with one window trained alone,
the Ray engine equal to the local one)."""

from __future__ import annotations

import signal

import numpy as np
import pytest

from ecsv_recon.config import load_config
from ecsv_recon.errors import ConfigError
from ecsv_recon.pipeline import TTTEngine, run_pipeline
from ecsv_recon.ttt.config import TTTConfig
from ecsv_recon.ttt.windows import blend_depth, blend_weights, border_consistency, border_pairs, plan_windows

try:
    import ray
except ImportError:  # the ray extra is optional; the test extra has it
    ray = None

BASE = ["poses.backend=gt", "ingest.width=104", "ingest.height=32", "ttt.epochs=1", "ttt.lr=0.01", "ttt.threads=1",
        "export.depth=false"]
WINDOWED = [*BASE, "ttt.window=6", "ttt.window_overlap=2"]


@pytest.mark.parametrize("n, length, overlap", [(12, 6, 2), (100, 50, 10), (95, 50, 10), (2000, 64, 16), (7, 6, 3)])
def test_windows_cover_the_clip_with_the_overlap_asked(n, length, overlap):
    w = plan_windows(n, length, overlap)
    assert w[0][0] == 0 and w[-1][1] == n and all(e - s == length for s, e in w)
    shared = [a[1] - b[0] for a, b in zip(w[:-1], w[1:])]
    assert min(shared) >= overlap and max(shared) - min(shared) <= 1  # evenly spread
    assert len(plan_windows(n, length, overlap)) == len(w)  # deterministic
    if len(w) > 2:  # one window fewer could not keep the overlap: its starts would be too far apart
        assert (n - length) / (len(w) - 2) > length - overlap


def test_one_window_when_it_holds_the_clip():
    assert plan_windows(10, 0, 3) == [(0, 10)] and plan_windows(10, 10, 3) == [(0, 10)]
    with pytest.raises(ConfigError, match="window_overlap"):
        plan_windows(100, 10, 6)
    with pytest.raises(ConfigError, match="window_overlap"):
        TTTConfig(window=10, window_overlap=6).validate()
    with pytest.raises(ConfigError, match="at least 4"):
        TTTConfig(window=2).validate()


def test_blend_weights_cross_fade_linearly():
    w = blend_weights([(0, 6), (4, 10)], 10)
    assert np.allclose(w.sum(0), 1)
    assert np.allclose(w[0, :4], 1) and np.allclose(w[1, 6:], 1)
    assert np.allclose(w[0, 4:6], [0.75, 0.25]) and np.allclose(w[1, 4:6], [0.25, 0.75])


def test_blend_is_in_inverse_depth_and_keeps_holes_filled():
    a, b = np.full((2, 3), 1.0), np.full((2, 3), 2.0)
    b[0, 0] = 0  # no depth in one window's map: the other's value
    out = blend_depth([a, b], [0.5, 0.5])
    assert out[1, 1] == pytest.approx(1 / (0.5 / 1 + 0.5 / 2)) and out[0, 0] == 1.0
    assert np.array_equal(blend_depth([a], [1.0]), a.astype(np.float32))


def test_border_figure_finds_a_jump_at_the_border():
    K = np.array([[50.0, 0, 20], [0, 50, 15], [0, 0, 1]])
    n, windows = 12, [(0, 7), (5, 12)]
    T = np.repeat(np.eye(4)[None], n, 0)
    T[:, 0, 3] = 0.05 * np.arange(n)  # sideways motion over a plane 4 m away
    steady = [np.full((30, 40), 4.0) for _ in range(n)]
    flat = border_consistency(steady, T, K, windows)
    assert flat["border"] < 1e-6 and flat["inside"] < 1e-6
    jumped = [d * (1.1 if i >= 6 else 1.0) for i, d in enumerate(steady)]  # the next window 10 % further
    fig = border_consistency(jumped, T, K, windows)
    assert 6 in border_pairs(windows) and fig["border"] > 0.01 and fig["inside"] < 1e-6


@pytest.fixture(scope="module")
def windowed_run(short_street, tmp_path_factory):
    run = tmp_path_factory.mktemp("windows") / "run"
    summary = run_pipeline(short_street, run, load_config(None, WINDOWED), until="ttt")
    return short_street, run, summary


def test_windowed_stage_writes_blended_depth(windowed_run):
    _, run, summary = windowed_run
    ttt = summary.stage("ttt").summary
    assert ttt["windows"] == [[0, 6], [3, 9], [6, 12]] and len(ttt["window_summaries"]) == 3
    assert set(ttt["border_consistency"]) == {"initial", "ttt"}
    depth = [np.load(run / "depth" / "ttt" / f"{i:06d}.npy") for i in range(12)]
    assert all(d.shape == (32, 104) and (d > 0).mean() > 0.9 for d in depth)
    for s, e in ttt["windows"]:  # blended: the windows' maps are gone, their record and weights stay
        folder = run / "ttt" / "windows" / f"{s:06d}-{e:06d}"
        assert (folder / "done.json").is_file() and (folder / "weights.pt").is_file()
        assert not (folder / "depth").exists()


def test_interrupted_stage_reuses_finished_windows(windowed_run, tmp_path, monkeypatch):
    import ecsv_recon.ttt.trainer as trainer

    seq, ref, _ = windowed_run
    real, calls = trainer.run_ttt, []

    def counted(*a, **k):
        calls.append(tuple(k["window"]))
        if len(calls) == 3 and stop_at_third:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(trainer, "run_ttt", counted)
    stop_at_third = True
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(seq, tmp_path / "run", load_config(None, WINDOWED), until="ttt")
    stop_at_third = False
    run_pipeline(seq, tmp_path / "run", load_config(None, WINDOWED), until="ttt")
    assert calls == [(0, 6), (3, 9), (6, 12), (6, 12)]  # the rerun trained only the unfinished window
    for i in range(12):
        np.testing.assert_array_equal(np.load(tmp_path / "run" / "depth" / "ttt" / f"{i:06d}.npy"),
                                      np.load(ref / "depth" / "ttt" / f"{i:06d}.npy"))


def test_frames_of_one_window_equal_that_window_trained_alone(windowed_run, tmp_path):
    """Frames 0-2 belong to window [0, 6) only: they equal ``run_ttt`` on that window by itself
    (in a copy of the run folder without its TTT results: same flow and D^0)."""
    import shutil

    from ecsv_recon.pipeline.artifacts import depth_path
    from ecsv_recon.pipeline.depth_stages import load_model, ttt_inputs
    from ecsv_recon.pipeline.rundir import RunDir
    from ecsv_recon.ttt.infer import infer_depth, torch_threads
    from ecsv_recon.ttt.trainer import run_ttt

    _, run, _ = windowed_run
    copy = tmp_path / "copy"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("ttt"))
    cfg = load_config(None, WINDOWED)
    rd = RunDir(copy)
    tcfg, seq, T, flow_seq = ttt_inputs(rd, cfg, "cpu")
    model = load_model(cfg, "cpu")
    d0 = lambda fr: np.stack([np.load(depth_path(rd, "initial", i)) for i in fr])  # noqa: E731
    res = run_ttt(seq, T, model, tcfg, copy, flow_seq=flow_seq, d0=d0, window=(0, 6))
    assert len(res.epochs) == 1 and res.temporal_pairs == [(i, i + 1) for i in range(5)]
    assert res.timings["flow_cache_hits"] == 6 + 5  # the flow stage's cache, read, not recomputed
    with torch_threads(tcfg.threads):  # the stage's thread count (the net's last bits depend on it)
        alone = [d for d, _ in infer_depth(model, seq, tcfg.size, seq.rig, "cpu", tcfg.min_disparity)]
    for i in range(3):
        np.testing.assert_array_equal(np.load(run / "depth" / "ttt" / f"{i:06d}.npy"), alone[i])


@pytest.mark.skipif(ray is None, reason="Ray is not installed")
def test_ray_engine_equals_the_local_one(windowed_run, tmp_path):
    seq, run, _ = windowed_run
    old = signal.getsignal(signal.SIGTERM)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    signal.signal(signal.SIGTERM, old)
    try:
        out = tmp_path / "ray"
        s = run_pipeline(seq, out, load_config(None, WINDOWED), until="ttt", engine=TTTEngine("ray", cpus=1))
        # a window that fails in its worker raises its own error in the driver, not Ray's wrapper
        bad = tmp_path / "bad"
        run_pipeline(seq, bad, load_config(None, WINDOWED), until="depth")
        d0 = bad / "depth" / "initial" / "000007.npy"
        d0.write_bytes(b"\0" * d0.stat().st_size)  # same size: the stage record still holds, the file does not
        with pytest.raises(ValueError):  # np.load's error, raised in the worker
            run_pipeline(seq, bad, load_config(None, WINDOWED), until="ttt", engine=TTTEngine("ray", cpus=1))
    finally:
        ray.shutdown()
    assert s.stage("ttt").summary["windows"] == [[0, 6], [3, 9], [6, 12]]
    for i in range(12):
        np.testing.assert_array_equal(np.load(out / "depth" / "ttt" / f"{i:06d}.npy"),
                                      np.load(run / "depth" / "ttt" / f"{i:06d}.npy"))


@pytest.mark.parametrize("args, says", [(["--address", "auto"], "need --engine ray"),
                                         (["--engine", "spark"], "unknown engine 'spark'"),
                                         (["--window", "2"], "at least 4 frames"),
                                         (["--engine", "ray"], "add --window N")])
def test_bad_window_flags_are_one_line_errors(short_street, tmp_path, capsys, args, says):
    from ecsv_recon_cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["fuse", str(short_street), "-o", str(tmp_path / "run"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and says in err[0], err
    assert not (tmp_path / "run" / "stages").exists()  # refused before any stage ran


def test_fuse_continues_a_windowed_run_and_reports_the_windows(windowed_run):
    seq, run, _ = windowed_run
    summary = run_pipeline(seq, run, load_config(None, WINDOWED))
    st = {s.name: s.status for s in summary.stages}
    assert st["ttt"] == "cached" and st["fusion"] == "ran"  # (104x32 is too small for a mesh; the report is the point)
    report = (run / "report.md").read_text()
    assert "TTT windows" in report and "3 windows of 6 frames" in report


def test_a_short_window_gets_an_overlap_that_fits_it():
    """--window 6 with the default overlap (8) was refused; the overlap is now at most half the
    window unless --set chooses it (then a bad one is an error naming the fix)."""
    from ecsv_recon_cli.pipeline_options import window_overrides

    from ecsv_recon.errors import ConfigError

    assert window_overrides(6) == ["ttt.window=6", "ttt.window_overlap=3"]
    assert window_overrides(40) == ["ttt.window=40", "ttt.window_overlap=8"]
    assert window_overrides(6, ["ttt.window_overlap=2"]) == ["ttt.window=6"]
    cfg = load_config(None, window_overrides(6))
    assert (cfg.ttt.window, cfg.ttt.window_overlap) == (6, 3)
    with pytest.raises(ConfigError, match=r"--set ttt.window_overlap=3"):
        load_config(None, ["ttt.window_overlap=5", *window_overrides(6, ["ttt.window_overlap=5"])])
