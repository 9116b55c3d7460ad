"""Sanity checks of a stereo pair that calibration files cannot tell: swapped views and
pairs that claim to be rectified but are not (vertical epipolar error)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError
from ..sequence import StereoSequence
from .images import to_gray


@dataclass(frozen=True)
class PairCheck:
    """Statistics of ORB matches between the left and right image of one frame.

    ``median_dy``: median |y_left - y_right| in pixels (0 for a rectified pair);
    ``share_negative``: share of matches with x_left < x_right (near 0 for a correct pair);
    ``median_dx``: median x_left - x_right of the row-consistent matches (a disparity, > 0).
    """

    matches: int
    median_dy: float
    share_negative: float
    median_dx: float = float("nan")


def check_pair(left: np.ndarray, right: np.ndarray, max_features: int = 2000) -> PairCheck:
    """Match ORB features between ``left`` and ``right`` (mutual best + ratio test)."""
    orb = cv2.ORB_create(max_features)
    kl, dl = orb.detectAndCompute(to_gray(left), None)
    kr, dr = orb.detectAndCompute(to_gray(right), None)
    if dl is None or dr is None or len(kl) < 10 or len(kr) < 10:
        return PairCheck(0, float("nan"), float("nan"))
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    good = []
    for pair in matcher.knnMatch(dl, dr, k=2):
        if len(pair) == 2 and pair[0].distance < 0.75 * pair[1].distance:
            good.append(pair[0])
    if len(good) < 10:
        return PairCheck(len(good), float("nan"), float("nan"))
    pl = np.array([kl[m.queryIdx].pt for m in good])
    pr = np.array([kr[m.trainIdx].pt for m in good])
    dy = np.abs(pl[:, 1] - pr[:, 1])
    # Judge left/right order on matches that are row-consistent (ignores outliers).
    rowish = dy < max(2.0, float(np.median(dy)) * 2)
    dx = pl[rowish, 0] - pr[rowish, 0]
    share_neg = float(np.mean(dx < -0.5)) if dx.size else float("nan")
    return PairCheck(len(good), float(np.median(dy)), share_neg, float(np.median(dx)) if dx.size else float("nan"))


SWAPPED_MIN_SHIFT_PX = 1.0
"""Views count as swapped when most matches have a negative disparity and their median is
below minus this: a scene of distant features, whose disparities are noise around 0, is not."""


def validate_stereo_order(seq: StereoSequence, frames: int = 3, max_dy: float = 1.5,
                          vertical_fatal: bool = True) -> list[str]:
    """Check a few frames of a rectified sequence (rectified on the fly or as given); return
    warnings, raise on a clear fault.

    Raises:
        InputError: the views look swapped, or (``vertical_fatal``; else a warning) the
            rectified pair has a vertical epipolar error above ``max_dy`` pixels.
    """
    warnings: list[str] = []
    if not seq.rig.rectified:
        return warnings
    n = len(seq)
    picks = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(frames, n))})
    checks = []
    for i in picks:
        frame = seq.frame(i)
        c = check_pair(frame.left, frame.right)
        if c.matches >= 30:
            checks.append(c)
    if not checks:
        warnings.append("too few features to check the stereo pair's order and rectification")
        return warnings
    dy = float(np.median([c.median_dy for c in checks]))
    neg = float(np.median([c.share_negative for c in checks]))
    shift = float(np.median([c.median_dx for c in checks]))
    where = seq.source.describe(picks[0])
    if neg > 0.5 and shift < -SWAPPED_MIN_SHIFT_PX:
        raise InputError(
            f"{neg:.0%} of matched features lie further right in the left image than in the right: "
            "left and right views look swapped",
            where,
        )
    if dy > max_dy:
        if seq.rectification is not None:
            message = (f"rectified with the calibration (rectified: false), matched features still differ by "
                       f"{dy:.1f} px vertically: the calibration does not describe these views")
        else:
            message = (f"the pair is declared rectified but matched features differ by {dy:.1f} px vertically "
                       "(unrectified input? give the real calibration with rectified: false)")
        if vertical_fatal:
            raise InputError(message, where)
        warnings.append(message)
    return warnings


def check_frames(seq: StereoSequence) -> int:
    """Decode every stereo pair of ``seq`` (sizes checked against the rig) and every GT depth
    map it has; return the count of pairs.

    Raises:
        InputError: the first frame that is missing, truncated, not an image, of another
            size than the sequence's, or grey where the first frame is colour (or the
            other way round), or the first GT depth map that is unreadable or of another
            size, named in the message.
    """
    channels = None
    for i in range(len(seq)):
        channels = check_channels(seq, seq.frame(i), channels)
        if seq.gt_depth_paths is not None:
            seq.gt_depth(i, rectified=False)  # as stored: its reader checks the file and size
    return len(seq)


def check_channels(seq: StereoSequence, frame, channels: int | None) -> int:
    """The channel count of ``frame`` (a :class:`StereoFrame` of ``seq``), both views; raises
    :class:`InputError` naming the file where it is not ``channels`` (the first frame's; None:
    this is the first)."""
    for side, img in (("left", frame.left), ("right", frame.right)):
        c = 1 if img.ndim == 2 else img.shape[2]
        if channels is None:
            channels = c
        elif c != channels:
            raise InputError(f"{side} view is {_kind(c)} but the first frame is {_kind(channels)}: a sequence's "
                             "frames must all be grey or all colour", seq.source.describe(frame.index, side))
    return channels


def _kind(channels: int) -> str:
    return "grey" if channels == 1 else "colour"
