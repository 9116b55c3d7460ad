"""eval-traj on the command line, its JSON, and the trajectory figure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ecsv_recon_cli.main import main
from ecsv_recon.traj.io import Trajectory, read_trajectory, write_trajectory
from ecsv_recon.traj.plot import plot_trajectories
from ecsv_recon.traj.synthetic import drive_trajectory


def _noisy(gt: Trajectory, sigma: float, seed: int, name: str) -> Trajectory:
    est = Trajectory(gt.timestamps, gt.T_wc.copy(), gt.timed, name)
    est.T_wc[:, :3, 3] += np.random.default_rng(seed).normal(0, sigma, (len(gt), 3))
    return est


def test_eval_traj_cli_kitti_clip(tmp_path: Path, kitti_clip: Path, capsys) -> None:
    gt = read_trajectory(kitti_clip / "poses.txt")
    est = _noisy(gt, 0.03, 0, "est")
    est.T_wc[7] = np.nan
    write_trajectory(tmp_path / "est.kitti", est)
    out_json, out_png = tmp_path / "r.json", tmp_path / "fig.png"
    # est.kitti has no times (the GT has, beside it): by row index only when asked
    main(["eval-traj", str(tmp_path / "est.kitti"), str(kitti_clip / "poses.txt"), "--gt-format", "kitti",
          "--associate", "index", "--delta", "2", "--delta-m", "10", "--json", str(out_json), "--plot", str(out_png)])
    text = capsys.readouterr().out
    assert "APE translation" in text and "matched    50 of 51" in text and "1 without pose" in text
    assert "NOT the KITTI benchmark metric" in text
    d = json.loads(out_json.read_text())
    assert d["counts"]["matched"] == 50 and d["association"] == "index"
    assert 0.03 < d["ape_translation_m"]["rmse"] < 0.07
    assert d["rpe"]["delta_frames"] == 2
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_traj_cli_bad_input_is_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "bad.tum").write_text("0 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n")
    (tmp_path / "gt.tum").write_text("0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n")
    with pytest.raises(SystemExit) as ei:
        main(["eval-traj", str(tmp_path / "bad.tum"), str(tmp_path / "gt.tum")])
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert "bad.tum" in err and "line 2" in err and len(err.strip().splitlines()) == 1


def test_eval_traj_cli_names_its_own_align_flag(tmp_path: Path, capsys) -> None:
    """A degenerate alignment: the library's advice names ``align=``, the CLI's names the flag used."""
    gt = drive_trajectory(n=10, length_m=10.0, seed=9)
    line = Trajectory(gt.timestamps, gt.T_wc.copy(), name="line")
    line.T_wc[:, :3, 3] = np.outer(np.arange(10), [0, 0, 1.0])  # collinear positions
    write_trajectory(tmp_path / "gt.tum", gt)
    write_trajectory(tmp_path / "line.tum", line)
    write_trajectory(tmp_path / "base.tum", line)
    with pytest.raises(SystemExit) as ei:
        main(["eval-traj", str(tmp_path / "line.tum"), str(tmp_path / "gt.tum")])
    assert ei.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("matched positions of 'line' are degenerate (all on one line or one point); use --align origin or none")
    assert "align='origin'" not in err
    with pytest.raises(SystemExit) as ei:
        main(["eval-traj", str(tmp_path / "gt.tum"), str(tmp_path / "gt.tum"), "--baseline", str(tmp_path / "base.tum"),
              "--baseline-align", "sim3"])
    assert ei.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "cannot sim3-align: the 10 matched positions of 'base'" in err and err.endswith("use --baseline-align origin or none"), err


def test_plot_several_estimates(tmp_path: Path) -> None:
    import matplotlib.image as mpimg

    gt = drive_trajectory(n=80, length_m=60.0, seed=1)
    ests = {"ours": _noisy(gt, 0.05, 1, "ours"), "baseline": _noisy(gt, 0.5, 2, "baseline")}
    p = plot_trajectories(tmp_path / "traj.png", gt, ests, align="se3", title="test")
    img = mpimg.imread(p)
    assert img.shape[0] > 500 and img.shape[1] > 1000
    assert not list(tmp_path.glob(".*tmp*"))  # atomic: no temporary left behind
    # the format the name says (a .jpg held PNG bytes); one that matplotlib cannot write is refused
    assert plot_trajectories(tmp_path / "t.jpg", gt, ests).read_bytes()[:3] == b"\xff\xd8\xff"
    assert plot_trajectories(tmp_path / "t.pdf", gt, ests).read_bytes()[:5] == b"%PDF-"
    from ecsv_recon.errors import OutputError

    with pytest.raises(OutputError, match=r"cannot write a .xyz figure"):
        plot_trajectories(tmp_path / "t.xyz", gt, ests)
    # the CLI refuses it before any work: no --json written by a command that then fails
    write_trajectory(tmp_path / "gt.tum", gt)
    write_trajectory(tmp_path / "ours.tum", ests["ours"])
    with pytest.raises(SystemExit) as exc:
        main(["eval-traj", str(tmp_path / "ours.tum"), str(tmp_path / "gt.tum"), "--json", str(tmp_path / "r.json"),
              "--plot", str(tmp_path / "t.xyz")])
    assert exc.value.code == 2 and not (tmp_path / "r.json").exists()


def test_eval_traj_cli_baseline_with_its_own_alignment(tmp_path: Path, capsys) -> None:
    gt = drive_trajectory(n=60, length_m=40.0, seed=2)
    ours = _noisy(gt, 0.02, 3, "orbslam3")
    mono = _noisy(gt, 0.02, 4, "colmap")
    mono.T_wc[:, :3, 3] *= 0.25  # scale-free baseline
    for name, tr in (("gt", gt), ("orbslam3", ours), ("colmap", mono)):
        write_trajectory(tmp_path / f"{name}.tum", tr)
    main(["eval-traj", str(tmp_path / "orbslam3.tum"), str(tmp_path / "gt.tum"),
          "--baseline", str(tmp_path / "colmap.tum"), "--baseline-align", "sim3",
          "--json", str(tmp_path / "r.json"), "--plot", str(tmp_path / "f.png")])
    d = json.loads((tmp_path / "r.json").read_text())
    a, b = d["estimates"]
    assert (a["est"], a["align"], b["est"], b["align"]) == ("orbslam3", "se3", "colmap", "sim3")
    assert b["alignment"]["scale"] == pytest.approx(4.0, rel=0.02)
    assert a["ape_translation_m"]["rmse"] < 0.06 and b["ape_translation_m"]["rmse"] < 0.06
    assert (tmp_path / "f.png").stat().st_size > 10_000


def test_eval_traj_cli_time_offset_and_euroc(tmp_path: Path, capsys) -> None:
    gt = drive_trajectory(n=40, length_m=30.0, seed=5)
    est = _noisy(gt, 0.01, 6, "est")
    est.timestamps = est.timestamps + 100.0  # another clock
    write_trajectory(tmp_path / "gt.csv", gt)  # EuRoC csv
    write_trajectory(tmp_path / "est.tum", est)
    main(["eval-traj", str(tmp_path / "est.tum"), str(tmp_path / "gt.csv"), "--time-offset", "-100",
          "--json", str(tmp_path / "r.json")])
    d = json.loads((tmp_path / "r.json").read_text())
    assert d["counts"]["matched"] == 40 and d["association"] == "timestamp"
    with pytest.raises(SystemExit) as ei:
        main(["eval-traj", str(tmp_path / "est.tum"), str(tmp_path / "gt.csv")])
    assert ei.value.code == 2 and "match" in capsys.readouterr().err


def test_eval_traj_cli_uses_the_times_beside_a_kitti_file(tmp_path: Path, capsys) -> None:
    """A strided run's export/poses_kitti.txt has a row per processed frame: matched to the
    GT by row number it paired the wrong frames; the times.txt beside it fixes that."""
    gt = drive_trajectory(n=40, length_m=30.0, seed=2)
    (tmp_path / "gt").mkdir()
    (tmp_path / "est").mkdir()
    write_trajectory(tmp_path / "gt" / "poses.txt", gt, "kitti")
    (tmp_path / "gt" / "times.txt").write_text("\n".join(f"{t:.6f}" for t in gt.timestamps) + "\n")
    est = gt.subset(np.arange(2, 40, 3))  # ingest.start=2, stride=3
    write_trajectory(tmp_path / "est" / "poses_kitti.txt", est, "kitti")
    (tmp_path / "est" / "times.txt").write_text("\n".join(f"{t:.6f}" for t in est.timestamps) + "\n")
    main(["eval-traj", str(tmp_path / "est" / "poses_kitti.txt"), str(tmp_path / "gt" / "poses.txt"),
          "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert "beside poses_kitti.txt" in out
    d = json.loads((tmp_path / "r.json").read_text())
    assert d["association"] == "timestamp" and d["counts"]["matched"] == len(est)
    assert d["ape_translation_m"]["rmse"] < 1e-6


def _one_line_error(args: list[str], capsys) -> str:
    """The stderr of a CLI call that must end with exit code 2 and one line."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as ei:
        main(args)
    err = capsys.readouterr().err.strip()
    assert ei.value.code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def _strided_kitti(folder: Path, gt: Trajectory, times_rows: int | None = None) -> Path:
    """``folder/poses_kitti.txt`` of every 3rd GT frame from 2, and a times.txt (``times_rows`` lines)."""
    folder.mkdir()
    est = gt.subset(np.arange(2, len(gt), 3))
    write_trajectory(folder / "poses_kitti.txt", est, "kitti")
    if times_rows != 0:
        t = est.timestamps[:times_rows]
        (folder / "times.txt").write_text("\n".join(f"{v:.6f}" for v in t) + "\n")
    return folder / "poses_kitti.txt"


