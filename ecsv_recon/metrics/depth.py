"""Depth quality metrics: photometric (the paper's), against GT depth / disparity, temporal.

Convention
----------
- Depth maps ``(H, W)`` z-depth in metres, 0 or non-finite = no value; images uint8
  ``(H, W)`` grey or ``(H, W, 3)`` RGB (converted to ``[0, 1]``), or float in ``[0, 1]``.
- Pixel centres at integer coordinates (:mod:`ecsv_recon.geometry`); bilinear sampling.
- **delta metrics, both conventions** (NOTES point 5): ``delta_acc_k`` is the usual
  accuracy, the share of pixels with ``max(D/G, G/D) < 1.25^k`` (higher is better);
  ``delta_exceed_k = 1 - delta_acc_k`` is the paper's tables' "delta_1.25^k", the share
  whose ratio error *exceeds* ``1.25^k`` (lower is better).
- **Photometric error** (NOTES point 6): the right image sampled where the left depth
  projects each left pixel (through the rig's ``T_rl`` and ``K_right``) gives a picture in
  the left view; L1 = mean ``|I_l - I_r(p)|``, L2 = mean ``(I_l - I_r(p))^2`` over pixels
  that land inside the right image (and have depth), intensities in ``[0, 1]``, averaged
  over colour channels. (L2 is the mean *squared* error: the paper's L2 values are below
  its L1 values, which a root-mean-square could not be.)
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..geometry import backproject, project, transform_points
from ..rig import StereoRig


def _float_img(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return a if a.ndim == 3 else a[..., None]


def _remap(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample ``img`` ``(H, W, C)`` at ``uv`` ``(H', W', 2)``; NaN uv -> 0."""
    m = np.nan_to_num(uv, nan=-1e4).astype(np.float32)
    out = cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out if out.ndim == 3 else out[..., None]


def _inside(uv: np.ndarray, w: int, h: int) -> np.ndarray:
    u, v = uv[..., 0], uv[..., 1]
    with np.errstate(invalid="ignore"):
        return np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)


def _valid_depth(d: np.ndarray) -> np.ndarray:
    return np.isfinite(d) & (d > 0)


@dataclass(frozen=True)
class PhotometricError:
    """``l1``, ``l2`` (mean squared) and ``coverage`` (share of left pixels scored)."""

    l1: float
    l2: float
    coverage: float


def warp_right_to_left(right: np.ndarray, depth_left: np.ndarray, rig: StereoRig) -> tuple[np.ndarray, np.ndarray]:
    """The right image resampled into the left view with the left depth.

    Args:
        right: right image ``(H, W[, 3])`` at the rig's size.
        depth_left: ``(H, W)`` left z-depth (metres).
        rig: the rig *at this resolution* (use :meth:`StereoRig.scaled`).

    Returns:
        ``warped`` ``(H, W, C)`` float32 in ``[0, 1]`` and ``valid`` ``(H, W)`` bool
        (depth present and the projection inside the right image).
    """
    h, w = depth_left.shape
    ok = _valid_depth(depth_left)
    d = np.where(ok, depth_left, 1.0)
    uv, z = project(transform_points(rig.T_rl, backproject(d, rig.K_left)), rig.K_right)
    valid = ok & (z > 0) & _inside(uv, right.shape[1], right.shape[0])
    return _remap(_float_img(right), uv), valid


def photometric_error(left: np.ndarray, right: np.ndarray, depth_left: np.ndarray, rig: StereoRig) -> PhotometricError:
    """The paper's photometric L1 / L2 of a left depth map (see the module Convention)."""
    warped, valid = warp_right_to_left(right, depth_left, rig)
    diff = (_float_img(left) - warped)[valid]
    if diff.size == 0:
        return PhotometricError(float("nan"), float("nan"), 0.0)
    return PhotometricError(float(np.abs(diff).mean()), float((diff**2).mean()), float(valid.mean()))


class PhotometricErrorSums:
    """:func:`photometric_error` over many frames, each weighted by its coverage (so the result
    is the mean over all scored pixels of the frames); ``l1`` / ``l2`` NaN with none."""

    def __init__(self) -> None:
        self.l1 = self.l2 = self.coverage = 0.0

    def add(self, left: np.ndarray, right: np.ndarray, depth_left: np.ndarray, rig: StereoRig) -> None:
        """One frame, as :func:`photometric_error` takes it."""
        pe = photometric_error(left, right, depth_left, rig)
        if pe.coverage:
            self.l1 += pe.l1 * pe.coverage
            self.l2 += pe.l2 * pe.coverage
            self.coverage += pe.coverage

    def result(self) -> tuple[float, float]:
        """``(l1, l2)`` over all frames added."""
        if not self.coverage:
            return float("nan"), float("nan")
        return self.l1 / self.coverage, self.l2 / self.coverage


