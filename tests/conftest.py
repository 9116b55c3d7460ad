"""Shared fixtures: the shared real data and small synthetic sequences (rendered once)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
KITTI_CLIP = SHARED_DATA / "kitti_odom_06_f000-050"
GT_PAIRS = SHARED_DATA / "stereo_pairs_gt_disparity"


@pytest.fixture(scope="session")
def kitti_clip() -> Path:
    """The 51-frame KITTI 06 clip (plain layout)."""
    if not KITTI_CLIP.is_dir():
        pytest.skip("shared KITTI clip not present")
    return KITTI_CLIP


@pytest.fixture(scope="session")
def tiny_seq(tmp_path_factory) -> Path:
    """Synthetic 'tiny' preset (4 frames, 160x120, street, seed 0) in the generic layout."""
    from ecsv_recon.synth import PRESETS, render_sequence

    return render_sequence(tmp_path_factory.mktemp("tiny") / "seq", PRESETS["tiny"], seed=0)


@pytest.fixture(scope="session")
def short_street(tmp_path_factory) -> Path:
    """Synthetic street, 12 frames at 160x120 (fast, enough for SLAM/TTT smoke tests)."""
    from ecsv_recon.synth import get_preset, render_sequence

    preset = get_preset("street", frames=12, width=208, height=64, supersample=1)
    return render_sequence(tmp_path_factory.mktemp("street") / "seq", preset, seed=1)


@pytest.fixture(scope="session")
def raw_clip(tmp_path_factory) -> Path:
    """A 320x240 room through :func:`ecsv_recon.synth.raw_rig` (3 frames): views turned by
    about a degree, barrel distortion, exact GT depth and poses of the raw left camera."""
    from ecsv_recon.synth import get_preset, raw_rig, render_sequence

    preset = get_preset("room", frames=3, width=320, height=240, supersample=1)
    return render_sequence(tmp_path_factory.mktemp("raw") / "clip", preset, seed=2, rig=raw_rig(preset))
