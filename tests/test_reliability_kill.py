"""SIGKILL in the middle of each stage of ``fuse``: finished stages are reused on the rerun,
the interrupted one is redone, and the final outputs equal those of an uninterrupted run.

Tolerance: the pipeline is deterministic on the CPU for a fixed seed and thread count (TTT included, resumed
from its epoch checkpoint), so depth maps must agree to 1e-5 relative, and the mesh exactly in vertex count and
to 0.1 mm in vertex position (as vertex sets: Open3D's voxel hash map has no fixed order,
and its multi-threaded integration moves vertices by ~1e-6 m between runs).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
from scipy.spatial import cKDTree

from ecsv_recon.config import load_config
from ecsv_recon.pipeline import run_pipeline
from ecsv_recon.synth import get_preset, render_sequence

OVERRIDES = ["poses.backend=gt", "ttt.epochs=2", "ingest.width=160", "ingest.height=120", "export.report=false"]

KILLER = r"""
import os, signal, sys
from ecsv_recon.config import load_config
from ecsv_recon.pipeline import run_pipeline

src, run, target = sys.argv[1:4]
overrides = sys.argv[4:]

class KillMidStage:
    stage = ""
    def start(self, stage, total=None):
        self.stage, self.count = stage, 0
    def advance(self, n=1, **metrics):
        self.count += n
        if self.stage.split(" ")[0] == target and self.count >= 1:
            os.kill(os.getpid(), signal.SIGKILL)
    def end(self):
        pass
    def warn(self, message):
        pass

run_pipeline(src, run, load_config(None, overrides), progress=KillMidStage())
"""


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    return render_sequence(tmp_path_factory.mktemp("kill") / "seq", get_preset("tiny", frames=5), seed=0)


@pytest.fixture(scope="module")
def reference(sequence, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("ref") / "run"
    run_pipeline(sequence, run, load_config(None, OVERRIDES))
    return run


def _final_outputs(run: Path) -> tuple[list[np.ndarray], np.ndarray]:
    depths = [np.load(p) for p in sorted((run / "depth" / "ttt").glob("*.npy"))]
    return depths, np.asarray(o3d.io.read_triangle_mesh(str(run / "mesh.ply")).vertices)


def _kill_then_resume(sequence: Path, run: Path, stage: str):
    # the same torch thread count as the reference run: TTT amplifies the rounding of a
    # different count (up to 0.5 % in depth on this clip with one pair per step)
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()))
    proc = subprocess.run([sys.executable, "-c", KILLER, str(sequence), str(run), stage, *OVERRIDES],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == -9, f"the run was not killed inside '{stage}': {proc.stderr[-2000:]}"
    assert not (run / "stages" / f"{stage}.json").exists()  # an interrupted stage never looks complete
    return run_pipeline(sequence, run, load_config(None, OVERRIDES))


def _check(stage: str, sequence: Path, reference: Path, tmp_path: Path) -> None:
    summary = _kill_then_resume(sequence, tmp_path / "run", stage)
    order = [s.name for s in summary.stages]
    status = {s.name: s.status for s in summary.stages}
    for before in order[: order.index(stage)]:
        assert status[before] == "cached", (before, status)
    assert status[stage] == "ran"
    depths, verts = _final_outputs(tmp_path / "run")
    ref_depths, ref_verts = _final_outputs(reference)
    assert len(depths) == len(ref_depths)
    # a resume that lost or repeated work would differ by percent
    for d, r in zip(depths, ref_depths):
        np.testing.assert_allclose(d, r, rtol=1e-5, atol=1e-6)
    assert verts.shape == ref_verts.shape
    # Open3D's voxel hash map gives no fixed vertex order: match each vertex to its nearest
    dist, _ = cKDTree(ref_verts).query(verts)
    assert dist.max() < 1e-4
    # the resumed run removed the temporary file(s) the killed one left half-written
    assert not [p for p in (tmp_path / "run").rglob("*") if ".tmp" in p.name]


@pytest.mark.parametrize("stage", ["depth", "ttt", "fusion"])
def test_kill_mid_stage_then_resume(stage, sequence, reference, tmp_path):
    _check(stage, sequence, reference, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["ingest", "poses", "flow", "consistency", "export"])
def test_kill_mid_stage_then_resume_other_stages(stage, sequence, reference, tmp_path):
    _check(stage, sequence, reference, tmp_path)