@dataclass(frozen=True)
class DepthErrors:
    """Errors against GT depth over pixels where both are valid (and within ``max_depth``)."""

    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    delta_acc_1: float
    delta_acc_2: float
    delta_acc_3: float
    delta_exceed_1: float
    delta_exceed_2: float
    delta_exceed_3: float
    coverage: float
    n: int

    def as_dict(self) -> dict:
        return asdict(self)


class DepthErrorSums:
    """:func:`depth_errors` over many frames, one frame at a time: the sums behind each
    metric are accumulated, so the result equals one call on all pixels at once while only
    one frame is held."""

    def __init__(self, max_depth: float | None = None, min_depth: float = 1e-3) -> None:
        self.max_depth, self.min_depth = max_depth, min_depth
        self.n = self.n_gt = 0
        self.abs_rel = self.sq_rel = self.sq = self.sq_log = 0.0
        self.within = [0, 0, 0]

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """Score ``pred`` against ``gt`` (same shape, metres)."""
        if pred.shape != gt.shape:
            raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ in shape")
        g_ok = _valid_depth(gt) & (gt > self.min_depth)
        if self.max_depth is not None:
            g_ok &= gt <= self.max_depth
        ok = g_ok & _valid_depth(pred)
        self.n_gt += int(g_ok.sum())
        self.n += int(ok.sum())
        p, g = pred[ok].astype(np.float64), gt[ok].astype(np.float64)
        ratio = np.maximum(p / g, g / p)
        self.within = [w + int((ratio < 1.25**k).sum()) for w, k in zip(self.within, (1, 2, 3))]
        self.abs_rel += float((np.abs(p - g) / g).sum())
        self.sq_rel += float(((p - g) ** 2 / g).sum())
        self.sq += float(((p - g) ** 2).sum())
        self.sq_log += float(((np.log(p) - np.log(g)) ** 2).sum())

    def result(self) -> DepthErrors:
        n = self.n
        if n == 0:
            nan = float("nan")
            return DepthErrors(nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, 0.0, 0)
        acc = [w / n for w in self.within]
        return DepthErrors(
            abs_rel=self.abs_rel / n, sq_rel=self.sq_rel / n, rmse=float(np.sqrt(self.sq / n)),
            rmse_log=float(np.sqrt(self.sq_log / n)),
            delta_acc_1=acc[0], delta_acc_2=acc[1], delta_acc_3=acc[2],
            delta_exceed_1=1 - acc[0], delta_exceed_2=1 - acc[1], delta_exceed_3=1 - acc[2],
            coverage=n / max(self.n_gt, 1), n=n,
        )


def depth_errors(pred: np.ndarray, gt: np.ndarray, max_depth: float | None = None, min_depth: float = 1e-3) -> DepthErrors:
    """AbsRel, SqRel, RMSE, RMSE(log) and delta at ``1.25^k`` in both conventions.

    ``coverage``: share of GT-valid pixels where ``pred`` is valid too (the others are not
    scored).
    """
    sums = DepthErrorSums(max_depth, min_depth)
    sums.add(pred, gt)
    return sums.result()


@dataclass(frozen=True)
class DisparityErrors:
    """``epe`` (mean abs error, px), ``d1`` (share with error > 3 px and > 5 % of GT), ``n``."""

    epe: float
    d1: float
    n: int


def disparity_errors(pred: np.ndarray, gt: np.ndarray) -> DisparityErrors:
    """EPE and KITTI's D1 over pixels with finite, positive GT disparity."""
    ok = np.isfinite(gt) & (gt > 0) & np.isfinite(pred)
    n = int(ok.sum())
    if n == 0:
        return DisparityErrors(float("nan"), float("nan"), 0)
    err = np.abs(pred[ok] - gt[ok])
    return DisparityErrors(float(err.mean()), float(((err > 3.0) & (err > 0.05 * gt[ok])).mean()), n)


