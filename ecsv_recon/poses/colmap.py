"""The COLMAP baseline (pycolmap 4.2, CPU): SIFT extraction, sequential matching,
incremental mapping.

- ``colmap``: left images only, one PINHOLE camera with our intrinsics (kept fixed).
  Monocular SfM has no scale: the result is only meaningful after Sim3 alignment.
- ``colmap-rig``: left and right images as a two-camera rig (``RigConfig``) whose
  right-from-left transform is our metric ``T_rl`` (kept fixed): metric scale.

COLMAP's default initialisation looks for an initial pair with little forward motion
and a large triangulation angle; under forward driving it finds none (measured: 0 frames
registered on the KITTI 06 clip), so we use ``init_max_forward_motion=1.0`` and
``init_min_tri_angle=4`` by default.

Conventions: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), ours at (0, 0),
so ``cx_colmap = cx + 0.5``. ``image.cam_from_world`` is world-to-camera; we invert it and
express every pose relative to the first registered frame. Frames COLMAP did not register
(or that are outside the largest model) get state ``NOT_REGISTERED`` and no pose.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import invert_pose
from ..progress import NullProgress, Progress
from ..sequence import StereoSequence
from .result import PoseResult, rebase_segments, segments_from_runs


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process (all threads)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _write_grey(path: Path, img: np.ndarray) -> None:
    """Write an RGB ``(H, W, 3)`` or grey ``(H, W)`` image as a grey PNG."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if not cv2.imwrite(str(path), img):
        raise InputError("cannot write a COLMAP input image", path)


def run_colmap(
    seq: StereoSequence,
    *,
    rig: bool = False,
    progress: Progress | None = None,
    work_dir: Path | None = None,
    max_num_features: int = 4096,
    overlap: int = 10,
    init_max_forward_motion: float = 1.0,
    init_min_tri_angle: float = 4.0,
    num_threads: int = -1,
    seed: int = 0,
) -> PoseResult:
    """Poses of ``seq`` with COLMAP incremental SfM.

    Args:
        rig: use both views as a stereo rig (metric); False: left images only (no scale).
        work_dir: where images, ``database.db`` and the model go (default: temp dir).
        max_num_features: SIFT features per image; overlap: sequential matching window.
        init_max_forward_motion, init_min_tri_angle: initial-pair thresholds (see module).
        num_threads: -1 = all cores.
        seed: COLMAP's random seed (runs are repeatable for a given seed).
    Returns:
        :class:`PoseResult`: ``T_wc`` ``(N, 4, 4)`` left camera-to-world relative to the
        first registered frame (metres with ``rig``, arbitrary units without), NaN rows for
        unregistered frames; timings ``export``, ``extract``, ``match``, ``map`` and
        ``total`` (wall seconds), and ``cpu`` (CPU seconds of this process, all threads).
    """
    import pycolmap

    progress = progress or NullProgress()
    n = len(seq)
    if n < 2:
        raise InputError(f"COLMAP needs at least 2 frames (the sequence has {n})", seq.root)
    name = "colmap-rig" if rig else "colmap"
    old_level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 1  # COLMAP's INFO lines would flood the terminal
    cpu0 = _cpu_seconds()
    try:
        with _work_folder(work_dir) as work:
            t = [time.perf_counter()]
            images, db_path = _export_images(seq, work, rig, progress, name)
            t.append(time.perf_counter())
            _extract(pycolmap, seq, images, db_path, rig, max_num_features, num_threads, progress, name)
            t.append(time.perf_counter())
            _match(pycolmap, db_path, overlap, num_threads, progress, name)
            t.append(time.perf_counter())
            opts = _mapper_options(pycolmap, num_threads, seed, init_max_forward_motion, init_min_tri_angle)
            models = _map(pycolmap, db_path, images, work / "sparse", opts, 2 * n if rig else n, progress, name)
            t.append(time.perf_counter())
    finally:
        pycolmap.logging.minloglevel = old_level
    timings = {"export": t[1] - t[0], "extract": t[2] - t[1], "match": t[3] - t[2], "map": t[4] - t[3],
               "total": t[4] - t[0]}
    res = _pose_result(name, rig, n, models, timings)
    res.timings["cpu"] = _cpu_seconds() - cpu0  # as before the split: the pose extraction counted too
    return res


@contextmanager
def _work_folder(work_dir: Path | None) -> Iterator[Path]:
    """``work_dir``, or a temporary folder removed on exit."""
    if work_dir is not None:
        yield Path(work_dir)
        return
    with tempfile.TemporaryDirectory(prefix="ecsv-colmap-") as tmp:
        yield Path(tmp)


def _export_images(seq: StereoSequence, work: Path, rig: bool, progress: Progress, name: str) -> tuple[Path, Path]:
    """Grey ``images/left/NNNNNN.png`` (and ``right/`` with ``rig``) of every frame; ``(images, database path)``.

    A database left by an earlier run is removed (it would mix runs).
    """
    n = len(seq)
    images = work / "images"
    for sub in ("left", "right") if rig else ("left",):
        (images / sub).mkdir(parents=True, exist_ok=True)
    db_path = work / "database.db"
    if db_path.exists():
        db_path.unlink()  # a stale database would mix runs
    progress.start(f"{name}: writing images", n)
    for i in range(n):
        fr = seq.frame(i)
        _write_grey(images / "left" / f"{i:06d}.png", fr.left)
        if rig:
            _write_grey(images / "right" / f"{i:06d}.png", fr.right)
        progress.advance(1)
    progress.end()
    return images, db_path