def test_eval_traj_cli_baseline_uses_the_times_beside_it(tmp_path: Path, capsys) -> None:
    """A KITTI baseline ignored its times.txt and was matched by row index (APE 25 m)."""
    gt = drive_trajectory(n=40, length_m=30.0, seed=2)
    write_trajectory(tmp_path / "gt.tum", gt)
    base = _strided_kitti(tmp_path / "base", gt)
    main(["eval-traj", str(tmp_path / "gt.tum"), str(tmp_path / "gt.tum"), "--baseline", str(base),
          "--json", str(tmp_path / "r.json")])
    b = json.loads((tmp_path / "r.json").read_text())["estimates"][1]
    assert b["association"] == "timestamp" and b["counts"]["matched"] == 13
    assert b["ape_translation_m"]["rmse"] < 1e-6
    (tmp_path / "t.txt").write_text((base.parent / "times.txt").read_text())
    (base.parent / "times.txt").unlink()
    main(["eval-traj", str(tmp_path / "gt.tum"), str(tmp_path / "gt.tum"), "--baseline", str(base),
          "--baseline-times", str(tmp_path / "t.txt"), "--json", str(tmp_path / "r.json")])
    b = json.loads((tmp_path / "r.json").read_text())["estimates"][1]
    assert b["association"] == "timestamp" and b["ape_translation_m"]["rmse"] < 1e-6
    err = _one_line_error(["eval-traj", str(tmp_path / "gt.tum"), str(tmp_path / "gt.tum"), "--baseline", str(base)],
                          capsys)
    assert "has no timestamps" in err and "--baseline-times FILE" in err


