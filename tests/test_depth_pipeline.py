"""The depth stage end to end: run folder files, eval-depth before/after, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ecsv_recon.export.depth import read_depth_exr, read_pfm
from ecsv_recon.io.readers import open_sequence
from ecsv_recon.ttt.stage import evaluate_depth_run, run_depth_stage
from ecsv_recon.ttt.trainer import TTTConfig

from test_ttt_trainer import StandIn

SIZE = (104, 32)


def test_stage_with_ttt_and_eval(short_street, tmp_path):
    seq = open_sequence(short_street)
    cfg = TTTConfig(epochs=1, size=SIZE, lr=1e-2, seed=1)
    res = run_depth_stage(seq, tmp_path, StandIn(), cfg, seq.gt_poses, poses_source="gt")
    assert res.ttt_result is not None and len(res.ttt_result.epochs) == 1
    for i in (0, 11):
        ch = read_depth_exr(tmp_path / "depth" / f"{i:06d}.exr")
        assert set(ch) == {"Z", "confidence"} and ch["Z"].shape == (32, 104)
        assert 0 <= ch["confidence"].min() and ch["confidence"].max() <= 1 and ch["confidence"].max() > 0
        disp = read_pfm(tmp_path / "depth" / f"{i:06d}.pfm")
        rig = seq.rig.scaled(*SIZE)
        assert np.allclose(ch["Z"], rig.focal * rig.baseline / disp, rtol=1e-4)
        assert (tmp_path / "depth" / f"{i:06d}.png").is_file()
        assert (tmp_path / "depth_before" / f"{i:06d}.npy").is_file()
    assert (tmp_path / "depth" / "preview.mp4").stat().st_size > 1000
    meta = json.loads((tmp_path / "depth_meta.json").read_text())
    assert meta["ttt"] and meta["size"] == list(SIZE) and len(meta["epochs"]) == 1
    m = evaluate_depth_run(tmp_path)
    for part in ("before", "after"):
        for k in ("photometric_l1", "photometric_l2", "temporal_inconsistency", "gt_abs_rel", "gt_delta_exceed_1"):
            assert np.isfinite(m[part][k]), (part, k)
        assert m[part]["gt_delta_acc_1"] == pytest.approx(1 - m[part]["gt_delta_exceed_1"])
    assert (tmp_path / "depth_metrics.json").is_file()


def test_cli_sgbm_no_ttt_and_eval(short_street, tmp_path):
    from typer.testing import CliRunner

    from ecsv_recon_cli.main import app

    r = CliRunner().invoke(app, ["depth", str(short_street), "-o", str(tmp_path), "--no-ttt", "--backbone", "sgbm",
                                 "--size", "104x32"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "depth" / "000000.exr").is_file() and not (tmp_path / "depth_before").exists()
    r = CliRunner().invoke(app, ["eval-depth", str(tmp_path), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output[r.output.index("{"):])
    assert "before" not in res and res["after"]["gt_abs_rel"] < 0.5
    r = CliRunner().invoke(app, ["eval-depth", str(tmp_path)])
    assert "photometric_l1" in r.output and "delta_exceed" in r.output


def test_cli_errors(short_street, tmp_path):
    from ecsv_recon_cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["depth", str(short_street), "-o", str(tmp_path), "--losses", "lr,zz"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["eval-depth", str(tmp_path / "nothing")])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["depth", str(short_street), "-o", str(tmp_path), "--poses", str(tmp_path / "missing.kitti"), "--backbone", "sgbm", "--no-ttt"])
    assert e.value.code == 2
