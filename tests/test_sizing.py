"""The processing size of a run without TTT, chosen from the clip's near-surface disparity
(:mod:`ecsv_recon.pipeline.sizing`), and SGBM's left border."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from ecsv_recon_cli.main import app
from typer.testing import CliRunner

from ecsv_recon.config import IngestConfig, load_config
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.pipeline import run_pipeline, sizing
from ecsv_recon.synth import get_preset, render_sequence


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A 4:3 room at 320x240 (above the TTT size, 239x179), 3 frames, exact GT depth."""
    return render_sequence(tmp_path_factory.mktemp("room") / "seq", get_preset("room", frames=3, supersample=1), seed=1)


def _choose(near: float, monkeypatch, max_pixels: int | None = 320000):
    monkeypatch.setattr(sizing, "probe_near_disparity", lambda *a, **k: near)
    seq = SimpleNamespace(rig=SimpleNamespace(width=832, height=256))
    return sizing.size_without_ttt(seq, [0], IngestConfig(no_ttt_max_pixels=max_pixels), (373, 115))


def test_the_size_follows_the_near_disparity(monkeypatch):
    """832x256 source, TTT size 373x115: the width keeps the near surfaces at 48 px of disparity."""
    c = _choose(96.0, monkeypatch)
    assert c.size == (416, 128) and c.limit == "disparity"  # 832 * 48 / 96
    assert _choose(20.0, monkeypatch).size == (832, 256)  # 20 px: the source size
    assert _choose(20.0, monkeypatch).limit == "source"
    c = _choose(20.0, monkeypatch, max_pixels=100000)  # the pixel budget: 832 * sqrt(100000 / 212992) = 570
    assert c.size == (568, 175) and c.limit == "pixels"
    monkeypatch.setattr(sizing, "probe_near_disparity", lambda *a, **k: 20.0)
    odd = SimpleNamespace(rig=SimpleNamespace(width=333, height=251))  # not a multiple of 8: kept as it is
    assert sizing.size_without_ttt(odd, [0], IngestConfig(), (239, 179)).size == (333, 251)
    c = _choose(300.0, monkeypatch)  # 133 px wide would be below the TTT size
    assert c.size == (373, 115) and c.limit == "ttt-size"


def test_the_probe_finds_the_near_disparity_of_the_gt(room):
    """The probe (the shipped net at the TTT size) against the GT depth's 99.5th percentile."""
    seq = open_sequence(room)
    gt = max(float(np.percentile(seq.rig.focal * seq.rig.baseline / d[np.isfinite(d) & (d > 0)], 99.5))
             for d in (seq.gt_depth(i) for i in range(len(seq))))
    near = sizing.probe_near_disparity(seq, list(range(len(seq))), (239, 179))
    assert near == pytest.approx(gt, rel=0.2)


def test_a_run_without_ttt_is_processed_at_the_chosen_size(room, tmp_path):
    """The choice is made before ingest, written into config.yaml and the ingest summary, and
    the run is processed and exported at it; with TTT, or by default, the size stays the TTT budget's."""
    r = CliRunner(env={"COLUMNS": "240"}).invoke(app, ["depth", str(room), "-o", str(tmp_path / "no-ttt"), "--no-ttt",
                                                         "--poses", "gt", "--backbone", "sgbm", "--set", "ingest.no_ttt_size=disparity"])
    assert r.exit_code == 0, r.output
    assert "size from the clip's disparity" in r.output
    assert open_sequence(tmp_path / "no-ttt" / "input").rig.width == 320  # near surfaces ~20 px: the source size
    ingest = yaml.safe_load((tmp_path / "no-ttt" / "config.yaml").read_text())["ingest"]
    assert (ingest["width"], ingest["height"]) == (320, 240)
    summary = json.loads((tmp_path / "no-ttt" / "stages" / "ingest.json").read_text())["summary"]
    assert summary["size"] == [320, 240] and "bound: source" in summary["size_choice"]

    cfg = load_config(None, ["poses.backend=gt", "ttt.epochs=1"])
    run_pipeline(room, tmp_path / "ttt", cfg, until="ingest")
    assert open_sequence(tmp_path / "ttt" / "input").rig.width == 239
    fixed = load_config(None, ["poses.backend=gt", "ttt.enabled=false"])
    run_pipeline(room, tmp_path / "fixed", fixed, until="ingest")
    assert open_sequence(tmp_path / "fixed" / "input").rig.width == 239


def test_sgbm_drops_matches_into_its_left_padding():
    """A textured pair at a constant 24 px disparity: the left 24 columns have no match in the
    right image; a match that lands in the replicated padding is dropped, the rest kept."""
    from ecsv_recon.depth.sgbm import SGBMStereo

    rng = np.random.default_rng(0)
    tex = (rng.random((60, 184)) * 255).astype(np.uint8)
    left, right = tex[:, :-24], tex[:, 24:]  # left(x) = right(x - 24)
    raw = SGBMStereo(64, 5).raw_disparity_numpy(left, right)
    cols = np.broadcast_to(np.arange(left.shape[1]), raw.shape)
    ok = np.isfinite(raw)
    assert not (ok & (cols - np.nan_to_num(raw) < 0)).any()
    inner = ok[:, 40:-8]
    assert inner.mean() > 0.95 and np.abs(raw[:, 40:-8][inner] - 24).max() <= 1