def test_eval_traj_cli_refuses_to_pair_rows_without_times(tmp_path: Path, capsys) -> None:
    """An untimed KITTI estimate of 13 rows vs a timed 40-row GT was matched by row index
    (garbage, exit 0); a times.txt beside it with the wrong line count was dropped silently."""
    gt = drive_trajectory(n=40, length_m=30.0, seed=2)
    write_trajectory(tmp_path / "gt.tum", gt)
    est = _strided_kitti(tmp_path / "est", gt, times_rows=0)
    err = _one_line_error(["eval-traj", str(est), str(tmp_path / "gt.tum")], capsys)
    assert str(est) in err and "has no timestamps" in err and "--est-times FILE" in err and "--associate index" in err
    write_trajectory(tmp_path / "gt.kitti", gt)  # neither has times, 13 vs 40 rows
    err = _one_line_error(["eval-traj", str(est), str(tmp_path / "gt.kitti")], capsys)
    assert "different row counts" in err and "--est-times FILE / --gt-times FILE" in err
    bad = _strided_kitti(tmp_path / "bad", gt, times_rows=12)
    err = _one_line_error(["eval-traj", str(bad), str(tmp_path / "gt.tum")], capsys)
    assert err.startswith(f"ecsv-recon: error: {bad.parent / 'times.txt'}: has 12 timestamps") and "13 pose rows" in err
    main(["eval-traj", str(bad), str(tmp_path / "gt.tum"), "--associate", "index"])  # asked for: allowed
    assert "associated by index, but the estimate has 13 rows and the GT 40" in capsys.readouterr().out


