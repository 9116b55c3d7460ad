"""Mesh accuracy against a ground-truth mesh: precision, recall, F-score, Chamfer distance.

- *Precision* points: the reconstructed mesh sampled uniformly (``n`` points); their
  distance to the GT mesh (Open3D ``RaycastingScene.compute_distance``).
- *Recall* points: the GT surface the cameras actually observed, i.e. GT depth maps
  back-projected with the GT poses (within the fused depth range) and voxel-downsampled;
  their distance to the reconstructed mesh. (Sampling the whole GT mesh would count
  never-seen faces, such as the backs of buildings, as misses.)
- F-score at threshold ``tau``: ``2 P R / (P + R)`` with ``P`` / ``R`` the shares within
  ``tau``; Chamfer: mean of the two mean distances (metres).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class MeshScores:
    """Accuracy of a mesh at threshold ``tau`` (metres)."""

    tau: float
    precision: float
    recall: float
    fscore: float
    chamfer: float
    accuracy_mean: float
    completeness_mean: float

    def to_dict(self) -> dict:
        return asdict(self)


def distance_to_mesh(mesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) of ``(M, 3)`` points to a legacy Open3D triangle mesh, ``(M,)``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def sample_mesh(mesh, n: int, seed: int = 0) -> np.ndarray:
    """``(n, 3)`` points uniformly on the mesh surface (deterministic for ``seed``)."""
    rng = np.random.default_rng(seed)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.triangles)
    if len(f) == 0:
        return np.zeros((0, 3))
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]


def observed_gt_points(depths, poses: np.ndarray, K: np.ndarray, depth_max: float, voxel: float,
                       stride: int = 2) -> np.ndarray:
    """World points of GT depth maps (iterable of ``(H, W)``), depth in ``(0, depth_max]``,
    one point per ``voxel`` cell."""
    from ..geometry import backproject

    chunks = []
    for d, T in zip(depths, poses):
        d = np.asarray(d, np.float64)[::1, ::1]
        ok = np.isfinite(d) & (d > 0) & (d <= depth_max)
        sub = np.zeros_like(ok)
        sub[::stride, ::stride] = True
        ok &= sub
        p = backproject(np.where(ok, d, 0), K)[ok]
        chunks.append(p @ T[:3, :3].T + T[:3, 3])
    pts = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    if len(pts) == 0:
        return pts
    cells = np.floor(pts / voxel).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return pts[np.sort(first)]


def score_mesh(mesh, gt_mesh, gt_points: np.ndarray, tau: float, n_samples: int = 100_000,
               seed: int = 0) -> MeshScores:
    """Precision / recall / F-score at ``tau`` and Chamfer distance (see module docstring).

    Args:
        mesh: reconstructed legacy Open3D mesh.
        gt_mesh: GT legacy Open3D mesh (for precision distances).
        gt_points: ``(M, 3)`` observed GT surface points (for recall distances).
    """
    if len(mesh.triangles) == 0:
        return MeshScores(tau, 0.0, 0.0, 0.0, float("inf"), float("inf"), float("inf"))
    rec_pts = sample_mesh(mesh, n_samples, seed)
    d_acc = distance_to_mesh(gt_mesh, rec_pts)
    d_comp = distance_to_mesh(mesh, gt_points) if len(gt_points) else np.array([np.inf])
    p = float(np.mean(d_acc <= tau))
    r = float(np.mean(d_comp <= tau))
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    acc, comp = float(d_acc.mean()), float(d_comp.mean())
    return MeshScores(tau, p, r, f, 0.5 * (acc + comp), acc, comp)