def _extract(pycolmap, seq: StereoSequence, images: Path, db_path: Path, rig: bool, max_num_features: int,
             num_threads: int, progress: Progress, name: str) -> None:
    """SIFT features of the exported images into the database, with our PINHOLE intrinsics.

    COLMAP's pixel centres are at +0.5 of ours, hence ``cx + 0.5``, ``cy + 0.5``. With
    ``rig``, one camera per folder, then declared a rig (:func:`_apply_rig`).
    """
    n = len(seq)
    K = seq.rig.K_left
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = int(max_num_features)
    extraction.num_threads = int(num_threads)
    progress.start(f"{name}: SIFT extraction", None)
    names = [f"left/{i:06d}.png" for i in range(n)]
    if rig:
        names += [f"right/{i:06d}.png" for i in range(n)]
    pycolmap.extract_features(
        db_path, images, image_names=names,
        camera_mode=pycolmap.CameraMode.PER_FOLDER if rig else pycolmap.CameraMode.SINGLE,
        reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu,
    )
    if rig:
        _apply_rig(pycolmap, db_path, seq)
    progress.end()


def _match(pycolmap, db_path: Path, overlap: int, num_threads: int, progress: Progress, name: str) -> None:
    """Sequential matching of each image with the next ``overlap`` ones (no loop detection)."""
    progress.start(f"{name}: sequential matching", None)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = int(num_threads)
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = int(overlap)
    pairing.loop_detection = False
    pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing,
                              device=pycolmap.Device.cpu)
    progress.end()


def _mapper_options(pycolmap, num_threads: int, seed: int, init_max_forward_motion: float,
                    init_min_tri_angle: float):
    """Incremental mapping options: intrinsics and rig kept fixed, initial-pair thresholds (see module)."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(num_threads)
    opts.random_seed = int(seed)
    opts.mapper.random_seed = int(seed)
    opts.mapper.init_max_forward_motion = float(init_max_forward_motion)
    opts.mapper.init_min_tri_angle = float(init_min_tri_angle)
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.ba_refine_sensor_from_rig = False
    opts.min_model_size = 3
    return opts


def _map(pycolmap, db_path: Path, images: Path, out: Path, opts, total_images: int, progress: Progress,
         name: str) -> dict:
    """Incremental mapping into ``out``: COLMAP's models (index -> ``Reconstruction``)."""
    out.mkdir(exist_ok=True)
    progress.start(f"{name}: incremental mapping", total_images)
    models = pycolmap.incremental_mapping(db_path, images, out, options=opts,
                                          next_image_callback=lambda: progress.advance(1))
    progress.end()
    return models


def _poses_from_models(models: dict, n: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``T_wc`` ``(n, 4, 4)`` (NaN if unregistered), ``valid`` ``(n,)`` and notes from the largest model.

    Frame ``i`` is image ``left/NNNNNN.png``; ``cam_from_world`` is world-to-camera, inverted here.
    """
    T_wc = np.full((n, 4, 4), np.nan)
    valid = np.zeros(n, dtype=bool)
    notes: list[str] = []
    if not models:
        return T_wc, valid, notes
    best = max(models.values(), key=lambda m: m.num_reg_images())
    if len(models) > 1:
        sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
        notes.append(f"COLMAP built {len(models)} models (registered images {sizes}); "
                     "only the largest is used")
    for image in best.images.values():
        if not image.name.startswith("left/") or not image.has_pose:
            continue
        i = int(Path(image.name).stem)
        T_cw = np.eye(4)
        T_cw[:3, :] = image.cam_from_world().matrix()
        T_wc[i] = invert_pose(T_cw)
        valid[i] = True
    return T_wc, valid, notes


def _pose_result(name: str, rig: bool, n: int, models: dict, timings: dict) -> PoseResult:
    """The :class:`PoseResult` of the largest model: one segment, relative to its first registered frame."""
    T_wc, valid, notes = _poses_from_models(models, n)
    states = ["OK" if v else "NOT_REGISTERED" for v in valid]
    segments = segments_from_runs(valid, np.zeros(n, dtype=bool))
    segments = [(segments[0][0], segments[-1][1])] if segments else []  # one model = one frame
    T_out = rebase_segments(T_wc, valid, segments)
    if rig:
        notes.insert(0, "metric scale from the fixed stereo rig; poses relative to the first registered frame")
    else:
        notes.insert(0, "monocular COLMAP: scale-free (arbitrary units); evaluate with Sim3 alignment")
    if not valid.any():
        notes.append("COLMAP registered no frame: 0 frames posed")
    return PoseResult(name, T_out, valid, states, segments, timings, notes)


def _apply_rig(pycolmap, db_path: Path, seq: StereoSequence) -> None:
    """Declare the left/right cameras a rig with our metric ``T_rl`` (right from left)."""
    left = pycolmap.RigConfigCamera()
    left.ref_sensor = True
    left.image_prefix = "left/"
    right = pycolmap.RigConfigCamera()
    right.image_prefix = "right/"
    right.cam_from_rig = pycolmap.Rigid3d(np.asarray(seq.rig.T_rl[:3, :], dtype=np.float64))
    config = pycolmap.RigConfig()
    config.cameras = [left, right]
    with pycolmap.Database.open(db_path) as db:
        pycolmap.apply_rig_config([config], db)