def temporal_inconsistency(
    depth_i: np.ndarray,
    depth_j: np.ndarray,
    T_wc_i: np.ndarray,
    T_wc_j: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray | None = None,
) -> tuple[float, int]:
    """Mean relative depth disagreement of frame ``i`` reprojected into frame ``j``.

    Each pixel of ``i`` is lifted with ``depth_i``, moved with ``Q = inv(T_wc_j) @ T_wc_i``
    and projected with ``K``; at the projected pixel ``p`` the value
    ``|z_i->j - D_j(p)| / D_j(p)`` (``D_j`` sampled bilinearly) is averaged over the pixels
    in ``mask`` (e.g. the flow-consistent pixels of the pair, which do not depend on the
    depth, so before/after comparisons use the same pixels) that land inside frame ``j``.

    Returns ``(mean, n_pixels)``; NaN when no pixel qualifies.
    """
    h, w = depth_i.shape
    ok = _valid_depth(depth_i)
    if mask is not None:
        ok &= mask
    Q = np.linalg.inv(T_wc_j) @ T_wc_i
    uv, z = project(transform_points(Q, backproject(np.where(ok, depth_i, 1.0), K)), K)
    dj = _remap(np.where(_valid_depth(depth_j), depth_j, 0).astype(np.float32), uv)[..., 0]
    valid = ok & (z > 0) & _inside(uv, w, h) & (dj > 0)
    if not valid.any():
        return float("nan"), 0
    rel = np.abs(z[valid] - dj[valid]) / dj[valid]
    return float(rel.mean()), int(valid.sum())


def sequence_temporal_inconsistency(
    depths: Sequence[np.ndarray],
    T_wc: np.ndarray,
    K: np.ndarray,
    masks: Mapping[int, np.ndarray] | Callable[[int], np.ndarray | None] | None = None,
) -> float:
    """Pixel-weighted mean of :func:`temporal_inconsistency` over consecutive pairs ``(i-1, i)``.

    ``depths``: any indexable sequence of ``(H, W)`` maps (read once or twice each, in order).
    ``masks``: optional ``(H, W)`` bool mask of frame ``i-1`` for its pair with ``i``, as
    ``masks[i-1]`` or ``masks(i-1)``. Pairs with a non-finite pose are skipped.
    """
    total, count = 0.0, 0
    for _, m, n in consecutive_temporal_inconsistency(depths, T_wc, K, masks):
        total += m * n
        count += n
    return total / count if count else float("nan")


def consecutive_temporal_inconsistency(
    depths: Sequence[np.ndarray],
    T_wc: np.ndarray,
    K: np.ndarray,
    masks: Mapping[int, np.ndarray] | Callable[[int], np.ndarray | None] | None = None,
) -> Iterator[tuple[int, float, int]]:
    """``(i, mean, n_pixels)`` of :func:`temporal_inconsistency` for each consecutive pair
    ``(i-1, i)`` with finite poses and scored pixels (arguments as
    :func:`sequence_temporal_inconsistency`)."""
    mask_of = masks if callable(masks) else (lambda k: None if masks is None else masks.get(k))
    for i in range(1, len(depths)):
        if not (np.all(np.isfinite(T_wc[i - 1])) and np.all(np.isfinite(T_wc[i]))):
            continue
        m, n = temporal_inconsistency(depths[i - 1], depths[i], T_wc[i - 1], T_wc[i], K, mask_of(i - 1))
        if n:
            yield i, m, n


def edge_survival(pred: np.ndarray, gt: np.ndarray, ratio: float = 1.1, keep: float = 0.5) -> float:
    """Share of GT depth-edge pixels whose edge survives in ``pred``.

    A GT edge pixel is one whose right or lower neighbour differs in depth by a ratio of at
    least ``ratio``; it survives when the prediction's log-depth step there is at least
    ``keep`` times the GT's (same sign).
    """
    lg = np.log(np.where(_valid_depth(gt), gt, np.nan))
    lp = np.log(np.where(_valid_depth(pred), pred, np.nan))
    hits = total = 0
    for sl_a, sl_b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                       ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        g = lg[sl_a] - lg[sl_b]
        p = lp[sl_a] - lp[sl_b]
        with np.errstate(invalid="ignore"):
            edge = np.isfinite(g) & (np.abs(g) >= np.log(ratio))
            ok = edge & np.isfinite(p) & (p * np.sign(g) >= keep * np.abs(g))
        hits += int(ok.sum())
        total += int(edge.sum())
    return hits / total if total else float("nan")


# ----------------------------------------------------------------------------- depth boundaries
BOUNDARY_MAX_DIST = 10.0
"""Distances (pixels) are truncated here, as iBims-1's theta = 10 px."""


