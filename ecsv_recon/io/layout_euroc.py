"""The ``euroc`` layout: EuRoC ASL ``mav0/cam0 mav0/cam1`` (``data.csv``, ``sensor.yaml``).

Unrectified, so rectified on the fly (:mod:`.rectify`): the sequence's rig is the
rectified one. Frames: ``T_BS`` of a ``sensor.yaml`` is body-from-sensor (camera); the
ground truth ``state_groundtruth_estimate0`` is world-from-body (IMU), interpolated to
the cam0 timestamps and re-expressed as world-from-rectified-left.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from ..errors import InputError
from ..geometry import invert_pose
from ..rig import StereoRig
from ..sequence import ImagePairSource, StereoSequence
from .layout_common import first_frame_size
from .rectify import attach_rectification
from .text import read_text


def load_euroc_yaml(path: Path) -> dict:
    """A ``sensor.yaml`` as a mapping (its ``%YAML`` directive lines dropped)."""
    if not path.is_file():
        raise InputError("sensor file not found", path)
    text = "\n".join(l for l in read_text(path, "sensor file").splitlines() if not l.startswith("%"))
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML ({str(exc).splitlines()[0]})", path) from None
    if not isinstance(data, dict):
        raise InputError("sensor file must be a YAML mapping", path)
    return data


def euroc_frames(cam_dir: Path) -> tuple[list[Path], np.ndarray]:
    """Image paths and ``(N,)`` int64 timestamps (ns, as EuRoC stores them) listed in a camera
    folder's ``data.csv``."""
    csv = cam_dir / "data.csv"
    if not csv.is_file():
        raise InputError("frame list not found", csv)
    stamps, paths = [], []
    for lineno, line in enumerate(read_text(csv, "frame list").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        try:
            stamps.append(int(parts[0]))
            paths.append(cam_dir / "data" / parts[1])
        except (ValueError, IndexError):
            raise InputError(f"line {lineno}: expected 'timestamp_ns,filename'", csv) from None
    if not paths:
        raise InputError("no frames listed", csv)
    return paths, np.asarray(stamps, dtype=np.int64)


STEREO_SYNC_NS = 100_000
"""cam0 and cam1 stamps this close (0.1 ms) are one exposure: EuRoC's cameras are triggered
together, so a pair's stamps are equal. Pairs further apart (a rig synchronised in software)
are still paired up to :data:`STEREO_PAIR_MAX_NS`, with a note."""
STEREO_PAIR_MAX_NS = 5_000_000
"""The most two stamps of a pair may differ (5 ms, and at most a quarter of the frame interval,
so a lost frame's neighbour is never taken for its partner)."""


def pair_by_timestamp(t0: np.ndarray, t1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i0, i1)`` of the cam0 / cam1 rows whose ns timestamps ``t0``, ``t1`` (each
    increasing) are nearest each other, within :data:`STEREO_PAIR_MAX_NS` and a quarter of
    cam0's median frame interval, in cam0's order."""
    j = np.clip(np.searchsorted(t1, t0), 1, max(1, len(t1) - 1))
    cand = np.stack([j - 1, np.minimum(j, len(t1) - 1)])  # the cam1 rows either side
    best = cand[np.argmin(np.abs(t1[cand] - t0[None]), axis=0), np.arange(len(t0))]
    limit = min(STEREO_PAIR_MAX_NS, np.median(np.diff(t0)) / 4) if len(t0) > 1 else STEREO_PAIR_MAX_NS
    ok = np.abs(t1[best] - t0) <= max(limit, STEREO_SYNC_NS)
    ok[1:] &= best[1:] != best[:-1]  # one to one
    return np.flatnonzero(ok), best[ok]


def euroc_camera(cam_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int], list[Path], np.ndarray]:
    """K (3, 3), dist, T_BS (4, 4) body-from-camera, size (w, h), image paths, timestamps (s) of one camera folder."""
    sensor = cam_dir / "sensor.yaml"
    data = load_euroc_yaml(sensor)
    try:
        fu, fv, cu, cv = (float(x) for x in data["intrinsics"])
        dist = np.asarray(data.get("distortion_coefficients", []), dtype=np.float64)
        T_bs = np.asarray(data["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
        size = tuple(int(x) for x in data["resolution"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"malformed sensor file ({type(exc).__name__}: {exc})", sensor) from None
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]])
    paths, stamps = euroc_frames(cam_dir)
    return K, dist, T_bs, size, paths, stamps


def open_euroc(root: Path) -> StereoSequence:
    """A EuRoC sequence (``root/mav0`` or ``root`` holding ``cam0/ cam1/``), rectified on the fly."""
    base = root / "mav0" if (root / "mav0").is_dir() else root
    K0, d0, T_b0, size0, p0, t0 = euroc_camera(base / "cam0")
    K1, d1, T_b1, size1, p1, t1 = euroc_camera(base / "cam1")
    if size0 != size1:
        raise InputError("cam0 and cam1 resolutions differ", base / "cam1" / "sensor.yaml")
    for name, ts in (("cam0", t0), ("cam1", t1)):
        if np.any(np.diff(ts) <= 0):
            k = int(np.flatnonzero(np.diff(ts) <= 0)[0]) + 1
            raise InputError(f"timestamps must increase (row {k + 1}: {ts[k]} after {ts[k - 1]})",
                             base / name / "data.csv")
    i0, i1 = pair_by_timestamp(t0, t1)
    if len(i0) == 0:
        raise InputError("no cam0 and cam1 timestamps agree (within 5 ms): these are not stereo pairs",
                         base / "cam1" / "data.csv")
    notes = []
    offset = np.abs(t1[i1] - t0[i0])
    if offset.max() > STEREO_SYNC_NS:
        notes.append(f"{int((offset > STEREO_SYNC_NS).sum())} stereo pairs have stamps up to "
                     f"{offset.max() / 1e6:.2f} ms apart: the cameras are not triggered together")
    if len(i0) < max(len(t0), len(t1)):
        lone = np.setdiff1d(t0, t0[i0])[:1].tolist() or np.setdiff1d(t1, t1[i1])[:1].tolist()
        notes.append(f"{len(t0) - len(i0)} cam0 and {len(t1) - len(i1)} cam1 frames have no partner at their "
                     f"timestamp (first: {lone[0]} ns) and are left out; {len(i0)} pairs remain")
    p0, p1, t0 = [p0[i] for i in i0], [p1[i] for i in i1], t0[i0]
    size = first_frame_size(ImagePairSource(p0, p1))
    if size != size0:
        raise InputError(f"resolution {size0[0]}x{size0[1]} differs from the frames' {size[0]}x{size[1]} "
                         f"({p0[0].name})", base / "cam0" / "sensor.yaml")
    T_rl = invert_pose(T_b1) @ T_b0  # cam1-from-cam0
    raw = StereoRig(K0, K1, size0[0], size0[1], T_rl, d0, d1, rectified=False)
    raw.validate(base / "cam1" / "sensor.yaml")
    gt_csv = base / "state_groundtruth_estimate0" / "data.csv"
    gt = interpolate_euroc_gt(gt_csv, t0) @ T_b0 if gt_csv.is_file() else None  # world-from-raw-cam0
    # absolute seconds as float64 (to ~0.2 us at EuRoC's epoch); matching is done on the ns integers
    seq = StereoSequence(root, "euroc", raw, ImagePairSource(p0, p1), t0 * 1e-9, gt, notes=notes)
    attach_rectification(seq, base / "cam1" / "sensor.yaml")  # moves the GT into the rectified camera
    if gt is not None and np.isnan(seq.gt_poses).any():
        seq.notes.append("ground truth does not cover every frame: those poses are NaN")
    return seq


def interpolate_euroc_gt(path: Path, times_ns: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` world-from-body poses at ``times_ns`` (int64 ns), linear/slerp interpolated; NaN outside."""
    from scipy.spatial.transform import Rotation, Slerp

    try:
        data = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    except ValueError:
        raise InputError("ground-truth rows are not numeric", path) from None
    if data.shape[1] < 8 or len(data) < 2:
        raise InputError("expected rows 'timestamp, px, py, pz, qw, qx, qy, qz, ...'", path)
    tg = (data[:, 0] - float(times_ns[0])) * 1e-9  # seconds from the first frame (the csv's ns read as float: ~0.2 us)
    times = (times_ns - times_ns[0]) * 1e-9
    rot = Rotation.from_quat(data[:, [5, 6, 7, 4]])  # scipy wants x, y, z, w
    inside = (times >= tg[0]) & (times <= tg[-1])
    out = np.full((len(times), 4, 4), np.nan)
    if inside.any():
        slerp = Slerp(tg, rot)
        ti = times[inside]
        T = np.tile(np.eye(4), (len(ti), 1, 1))
        T[:, :3, :3] = slerp(ti).as_matrix()
        for k in range(3):
            T[:, k, 3] = np.interp(ti, tg, data[:, 1 + k])
        out[inside] = T
    return out
