"""Do a trajectory file's poses agree with the images? The stereo rig says.

A pose file from another tool can hold world-to-camera matrices, OpenGL camera axes (x right,
y up, z backward) or translations in other units (millimetres, a monocular tracker's
arbitrary scale). Read as the project's camera-to-world metres (:mod:`ecsv_recon.geometry`),
such poses move the camera the wrong way, and TTT's temporal loss and the fusion quietly turn
to mush. The rectified stereo pair of a frame gives metric 3D points (ORB features matched
along the rows, ``Z = f B / d``); the same features found in a later frame must land where the
relative pose puts them. :func:`pose_image_agreement` scores each reading of the file
(:data:`READINGS`) by the median reprojection error over a few frame pairs, with the
translation scaled by each factor of :data:`SCALES`, and :func:`pose_file_verdict` names the
reading and scale that fit when the file's own does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import project, relative_pose
from ..io.images import to_gray
from ..sequence import StereoSequence

READINGS = ("camera-to-world", "world-to-camera", "camera-to-world in OpenGL axes", "world-to-camera in OpenGL axes")
"""What a file's 4x4 matrices may mean; the first is the project's convention."""
_GL_AXES = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenGL camera axes (x right, y up, z backward) to OpenCV's (x right, y down, z forward): its own inverse."""
SCALES = 10.0 ** np.linspace(-3.0, 3.0, 241)
"""Factors tried on the file's translations (6 % apart, 1/1000 to 1000)."""
AGREE_SHARE = 0.004
"""A median reprojection error below this share of the image diagonal (at least
:data:`AGREE_MIN_PX`) agrees with the images: 2.6 px at 613x185, 5.1 px at 1226x370, where
true poses score 1-3 px."""
AGREE_MIN_PX = 2.0
MARGIN = 1.5
"""Another reading (or scale) must fit this many times better than the file's own to be named."""
TIE = 1.25
"""Readings whose errors lie within this factor of the best are named together."""
SCALE_TOL = 1.25
"""A best translation factor within this of 1 is taken as metres."""
SCALE_OFF = 1.5
SCALE_GAIN = 1.2
"""A file whose own reading fits best at a factor beyond :data:`SCALE_OFF` (or below its
inverse), at an error this many times lower than at 1, is refused too: on a slow camera a
translation twice too long moves the points by little, but the factor shows it."""
SCALE_FLAT = 1.05
"""Of the factors whose error lies within this of the least, the one nearest 1 is the best (a
camera that only turns fits every factor alike)."""
MIN_POINTS = 40
"""Fewer matched points than this over all pairs: no verdict."""
MIN_PAIR_POINTS = 15
MIN_MOTION_PX = 2.0
"""Median feature motion (pixels) a pair needs: a still camera cannot tell the readings apart."""
PAIR_OFFSETS = (1, 2, 3, 4, 5, 6, 8, 10)
"""Frames from a pair's first view to its second, tried in turn until the features have moved
:data:`TARGET_MOTION_SHARE` of the image diagonal (the more they move, the better a wrong
reading or scale shows) or are lost; the second view must be posed."""
TARGET_MOTION_SHARE = 0.02
MAX_PAIRS = 8
MAX_POINTS = 3000
"""Points scored at most (taken evenly from all pairs)."""


@dataclass(frozen=True)
class PoseAgreement:
    """Median reprojection error (source pixels) of each reading of a pose file.

    ``error_px[r]``: reading ``r`` at the file's own scale; ``best_px[r]`` and ``best_scale[r]``:
    at the translation factor of :data:`SCALES` that fits best. ``points`` over ``pairs``;
    ``agree_px``: the error below which poses agree at this image size (:data:`AGREE_SHARE`)."""

    error_px: dict[str, float]
    best_px: dict[str, float]
    best_scale: dict[str, float]
    points: int
    pairs: int
    agree_px: float


def reread(T: np.ndarray, reading: str) -> np.ndarray:
    """``(N, 4, 4)`` matrices read from a file, taken as ``reading`` (one of :data:`READINGS`),
    turned into the project's camera-to-world poses (OpenCV camera axes)."""
    if reading not in READINGS:
        raise ValueError(f"reading must be one of {READINGS}, not {reading!r}")
    out = np.linalg.inv(T) if reading.startswith("world-to-camera") else np.array(T, np.float64)
    return out @ _GL_AXES if "OpenGL" in reading else out


