"""``ecsv-recon batch`` (issue #15, many clips): two synthetic clips through Ray give the same
depth, poses and meshes as two serial ``fuse`` runs; a failing clip leaves the others
finished and ``batch.json`` says why; ``--engine local``; a missing Ray; Ctrl-C / SIGTERM.

One local Ray instance serves the in-process tests of this module (started once: it takes
seconds); the CLI reuses an initialised Ray instead of starting its own.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from ecsv_recon_cli.main import main

try:
    import ray
except ImportError:  # the test extra installs it; without it only the Ray tests skip
    ray = None
NO_RAY = "Ray is not installed (pip install 'ecsv-recon[ray]'; the test extra has it)"
o3d = pytest.importorskip("open3d")

#: small and fast: GT poses, one TTT epoch (so the TTT stage runs), 160x120 (80x60 leaves
#: the TSDF of the tiny preset empty), no report (batch computes its metrics then; that they
#: equal the report's is test_metrics_without_report_are_the_reports)
SMALL = ["--poses", "gt", "--set", "ingest.width=160", "--set", "ingest.height=120", "--set", "ttt.epochs=1",
         "--set", "export.report=false"]
#: torch threads of each clip's Ray task (--cpus-per-clip); the serial runs use the same
#: count, since TTT amplifies the rounding of a different one
THREADS = 1


@pytest.fixture(scope="module")
def clips(tmp_path_factory) -> list[Path]:
    from ecsv_recon.synth import get_preset, render_sequence

    root = tmp_path_factory.mktemp("clips")
    return [render_sequence(root / name, get_preset("tiny"), seed=seed) for name, seed in (("drive_a", 0),
                                                                                            ("drive_b", 1))]


@pytest.fixture(scope="module")
def broken(clips, tmp_path_factory) -> Path:
    """A copy of the first clip with an unreadable calibration (rig.yaml)."""
    seq = tmp_path_factory.mktemp("broken") / "drive_broken"
    shutil.copytree(clips[0], seq)
    (seq / "rig.yaml").write_text("image_size: [160, 120]\nleft: {K: [[1, 0], [0]]}\n")
    return seq


@pytest.fixture(scope="module")
def local_ray():
    if ray is None:
        pytest.skip(NO_RAY)
    old = signal.getsignal(signal.SIGTERM)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    signal.signal(signal.SIGTERM, old)  # ray.init installs its own
    yield ray
    ray.shutdown()


def _cli(args: list[str]) -> int:
    try:
        main(args)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


@pytest.fixture(scope="module")
def serial(clips, tmp_path_factory) -> dict[str, Path]:
    """Two serial ``fuse`` runs (torch on THREADS threads, as in the Ray tasks)."""
    import torch

    root = tmp_path_factory.mktemp("serial")
    before = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        for c in clips:
            assert _cli(["fuse", str(c), "-o", str(root / c.name), *SMALL]) == 0
    finally:
        torch.set_num_threads(before)
    return {c.name: root / c.name for c in clips}


@pytest.fixture(scope="module")
def ray_batch(clips, local_ray, tmp_path_factory) -> tuple[Path, dict]:
    """The batch folder and its first batch.json (a rerun rewrites it)."""
    out = tmp_path_factory.mktemp("batch") / "out"
    assert _cli(["batch", *map(str, clips), "-o", str(out), "--engine", "ray", "--cpus-per-clip", str(THREADS),
                 *SMALL]) == 0
    return out, _batch_json(out)


def _batch_json(out: Path) -> dict:
    return json.loads((out / "batch.json").read_text())


def _mesh_vertices(run: Path) -> np.ndarray:
    return np.asarray(o3d.io.read_triangle_mesh(str(run / "mesh.ply")).vertices)


def _same_outputs(run: Path, ref: Path) -> None:
    from scipy.spatial import cKDTree

    depth = sorted(p.relative_to(run) for p in run.glob("depth/*/*.npy"))
    assert depth and depth == sorted(p.relative_to(ref) for p in ref.glob("depth/*/*.npy"))
    assert {p.parts[1] for p in depth} == {"initial", "ttt"}
    for rel in depth:  # byte-equal: the same code on the same thread count
        assert (run / rel).read_bytes() == (ref / rel).read_bytes(), rel
    with np.load(run / "poses" / "poses.npz") as a, np.load(ref / "poses" / "poses.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
    # Open3D's TSDF threads give no fixed vertex order: same count, each vertex within 1e-4 m of one of the other's
    verts, ref_verts = _mesh_vertices(run), _mesh_vertices(ref)
    assert verts.shape == ref_verts.shape and len(verts) > 100
    assert cKDTree(ref_verts).query(verts)[0].max() < 1e-4
    assert cKDTree(verts).query(ref_verts)[0].max() < 1e-4


def test_ray_batch_equals_serial_fuse_runs(ray_batch, serial, clips):
    from ecsv_recon.batch import clip_metrics
    from ecsv_recon.config import load_config

    cfg = load_config(None, [a for a in SMALL if "=" in a] + ["poses.backend=gt"])
    out, data = ray_batch
    assert data["engine"] == "ray" and data["total"] == data["done"] == data["ok"] == 2 and data["failed"] == 0
    assert data["resources_per_clip"] == {"cpus": THREADS, "gpus": 0.0}
    by_clip = {c["clip"]: c for c in data["clips"]}
    assert list(by_clip) == [c.name for c in clips]  # in the order given
    for c in clips:
        run, ref = out / c.name, serial[c.name]
        _same_outputs(run, ref)
        entry = by_clip[c.name]
        assert entry["status"] == "ok" and entry["error"] is None
        assert entry["frames"] == entry["frames_posed"] == 4
        fsum = json.loads((ref / "fusion" / "summary.json").read_text())
        assert (entry["mesh_vertices"], entry["mesh_triangles"]) == (fsum["vertices"], fsum["triangles"])
        assert entry["ate_rmse_m"] is None  # GT poses: no estimate to score
        assert entry["depth"]["kind"] == "ttt" and entry["depth"]["pixels"] > 1000
        assert 0 < entry["depth"]["abs_rel"] < 0.5
        assert entry["depth"] == clip_metrics(ref, cfg)[1]  # the serial run's depth scores the same
        assert set(entry["stages"].values()) == {"ran"}, entry["stages"]  # every stage ran, TTT included
        assert entry["seconds"] > 0
    # each clip ran in a Ray worker process of its own, not in this one
    workers = [by_clip[c.name]["worker"] for c in clips]
    assert len(set(workers)) == 2 and all(not w.endswith(f":{os.getpid()}") for w in workers)


def test_rerun_reuses_every_stage(ray_batch, clips, capsys):
    out_dir = ray_batch[0]
    capsys.readouterr()
    assert _cli(["batch", *map(str, clips), "-o", str(out_dir), "--engine", "ray", "--cpus-per-clip",
                 str(THREADS), *SMALL]) == 0
    out = capsys.readouterr().out
    for entry in _batch_json(out_dir)["clips"]:
        assert entry["status"] == "ok"
        assert set(entry["stages"].values()) == {"cached"}, entry["stages"]
    # the summary table on stdout names both clips and the totals
    assert all(c.name in out for c in clips) and "2 ok, 0 failed" in out


def test_failing_clip_leaves_the_other_finished(clips, broken, local_ray, tmp_path, capsys):
    out = tmp_path / "out"
    rc = _cli(["batch", str(broken), str(clips[1]), "-o", str(out), "--engine", "ray", *SMALL, "--no-ttt"])
    assert rc == 1  # a clip failed
    data = _batch_json(out)
    assert (data["ok"], data["failed"]) == (1, 1)
    bad, good = data["clips"]
    assert bad["clip"] == "drive_broken" and bad["status"] == "failed" and bad["stage"] == "ingest"
    assert "rig.yaml" in bad["error"] and "\n" not in bad["error"]
    assert good["status"] == "ok" and good["mesh_vertices"] > 100
    assert (out / clips[1].name / "mesh.ply").is_file() and (out / clips[1].name / "stages" / "export.json").is_file()
    captured = capsys.readouterr()
    lines = [l for l in captured.err.splitlines() if "drive_broken" in l]
    assert len(lines) == 1 and "failed in stage 'ingest'" in lines[0] and "rig.yaml" in lines[0], captured.err
    assert "1 ok, 1 failed" in captured.out


def test_engine_local_runs_in_this_process_and_equals_fuse(clips, serial, tmp_path):
    import torch

    out = tmp_path / "out"
    before = torch.get_num_threads()
    torch.set_num_threads(THREADS)  # --engine local keeps this process's thread count
    try:
        assert _cli(["batch", str(clips[1]), "-o", str(out), "--engine", "local", *SMALL]) == 0
    finally:
        torch.set_num_threads(before)
    data = _batch_json(out)
    assert data["engine"] == "local" and data["resources_per_clip"] == {} and data["state"] == "finished"
    entry = data["clips"][0]
    assert entry["status"] == "ok" and entry["worker"].endswith(f":{os.getpid()}")
    _same_outputs(out / clips[1].name, serial[clips[1].name])


def test_metrics_without_report_are_the_reports(clips, tmp_path):
    """ATE and depth metrics: from report.json, or computed the report's way when it is off."""
    from ecsv_recon.batch import clip_metrics, run_batch
    from ecsv_recon.config import load_config
    from ecsv_recon.traj.io import read_trajectory, write_trajectory

    gt = read_trajectory(clips[0] / "poses.txt", times=clips[0] / "times.txt")
    rng = np.random.default_rng(3)
    T = gt.T_wc.copy()
    T[:, :3, 3] += rng.normal(0, 0.02, (len(T), 3))  # a 2 cm noisy estimate
    est = write_trajectory(tmp_path / "est.tum", type(gt).from_poses(T, gt.timestamps, "est"), "tum")
    cfg = load_config(None, ["ingest.width=160", "ingest.height=120", "ttt.enabled=false", "poses.backend=file",
                             f"poses.file={est}"])
    res = run_batch([clips[0]], tmp_path / "out", cfg, engine="local")
    entry = res.clips[0]
    assert entry.ok and entry.ate_rmse_m is not None and 0.005 < entry.ate_rmse_m < 0.1
    run = tmp_path / "out" / clips[0].name
    report = json.loads((run / "report.json").read_text())
    assert entry.ate_rmse_m == report["poses"]["ape_translation_m"]["rmse"]
    (run / "report.json").unlink()
    ate, depth = clip_metrics(run, cfg)
    assert ate == pytest.approx(entry.ate_rmse_m, rel=1e-9)
    assert depth["kind"] == "initial" and depth["pixels"] == entry.depth["pixels"]
    assert depth["abs_rel"] == pytest.approx(entry.depth["abs_rel"], rel=1e-9)


