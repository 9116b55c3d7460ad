"""Multi-view consistency: exact GT depth is kept, injected outliers are rejected."""

from __future__ import annotations

import numpy as np
import pytest

from ecsv_recon.fusion.consistency import check_frame, neighbour_indices, read_cloud_ply, run_consistency
from ecsv_recon.io.readers import open_sequence


@pytest.fixture(scope="module")
def street(short_street):
    return open_sequence(short_street)


def test_neighbour_indices():
    ids = np.array([0, 1, 2, 5, 6, 9])
    assert neighbour_indices(5, ids, 2) == [2, 6]
    assert neighbour_indices(0, ids, 3) == [1, 2, 5]
    assert neighbour_indices(9, ids, 3) == [2, 5, 6]
    assert neighbour_indices(5, np.array([3, 4, 6, 7]), 3) == [3, 4, 6]  # ties: the earlier frame
    assert neighbour_indices(3, np.array([3]), 4) == []


def test_gt_depth_is_consistent_and_outliers_are_rejected(street):
    K, i = street.rig.K_left, 6
    nbs = [(street.gt_depth(j), street.gt_poses[j]) for j in (4, 5, 7, 8)]
    gt = street.gt_depth(i)
    valid = gt > 0
    mask, agree, score = check_frame(gt, street.gt_poses[i], nbs, K, rel_tol=0.03, min_views=2)
    assert mask.sum() / valid.sum() > 0.85  # the rest: pixels no neighbour sees (occlusion, border)
    assert np.nanmedian(score[valid]) == 1.0
    # Inject outliers: +20 % depth in two patches, and random far spikes.
    bad = gt.copy()
    rng = np.random.default_rng(0)
    bad[10:30, 40:90] *= 1.2
    bad[35:55, 120:170] *= 0.8
    spikes = rng.random(bad.shape) < 0.02
    bad[spikes] = 50.0
    injected = np.zeros_like(valid)
    injected[10:30, 40:90] = injected[35:55, 120:170] = True
    injected = (injected | spikes) & valid
    mask_b, _, _ = check_frame(bad, street.gt_poses[i], nbs, K, rel_tol=0.03, min_views=2)
    assert mask_b[injected].mean() < 0.02
    clean = valid & ~injected
    assert mask_b[clean].mean() > 0.85 * mask[clean].mean()  # injected errors cost clean pixels little


def test_run_consistency_writes_masks_scores_cloud_on_the_surface(street, tmp_path):
    import open3d as o3d

    n = len(street)
    s = run_consistency(list(range(n)), street.gt_depth, lambda i: street.frame(i).left, street.gt_poses,
                        street.rig.K_left, tmp_path / "cons", neighbours=4, min_views=2, rel_tol=0.03,
                        max_depth=15.0, cloud_stride=2)
    assert (tmp_path / "cons" / "masks" / "000000.png").is_file()
    assert np.load(tmp_path / "cons" / "scores" / "000011.npy").shape == (street.rig.height, street.rig.width)
    assert 0.7 < s.kept_share <= 1.0
    gt = np.stack([street.gt_depth(i) for i in range(n)])
    assert s.beyond_max_pixels == int((gt > 15.0).sum()) > 0  # counted, not hidden in kept_share
    assert s.beyond_max_share == pytest.approx((gt > 15.0).sum() / (gt > 0).sum())
    pts, cols = read_cloud_ply(tmp_path / "cons" / "cloud.ply")
    assert len(pts) == s.cloud_points > 1000 and cols.dtype == np.uint8
    pcd = o3d.io.read_point_cloud(str(tmp_path / "cons" / "cloud.ply"))
    assert len(pcd.points) == len(pts) and pcd.has_colors()
    scene = o3d.t.geometry.RaycastingScene()
    gt_mesh = o3d.io.read_triangle_mesh(str(street.root / "gt_mesh.ply"))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt_mesh))
    d = scene.compute_distance(o3d.core.Tensor(pts[::10].astype(np.float32))).numpy()
    assert np.percentile(d, 99) < 0.02  # GT depth back-projects onto the GT mesh (float32 PLY)


def test_an_interrupted_consistency_check_leaves_no_staging_file(street, tmp_path):
    """Ctrl-C mid-way used to leave ``.cloud.raw`` behind (zero-size or partial)."""
    def depth(i):
        if i == 3:
            raise KeyboardInterrupt
        return street.gt_depth(i)

    with pytest.raises(KeyboardInterrupt):
        run_consistency(list(range(len(street))), depth, lambda i: street.frame(i).left, street.gt_poses,
                        street.rig.K_left, tmp_path / "cons", neighbours=2, min_views=1, rel_tol=0.03,
                        max_depth=15.0, cloud_stride=2)
    assert not (tmp_path / "cons" / ".cloud.raw").exists() and not (tmp_path / "cons" / "cloud.ply").exists()