def _stereo_points(left: np.ndarray, right: np.ndarray, K: np.ndarray, baseline: float, orb: cv2.ORB
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Left-camera points ``(M, 3)`` (metres) of ORB features matched along the rows of a
    rectified pair, and their descriptors ``(M, 32)``."""
    kl, dl = orb.detectAndCompute(left, None)
    kr, dr = orb.detectAndCompute(right, None)
    if dl is None or dr is None:
        return np.zeros((0, 3)), np.zeros((0, 32), np.uint8)
    m = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
    pl = np.array([kl[x.queryIdx].pt for x in m]).reshape(-1, 2)
    pr = np.array([kr[x.trainIdx].pt for x in m]).reshape(-1, 2)
    d = pl[:, 0] - pr[:, 0]
    keep = (np.abs(pl[:, 1] - pr[:, 1]) <= 1.0) & (d > 0.5) & (np.array([x.distance for x in m]) < 64)
    pl, d = pl[keep], d[keep]
    z = K[0, 0] * baseline / d
    pts = np.stack([(pl[:, 0] - K[0, 2]) * z / K[0, 0], (pl[:, 1] - K[1, 2]) * z / K[1, 1], z], 1)
    return pts, dl[np.array([x.queryIdx for x in m], int)[keep]]


def _tracked(desc: np.ndarray, grey: np.ndarray, orb: cv2.ORB) -> tuple[np.ndarray, np.ndarray]:
    """Indices into ``desc`` of the features found again in ``grey`` (Lowe's ratio 0.8) and
    their pixels there ``(M, 2)``."""
    kp, d = orb.detectAndCompute(grey, None)
    if d is None or len(desc) == 0 or len(kp) < 2:
        return np.zeros(0, int), np.zeros((0, 2))
    pairs = [m for m in cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc, d, k=2) if len(m) == 2]
    good = [a for a, b in pairs if a.distance < 0.8 * b.distance]
    return np.array([a.queryIdx for a in good], int), np.array([kp[a.trainIdx].pt for a in good]).reshape(-1, 2)


def _pair_points(seq: StereoSequence, posed: np.ndarray) -> tuple[list[tuple[int, int]], list[np.ndarray], list[np.ndarray]]:
    """Up to :data:`MAX_PAIRS` frame pairs ``(i, j)`` spread over the posed frames ``posed``
    (sorted indices), each with the stereo points of ``i`` ``(M, 3)`` found again in ``j`` and
    their pixels there ``(M, 2)``: ``j`` the nearest of :data:`PAIR_OFFSETS` where they moved
    enough, else the farthest where at least half of those the nearest view found are found
    still; a first view whose features did not move or are lost at once is left out."""
    K = seq.rig.K_left
    orb = cv2.ORB_create(nfeatures=2000, fastThreshold=10)
    is_posed = set(posed.tolist())
    firsts = [i for i in posed if any(i + o in is_posed for o in PAIR_OFFSETS)]
    picks = np.unique(np.linspace(0, len(firsts) - 1, min(MAX_PAIRS, len(firsts))).round().astype(int)) if firsts else []
    target = TARGET_MOTION_SHARE * float(np.hypot(seq.rig.width, seq.rig.height))
    pairs, points, pixels = [], [], []
    for i in (int(firsts[k]) for k in picks):
        fi = seq.frame(i)
        pts, desc = _stereo_points(to_gray(fi.left), to_gray(fi.right), K, seq.rig.baseline, orb)
        found, first_count = None, None
        for j in (i + o for o in PAIR_OFFSETS if i + o in is_posed):
            idx, uv = _tracked(desc, to_gray(seq.frame(j).left), orb)
            first_count = first_count or len(idx)
            if len(idx) < max(MIN_PAIR_POINTS, first_count / 2):
                break  # most are lost: farther views find fewer still
            motion = float(np.median(np.linalg.norm(uv - project(pts[idx], K)[0], axis=1)))
            if motion >= MIN_MOTION_PX:
                found = (j, pts[idx], uv)
            if motion >= target:
                break
        if found is not None:
            pairs.append((i, found[0]))
            points.append(found[1])
            pixels.append(found[2])
    return pairs, points, pixels


def pose_image_agreement(seq: StereoSequence, T_file: np.ndarray, T_rect_raw: np.ndarray | None = None
                         ) -> PoseAgreement | None:
    """Score every reading of the matrices ``T_file`` ``(N, 4, 4)`` (one per frame of ``seq``,
    NaN where none) against the frames of ``seq`` (rectified; ``T_rect_raw``: the file's
    camera to the rectified one, for a rig rectified on the fly). None when the clip cannot
    tell (too few posed frames, features or motion)."""
    posed = np.flatnonzero(np.isfinite(np.asarray(T_file).reshape(len(T_file), -1)).all(1))
    if len(posed) < 2:
        return None
    pairs, X, obs = _pair_points(seq, posed)
    if sum(len(x) for x in X) < MIN_POINTS:
        return None
    pair_of = np.concatenate([np.full(len(x), k) for k, x in enumerate(X)])
    X, obs = np.concatenate(X), np.concatenate(obs)
    if len(X) > MAX_POINTS:  # evenly over the pairs' points: the scale search holds (scales x points x 3)
        keep = np.linspace(0, len(X) - 1, MAX_POINTS).round().astype(int)
        X, obs, pair_of = X[keep], obs[keep], pair_of[keep]
    K = seq.rig.K_left
    fix = np.eye(4) if T_rect_raw is None else np.linalg.inv(T_rect_raw)
    unit = int(np.argmin(np.abs(np.log(SCALES))))
    error, best, scale = {}, {}, {}
    for reading in READINGS:
        T = dict(zip(posed.tolist(), reread(np.asarray(T_file, np.float64)[posed], reading) @ fix))
        rel = np.stack([relative_pose(T[j], T[i]) for i, j in pairs])[pair_of]  # (P, 4, 4): T_ji per point
        rotated = np.einsum("pab,pb->pa", rel[:, :3, :3], X)
        uv, z = project(rotated[None] + SCALES[:, None, None] * rel[None, :, :3, 3], K)  # (S, P, 2), (S, P)
        err = np.linalg.norm(uv - obs[None], axis=-1)
        med = np.median(np.where((z > 1e-6) & np.isfinite(err), err, 1e6), axis=1)
        near_best = np.flatnonzero(med <= SCALE_FLAT * med.min())
        k = int(near_best[np.argmin(np.abs(np.log(SCALES[near_best])))])
        error[reading], best[reading], scale[reading] = float(med[unit]), float(med[k]), float(SCALES[k])
    diagonal = float(np.hypot(seq.rig.width, seq.rig.height))
    return PoseAgreement(error, best, scale, len(X), len(pairs), max(AGREE_MIN_PX, AGREE_SHARE * diagonal))


def pose_file_verdict(agreement: PoseAgreement | None) -> tuple[str, bool] | None:
    """``(message, refuse)`` when the file's poses, as the project reads them, disagree with the
    images (:func:`pose_image_agreement`): ``refuse`` when another reading or scale fits (the
    message names it; readings the motion cannot tell apart, within :data:`TIE`, together),
    not when none does (a moving scene could be the cause). None when they agree or the clip
    cannot tell."""
    if agreement is None:
        return None
    own, agree = agreement.error_px[READINGS[0]], agreement.agree_px
    best = min(agreement.best_px.values())
    own_scale, own_best = agreement.best_scale[READINGS[0]], agreement.best_px[READINGS[0]]
    scaled = not 1 / SCALE_OFF <= own_scale <= SCALE_OFF and own >= SCALE_GAIN * own_best and own_best <= agree
    if (own <= agree or own <= MARGIN * best) and not scaled:
        return None
    shown = f"{own:.1f} px" if own < 1e4 else "above 10000 px: most points land behind the camera"
    pairs = f"{agreement.pairs} frame pair{'s' if agreement.pairs != 1 else ''}"
    head = f"its poses disagree with the images (median reprojection error {shown}, {agreement.points} stereo points in {pairs})"
    if best > agree and not scaled:
        return (f"{head}, read any way (at best {best:.1f} px, where {agree:.1f} px agree at this size): are they "
                "this clip's, of its left camera?", False)
    fits = [r for r in READINGS if agreement.best_px[r] <= TIE * best] if not scaled or own > MARGIN * best else [READINGS[0]]
    scale = agreement.best_scale[fits[0]]
    how, must = [], []
    if fits[0] != READINGS[0]:
        how.append("as " + " or ".join(fits))
        must.append("camera-to-world matrices in OpenCV camera axes (x right, y down, z forward)")
    if fits[0] == READINGS[0] or not 1 / SCALE_TOL <= scale <= SCALE_TOL:
        how.append(f"with their translations times {scale:.3g}")
        must.append("translations in metres (not other units or a monocular tracker's scale), or the rig's "
                    "baseline is off")
    return f"{head}; {' and '.join(how)} they agree ({best:.1f} px): the file must hold {' and '.join(must)}", True
