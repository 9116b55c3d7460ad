"""Speed of the trajectory evaluator: evaluate() at several lengths, and our vectorised
KITTI segment errors against a literal transcription of the devkit loop (the baseline,
run in the same process). Prints seconds and ratios; numbers vary with machine load.

    .venv/bin/python benchmarks/traj_eval_speed.py
"""

from __future__ import annotations

import time

import numpy as np

from ecsv_recon.traj.evaluate import evaluate
from ecsv_recon.traj.io import Trajectory
from ecsv_recon.traj.kitti import KITTI_LENGTHS_M, segment_errors
from ecsv_recon.traj.synthetic import drive_trajectory


def devkit_loop(T_gt: np.ndarray, T_est: np.ndarray, lengths, step: int) -> list:
    """calcSequenceErrors of the KITTI devkit, line by line (the baseline)."""
    dist = [0.0]
    for i in range(1, len(T_gt)):
        dist.append(dist[-1] + float(np.linalg.norm(T_gt[i, :3, 3] - T_gt[i - 1, :3, 3])))
    out = []
    for first in range(0, len(T_gt), step):
        for L in lengths:
            last = next((i for i in range(first, len(T_gt)) if dist[i] > dist[first] + L), -1)
            if last == -1:
                continue
            E = np.linalg.inv(np.linalg.inv(T_est[first]) @ T_est[last]) @ (np.linalg.inv(T_gt[first]) @ T_gt[last])
            d = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
            out.append((first, L, np.linalg.norm(E[:3, 3]) / L, np.arccos(max(min(d, 1.0), -1.0)) / L))
    return out


def noisy(gt: Trajectory, seed: int = 0) -> Trajectory:
    est = Trajectory(gt.timestamps, gt.T_wc.copy())
    rng = np.random.default_rng(seed)
    est.T_wc[:, :3, 3] += np.cumsum(rng.normal(0, 0.01, (len(gt), 3)), axis=0)
    from scipy.spatial.transform import Rotation

    est.T_wc[:, :3, :3] = est.T_wc[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.002, (len(gt), 3))).as_matrix()
    return est


def main() -> None:
    print("evaluate() (se3, RPE 1 frame, KITTI + short segments):")
    for n, length in ((51, 60.0), (300, 350.0), (4541, 3700.0)):  # KITTI 06 clip, paper clip, KITTI 00 size
        gt = drive_trajectory(n=n, length_m=length, curvature=0.004, seed=1)
        est = noisy(gt)
        t0 = time.perf_counter()
        r = evaluate(est, gt)
        dt = time.perf_counter() - t0
        print(f"  {n:5d} poses, {length:6.0f} m: {dt:6.3f} s  (ATE {r.ape_trans_m.rmse:.3f} m, "
              f"KITTI segments {r.kitti.n_segments}, short {r.kitti_short.n_segments})")
    gt = drive_trajectory(n=4541, length_m=3700.0, curvature=0.004, seed=1)
    est = noisy(gt)
    t0 = time.perf_counter()
    ours = segment_errors(gt.T_wc, est.T_wc, KITTI_LENGTHS_M, 10)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = devkit_loop(gt.T_wc, est.T_wc, KITTI_LENGTHS_M, 10)
    t_ref = time.perf_counter() - t0
    diff = np.abs(np.array([o[2:] for o in ours]) - np.array([r[2:] for r in ref])).max()
    from evo.core import metrics

    from ecsv_recon.traj.evaluate import _angles_deg, to_evo

    g_ev, e_ev = to_evo(gt), to_evo(est)
    t0 = time.perf_counter()
    ape = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape.process_data((g_ev, e_ev))
    t_evo = time.perf_counter() - t0
    t0 = time.perf_counter()
    ang = _angles_deg(np.einsum("nji,njk->nik", est.T_wc[:, :3, :3], gt.T_wc[:, :3, :3]))
    t_bat = time.perf_counter() - t0
    print(f"APE rotation angles on 4541 poses: evo per pose {t_evo:.3f} s, batched {t_bat:.4f} s, "
          f"ratio {t_evo / t_bat:.0f}x, max |diff| {np.abs(ang - ape.error).max():.2e} deg")
    print(f"KITTI segments on 4541 poses: ours {t_ours:.3f} s, literal devkit loop {t_ref:.3f} s, "
          f"ratio {t_ref / t_ours:.1f}x, {len(ours)} segments, max |diff| {diff:.2e}")


if __name__ == "__main__":
    main()