@pytest.mark.parametrize("opt", [["--delta-m", "-5"], ["--delta-m", "0"], ["--max-diff", "-1"],
                                 ["--max-diff", "0"], ["--delta", "0"], ["--time-offset", "nan"]])
def test_eval_traj_cli_numeric_options_out_of_range(tmp_path: Path, capsys, opt: list[str]) -> None:
    """--delta-m -5 ended in a traceback; --delta-m 0 and --max-diff -1 were accepted."""
    gt = drive_trajectory(n=20, length_m=20.0, seed=2)
    write_trajectory(tmp_path / "gt.tum", gt)
    err = _one_line_error(["eval-traj", str(tmp_path / "gt.tum"), str(tmp_path / "gt.tum"), *opt], capsys)
    assert opt[0] in err


def test_eval_traj_cli_bad_files_are_one_line(tmp_path: Path, capsys) -> None:
    gt = drive_trajectory(n=20, length_m=20.0, seed=2)
    write_trajectory(tmp_path / "gt.tum", gt)
    (tmp_path / "bin.tum").write_bytes(b"\x7fELF\x02\x01\x01\x00" + bytes(range(256)))
    err = _one_line_error(["eval-traj", str(tmp_path / "bin.tum"), str(tmp_path / "gt.tum")], capsys)
    assert "bin.tum: is not UTF-8 text" in err
    err = _one_line_error(["eval-traj", str(tmp_path), str(tmp_path / "gt.tum")], capsys)
    assert "is a directory" in err
    write_trajectory(tmp_path / "ns.tum", Trajectory(gt.timestamps * 1e9 + 1e18, gt.T_wc))
    err = _one_line_error(["eval-traj", str(tmp_path / "ns.tum"), str(tmp_path / "gt.tum")], capsys)
    assert f"'{tmp_path / 'ns.tum'}' look like nanoseconds" in err


def test_eval_traj_cli_line_corrected_rotation_is_a_second_figure(tmp_path: Path, capsys) -> None:
    """On a straight path the main 'APE rotation' row is evo's; the line-corrected one is extra."""
    from ecsv_recon.geometry import make_pose

    n = 30
    T = np.stack([make_pose(np.eye(3), [0.01 * np.sin(i), 0.0, 0.5 * i]) for i in range(n)])
    gt = Trajectory(np.arange(n) * 0.1, T, True, "gt")
    est = _noisy(gt, 0.005, 0, "est")
    write_trajectory(tmp_path / "gt.tum", gt)
    write_trajectory(tmp_path / "est.tum", est)
    main(["eval-traj", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    d = json.loads((tmp_path / "r.json").read_text())
    assert "APE rot, line-corr." in out and "evo's" in out
    assert d["ape_rotation_line_corrected_deg"]["rmse"] < 0.1 * d["ape_rotation_deg"]["rmse"]
    curved = drive_trajectory(n=120, length_m=80.0, seed=1)  # not close to a line
    write_trajectory(tmp_path / "c.tum", curved)
    main(["eval-traj", str(tmp_path / "c.tum"), str(tmp_path / "c.tum"), "--json", str(tmp_path / "r.json")])
    assert "line-corr." not in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["ape_rotation_line_corrected_deg"] is None
