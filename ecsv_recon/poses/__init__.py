"""Camera poses of a stereo sequence: ORB-SLAM3 stereo (metric, fast) and the COLMAP
baselines (``colmap``: mono, scale-free; ``colmap-rig``: stereo rig, metric).

All backends return a :class:`PoseResult` with ``T_wc`` of the left camera
(camera-to-world, metres; see :mod:`ecsv_recon.geometry`) relative to the first posed
frame, NaN rows for frames without a trusted pose, and per-frame states.

    from pathlib import Path
    from ecsv_recon.io.readers import open_sequence
    from ecsv_recon.poses import estimate_poses, write_pose_result
    seq = open_sequence("clip")
    res = estimate_poses(seq, "orbslam3")
    write_pose_result(res, Path("run"), seq.timestamps)
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
from ..progress import Progress
from ..sequence import StereoSequence
from .result import PoseResult, load_pose_result, write_pose_result

BACKENDS = ("orbslam3", "colmap", "colmap-rig")

__all__ = ["BACKENDS", "PoseResult", "estimate_poses", "write_pose_result", "load_pose_result"]


def estimate_poses(
    seq: StereoSequence,
    backend: str = "orbslam3",
    *,
    vocab: Path | None = None,
    progress: Progress | None = None,
    work_dir: Path | None = None,
    **backend_options,
) -> PoseResult:
    """Estimate per-frame left-camera poses of ``seq`` with ``backend``.

    Args:
        backend: ``orbslam3`` (default), ``colmap`` or ``colmap-rig``.
        vocab: ORB vocabulary for ``orbslam3`` (DBoW2 text, optionally ``.gz``); default:
            the one shipped in the package.
        progress: receives stage progress (library code never prints).
        work_dir: scratch folder for the backend (settings, logs, COLMAP database and
            images); default: a temporary folder removed afterwards.
        backend_options: passed to :func:`.orbslam3.run_orbslam3` or
            :func:`.colmap.run_colmap` (e.g. ``n_features=``, ``max_num_features=``).
    Raises:
        ConfigError: unknown backend or option.
        UserError: input the backend cannot use (no frames, unrectified rig).
        RuntimeError: the backend crashed (with its log tail).
    """
    if backend == "orbslam3":
        from .orbslam3 import run_orbslam3

        try:
            return run_orbslam3(seq, vocab=vocab, progress=progress, work_dir=work_dir, **backend_options)
        except TypeError as exc:
            if "unexpected keyword" in str(exc):
                raise ConfigError(f"orbslam3: {exc}") from None
            raise
    if backend in ("colmap", "colmap-rig"):
        from .colmap import run_colmap

        if vocab is not None:
            raise ConfigError(f"the vocab option applies to the orbslam3 backend only, not {backend}")
        try:
            return run_colmap(seq, rig=backend == "colmap-rig", progress=progress, work_dir=work_dir,
                              **backend_options)
        except TypeError as exc:
            if "unexpected keyword" in str(exc):
                raise ConfigError(f"{backend}: {exc}") from None
            raise
    raise ConfigError(f"unknown pose backend '{backend}' (choose from {', '.join(BACKENDS)})")
