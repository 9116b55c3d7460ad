"""Mesh accuracy against a ground-truth mesh: precision, recall, F-score, Chamfer distance.

- *Precision* points: the reconstructed mesh sampled uniformly (``n`` points); their
  distance to the GT mesh (Open3D ``RaycastingScene.compute_distance``).
- *Recall* points: the GT surface the cameras actually observed, i.e. GT depth maps
  back-projected with the GT poses (within the fused depth range) and voxel-downsampled;
  their distance to the reconstructed mesh. (Sampling the whole GT mesh would count
  never-seen faces, such as the backs of buildings, as misses.)
- F-score at threshold ``tau``: ``2 P R / (P + R)`` with ``P`` / ``R`` the shares within
  ``tau``; Chamfer: mean of the two mean distances (metres).

A mesh fused with estimated poses lives in the estimate's frame (ORB-SLAM3: the first
camera's). :func:`pose_alignment_se3` gives the rigid transform into the GT frame from
the trajectories alone (never from the meshes, which would hide pose errors). It fits
the camera centres *and* orientations: the centres alone (Umeyama on positions, as for
the ATE) leave the roll about a straight drive's axis almost free, and on the synthetic
street that alone tilted meshes by 0.2-1 deg (native-resolution ORB-SLAM3, whose own
rotation error is 0.1-0.4 deg) and by 7-14 deg (ORB-SLAM3 at 384x112).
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


def umeyama_se3(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid ``(4, 4)`` transform ``S`` minimising ``sum |dst - S src|^2`` over ``(M, 3)``
    point pairs (Umeyama / Kabsch, no scale; reflections excluded).

    Raises ValueError when fewer than 3 pairs are given or they are all on one line.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"point sets must both be (M, 3), got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError("a rigid alignment needs at least 3 point pairs")
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    H = (dst - md).T @ (src - ms)
    U, sv, Vt = np.linalg.svd(H)
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):
        raise ValueError("the points are (nearly) collinear: the rotation about their line is undetermined")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    S = np.eye(4)
    S[:3, :3] = U @ D @ Vt
    S[:3, 3] = md - S[:3, :3] @ ms
    return S


def pose_alignment_se3(T_est: np.ndarray, T_gt: np.ndarray, arm: float, valid: np.ndarray | None = None) -> np.ndarray:
    """Rigid ``(4, 4)`` transform taking estimated camera poses onto GT ones (est frame -> GT frame).

    Least squares over, per pose, the camera centre and three points ``arm`` metres along
    the camera's x, y and z axes, i.e. over the camera frames themselves. With ``arm = 0``
    this is the positions-only Umeyama fit of the ATE; with ``arm`` about the scene's
    median depth an orientation error weighs as much as the surface displacement it
    causes there.

    Args:
        T_est, T_gt: ``(N, 4, 4)`` camera-to-world poses (``T_wc``), row i the same frame.
        arm: metres (>= 0).
        valid: ``(N,)`` bool, poses to use (default: those finite in both).
    """
    T_est = np.asarray(T_est, np.float64)
    T_gt = np.asarray(T_gt, np.float64)
    if T_est.shape != T_gt.shape or T_est.shape[1:] != (4, 4):
        raise ValueError(f"pose arrays must both be (N, 4, 4), got {T_est.shape} and {T_gt.shape}")
    if not arm >= 0:
        raise ValueError(f"arm must be >= 0 m, got {arm}")
    ok = np.all(np.isfinite(T_est.reshape(len(T_est), -1)), 1) & np.all(np.isfinite(T_gt.reshape(len(T_gt), -1)), 1)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    a, b = T_est[ok], T_gt[ok]

    def frame_points(T: np.ndarray) -> np.ndarray:
        c = T[:, :3, 3]
        return np.concatenate([c] + ([c + arm * T[:, :3, k] for k in range(3)] if arm > 0 else []))

    return umeyama_se3(frame_points(a), frame_points(b))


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
    one point per ``voxel`` cell: the first one in frame order (pixels every ``stride``).

    Streams: memory follows the number of occupied cells, not of frames.
    """
    from ..geometry import backproject

    kept: list[np.ndarray] = []
    seen = np.zeros(0, np.int64)  # sorted keys of the cells that have their point
    K_sub = np.asarray(K, np.float64).copy()
    K_sub[:2] /= stride  # pixel (stride j, stride i) of the full grid is pixel (j, i) of the sampled one
    for d, T in zip(depths, poses):
        d = np.asarray(d, np.float64)[::stride, ::stride]
        ok = np.isfinite(d) & (d > 0) & (d <= depth_max)
        p = backproject(np.where(ok, d, 0), K_sub)[ok] @ T[:3, :3].T + T[:3, 3]
        if not len(p):
            continue
        keys = _cell_keys(np.floor(p / voxel).astype(np.int64))
        _, first = np.unique(keys, return_index=True)
        first = np.sort(first)
        pos = np.searchsorted(seen, keys[first])
        new = first[(pos >= len(seen)) | (seen[np.minimum(pos, len(seen) - 1)] != keys[first])] if len(seen) else first
        kept.append(p[new])
        seen = np.union1d(seen, keys[new])
    return np.concatenate(kept) if kept else np.zeros((0, 3))


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 per ``(N, 3)`` integer cell (21 bits per axis, offset to be positive)."""
    c = cells + (1 << 20)
    if c.min(initial=0) < 0 or c.max(initial=0) >= (1 << 21):
        raise ValueError("GT points span more than 2^21 voxels along an axis")
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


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