def test_missing_ray_is_one_line_exit_2(clips, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert _cli(["batch", str(clips[0]), "-o", str(tmp_path / "out"), *SMALL]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ecsv-recon: error: the ray engine needs Ray"), err
    assert "pip install 'ecsv-recon[ray]'" in err[0]


def test_two_clips_with_the_same_folder_name_is_an_error_up_front(clips, tmp_path, capsys):
    other = tmp_path / "elsewhere" / clips[0].name
    shutil.copytree(clips[0], other)
    out = tmp_path / "out"
    assert _cli(["batch", str(clips[0]), str(other), "-o", str(out), "--engine", "local", *SMALL]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "same folder name 'drive_a'" in err[0], err
    assert not out.exists()


def test_run_folder_names(tmp_path):
    """A clip's run folder is its folder's name as given: a symlink keeps its own name."""
    from ecsv_recon.batch import clip_names

    (tmp_path / "data" / "take_0042").mkdir(parents=True)
    (tmp_path / "shot_a").symlink_to(tmp_path / "data" / "take_0042")
    assert clip_names([tmp_path / "shot_a", tmp_path / "data" / "take_0042" / "..", tmp_path / "data" / "x/"]) == [
        "shot_a", "data", "x"]


def test_resources_no_node_has_are_refused(clips, local_ray, tmp_path, capsys):
    assert _cli(["batch", str(clips[0]), "-o", str(tmp_path / "out"), "--gpus-per-clip", "64", *SMALL]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no Ray node has 1 CPUs and 64 GPUs" in err[0], err


# -- interrupts: a real process, signal to its process group (as a terminal's Ctrl-C) ----


def _session_processes(sid: int) -> list[str]:
    """Command lines of the live processes of session ``sid`` (Ray's daemons and workers
    inherit the session of the batch that started them, in their own process groups)."""
    found = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[3]) == sid and fields[0] != "Z":
                found.append((p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:120])
        except (OSError, IndexError, ValueError):
            continue
    return found


@pytest.mark.parametrize("sig, engine, code", [(signal.SIGTERM, "ray", 143), (signal.SIGINT, "local", 130)])
def test_interrupt_exits_with_one_line(sig, engine, code, clips, tmp_path):
    if engine == "ray" and ray is None:
        pytest.skip(NO_RAY)
    out = tmp_path / "out"
    args = ["batch", *map(str, clips), "-o", str(out), "--engine", engine, "--num-cpus", "2", *SMALL,
            "--set", "ttt.epochs=40"]
    proc = subprocess.Popen([sys.executable, "-m", "ecsv_recon_cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    t0 = time.monotonic()
    while not any((out / c.name / "ttt" / "checkpoint.pt").is_file() for c in clips):  # inside TTT
        if proc.poll() is not None:
            pytest.fail(f"batch ended (rc {proc.returncode}) before TTT: {proc.communicate()[1][-2000:]}")
        if time.monotonic() - t0 > 240:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail("batch did not reach TTT in time")
        time.sleep(0.05)
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    lines = [l for l in err.splitlines() if l.startswith("ecsv-recon:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"ecsv-recon: interrupted by {signal.Signals(sig).name} in stage 'batch' at 0/2"), lines
    assert "rerun the same command: finished clips and stages are reused" in lines[0]
    assert _batch_json(out)["state"] == "interrupted" and _batch_json(out)["done"] == 0  # not a stale "all done"
    # finished stages are kept for the rerun; the interrupted TTT left no record
    assert any((out / c.name / "stages" / "depth.json").is_file() for c in clips)
    assert not any((out / c.name / "stages" / "ttt.json").is_file() for c in clips)
    for _ in range(50):  # nothing of the batch (Ray's daemons, its workers) is left running
        left = _session_processes(proc.pid)
        if not left:
            break
        time.sleep(0.2)
    assert not left, left


@pytest.mark.slow
def test_existing_cluster_with_address(clips, tmp_path):
    """`--address` joins a running cluster (a head started here with `ray start --head --block`)
    and leaves it running; the outputs land in OUT/<clip>/ as with a local instance."""
    if ray is None:
        pytest.skip(NO_RAY)
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray_cli = Path(sys.executable).with_name("ray")
    # its own short temp dir (socket paths are limited to ~107 characters): the head's
    # ray_current_cluster file stays there, not in /tmp/ray where other drivers look
    temp = Path(tempfile.mkdtemp(prefix="ecsvray", dir="/tmp"))
    head = subprocess.Popen([str(ray_cli), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
                             "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        out = tmp_path / "out"
        proc = subprocess.run([sys.executable, "-m", "ecsv_recon_cli", "batch", str(clips[0]), "-o", str(out),
                               "--address", f"127.0.0.1:{port}", *SMALL, "--no-ttt"],
                              check=False, capture_output=True, text=True, timeout=180)
        assert proc.returncode == 0, proc.stderr[-2000:]
        data = _batch_json(out)
        assert data["address"] == f"127.0.0.1:{port}" and data["ok"] == 1
        assert (out / clips[0].name / "mesh.ply").is_file()
        assert head.poll() is None, "the batch stopped the cluster it joined"
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        head.wait(timeout=60)
    for _ in range(50):
        if not _session_processes(head.pid):
            break
        time.sleep(0.2)
    assert not _session_processes(head.pid)
    shutil.rmtree(temp, ignore_errors=True)


def test_a_clip_failing_after_ingest_reports_its_frames(tmp_path):
    """A 96x72 clip ORB-SLAM3 cannot start on fails in consistency: batch.json said "frames": 0."""
    from ecsv_recon.batch_clip import run_clip
    from ecsv_recon.config import load_config
    from ecsv_recon.synth import get_preset, render_sequence

    clip = render_sequence(tmp_path / "tiny", get_preset("room", frames=4, width=96, height=72), seed=0)
    res = run_clip(clip, tmp_path / "run", load_config(None, ["ttt.enabled=false"]))
    assert res.status == "failed" and res.stage == "consistency"
    assert (res.frames, res.frames_posed) == (4, 0) and "--poses gt" in res.error


def test_a_clip_whose_run_folder_is_unusable_fails_in_setup_and_the_batch_goes_on(tiny_seq, tmp_path):
    """A run folder of another format version: the clip fails in 'setup' with the folder's
    one-line reason (the failure handler used to raise again and stop the whole batch)."""
    import json

    from ecsv_recon.batch_clip import run_clip
    from ecsv_recon.config import load_config

    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"format": "ecsv-recon-run", "format_version": 999}))
    res = run_clip(tiny_seq, run, load_config(None, ["ttt.enabled=false", "poses.backend=gt"]))
    assert res.status == "failed" and res.stage == "setup" and "incompatible version" in res.error
    assert "\n" not in res.error and res.traceback is None  # a user error: no traceback


def test_batch_into_a_file_is_one_line(clips, tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    assert _cli(["batch", str(clips[0]), "-o", str(tmp_path / "afile"), *SMALL]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"ecsv-recon: error: {tmp_path / 'afile'}: is a file, not a folder"], err


def test_a_clip_the_user_may_not_read_fails_in_one_line_without_a_traceback(tiny_seq, tmp_path, monkeypatch):
    """A PermissionError naming a path is the user's to fix, as the CLI says: batch.json gets
    its one line and no traceback (a bug's traceback is still kept)."""
    from pathlib import Path

    from ecsv_recon.batch_clip import run_clip
    from ecsv_recon.config import load_config

    left, real = tiny_seq / "left", Path.iterdir

    def iterdir(self):
        if self == left:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "iterdir", iterdir)
    res = run_clip(tiny_seq, tmp_path / "run", load_config(None, ["ttt.enabled=false", "poses.backend=gt"]))
    assert res.status == "failed" and "Permission denied" in res.error and res.traceback is None


def test_a_ctrl_c_a_library_turned_into_its_own_error_stops_the_batch(tiny_seq, tmp_path, monkeypatch):
    """Audit of session 19: a Ctrl-C during Open3D's first import surfaces as ImportError; the
    batch recorded the clip as failed in fusion and went on, instead of stopping."""
    import ecsv_recon.pipeline as pipeline
    from ecsv_recon.batch_clip import run_clip
    from ecsv_recon.config import load_config

    def interrupted_import(*args, **kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise ImportError("initialization failed")  # as open3d's pybind import does

    monkeypatch.setattr(pipeline, "run_pipeline", interrupted_import)
    with pytest.raises(KeyboardInterrupt):
        run_clip(tiny_seq, tmp_path / "run", load_config(None, ["ttt.enabled=false"]))