def depth_boundaries(depth: np.ndarray, sigma: float = 1.0, high: float = 0.015, low: float = 0.0075) -> np.ndarray:
    """Depth-edge pixels ``(H, W)`` bool: Canny on log depth (hysteresis thresholds ``high``,
    ``low`` on the Gaussian-smoothed (``sigma`` px) log-depth gradient, per pixel).

    A 10 % depth step has a peak log-gradient of ~0.038 at ``sigma`` 1, ~0.017 when blurred
    over another 2 px, so both a sharp and a blurred step are found, at its middle. Pixels
    next to missing depth (0 or non-finite) are never edges.
    """
    valid = _valid_depth(depth)
    if not valid.any():
        return np.zeros(depth.shape, bool)
    ld = np.log(np.where(valid, depth, 1.0)).astype(np.float32)
    ld[~valid] = float(np.median(ld[valid]))
    ld = cv2.GaussianBlur(ld, (0, 0), sigma)
    scale = 1000.0 / 8.0  # the 3x3 Sobel is 8x the derivative; int16 gradients in 1e-3 per pixel
    gx = np.clip(cv2.Sobel(ld, cv2.CV_32F, 1, 0, ksize=3) * scale, -32767, 32767).astype(np.int16)
    gy = np.clip(cv2.Sobel(ld, cv2.CV_32F, 0, 1, ksize=3) * scale, -32767, 32767).astype(np.int16)
    edges = cv2.Canny(gx, gy, low * 1000.0, high * 1000.0, L2gradient=True) > 0
    near_hole = cv2.dilate((~valid).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return edges & ~near_hole


def _distance_to(edges: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 distance (px) of every pixel to the nearest True pixel of ``edges``
    (inf everywhere when there is none)."""
    if not edges.any():
        return np.full(edges.shape, np.inf, np.float32)
    return cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5)


def boundary_match_map(pred: np.ndarray, gt: np.ndarray, tol: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel view of :class:`BoundaryErrorSums`: ``(gt_edges, found, pred_edges)``, each
    ``(H, W)`` bool: the GT boundary pixels, those of them with a predicted boundary within
    ``tol`` px, and the predicted boundary pixels (:func:`depth_boundaries` of each)."""
    eg, ep = depth_boundaries(gt), depth_boundaries(pred)
    return eg, eg & (_distance_to(ep) <= tol), ep


@dataclass
class BoundaryErrorSums:
    """Depth-boundary errors in the style of iBims-1 (Koch et al. 2018), pixel-weighted over frames.

    - ``completeness`` (eps_comp): mean distance (px) from each GT edge pixel to the nearest
      predicted edge, truncated at ``max_dist``: edges that are lost or blurred away count.
    - ``accuracy`` (eps_acc): mean distance from each predicted edge pixel within
      ``max_dist`` of a GT edge to the nearest GT edge: how well the edges found are placed.
    Edges of both maps come from :func:`depth_boundaries`. Lower is better for both.
    """

    max_dist: float = BOUNDARY_MAX_DIST
    comp_sum: float = 0.0
    comp_n: int = 0
    acc_sum: float = 0.0
    acc_n: int = 0

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """One frame: ``pred`` and ``gt`` depth ``(H, W)`` of the same size (metres)."""
        eg, ep = depth_boundaries(gt), depth_boundaries(pred)
        if not eg.any():
            return
        to_gt, to_pred = _distance_to(eg), _distance_to(ep)
        self.comp_sum += float(np.minimum(to_pred[eg], self.max_dist).sum())
        self.comp_n += int(eg.sum())
        near = ep & (to_gt <= self.max_dist)
        self.acc_sum += float(to_gt[near].sum())
        self.acc_n += int(near.sum())

    def merge(self, other: "BoundaryErrorSums") -> None:
        """Add the frames of ``other`` (same ``max_dist``)."""
        self.comp_sum += other.comp_sum
        self.comp_n += other.comp_n
        self.acc_sum += other.acc_sum
        self.acc_n += other.acc_n

    def result(self) -> dict[str, float]:
        """``{"boundary_completeness_px", "boundary_accuracy_px"}`` (NaN without edges)."""
        return {"boundary_completeness_px": self.comp_sum / self.comp_n if self.comp_n else float("nan"),
                "boundary_accuracy_px": self.acc_sum / self.acc_n if self.acc_n else float("nan")}


def boundary_errors(pred: np.ndarray, gt: np.ndarray, max_dist: float = BOUNDARY_MAX_DIST) -> dict[str, float]:
    """:class:`BoundaryErrorSums` of one frame."""
    s = BoundaryErrorSums(max_dist)
    s.add(pred, gt)
    return s.result()
