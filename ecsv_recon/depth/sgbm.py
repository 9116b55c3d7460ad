"""OpenCV StereoSGBM wrapped with the backbone interface (a non-learned baseline).

``forward(left, right)`` takes ``(B, 3, H, W)`` tensors in ``[0, 1]`` and returns
``(B, 1, H, W)`` left disparity in pixels, strictly positive. It has no parameters and no
gradient: it is for comparisons (and as an initial ``D^0``), not for test-time training.

Choices (documented in docs/backbone.md):
- Both images are converted to grey uint8 and padded on the left by ``num_disparities``
  replicated columns, so the left border gets a disparity too (cropped back afterwards). A
  match that lands in those columns (``x - d < 0``) matched the replicated border, not the
  image, and counts as invalid.
- ``num_disparities`` is ``max_disparity`` rounded up to a multiple of 16.
- Pixels SGBM leaves invalid (uniqueness / speckle / left-right check) are filled as in
  Hirschmüller's SGM paper (PAMI 2008, sec. 3.5), which tells occlusions from mismatches:
  an *occluded* pixel, whose match at the background's disparity lies behind a nearer
  surface in the right image, takes the smaller of the nearest valid disparities to its left
  and right in the row (background fill); a *mismatched* one (a textureless patch, say)
  takes the median of the nearest valid disparities in 8 directions. Rows without any valid
  pixel take the image's median; then clamped to ``>= 1e-3``.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn

from .compact import DISP_EPS, _check_pair


MATCHER_VERSION = 2
"""Bumped when :meth:`SGBMStereo.raw_disparity_numpy` changes its output (2: matches into the
left padding are invalid); flow caches built on it record it."""


class SGBMStereo(nn.Module):
    """StereoSGBM (semi-global block matching) behind the backbone interface."""

    def __init__(self, max_disparity: int = 192, block_size: int = 5) -> None:
        super().__init__()
        self.num_disparities = int(16 * int(np.ceil(max_disparity / 16)))
        self.max_disparity = float(self.num_disparities)
        self.block_size = int(block_size)
        self._matcher = self._make_matcher()

    def _make_matcher(self):
        b = self.block_size
        return cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=self.num_disparities,
            blockSize=b,
            P1=8 * b * b,
            P2=32 * b * b,
            disp12MaxDiff=1,
            uniquenessRatio=10,
            speckleWindowSize=100,
            speckleRange=2,
            preFilterCap=63,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )

    def __getstate__(self) -> dict:
        """Picklable (``copy.deepcopy``, worker processes): the OpenCV matcher is rebuilt, not copied."""
        state = dict(self.__dict__)
        del state["_matcher"]
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        self._matcher = self._make_matcher()

    @torch.no_grad()
    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """``(B,3,H,W)`` pair in [0,1] -> ``(B,1,H,W)`` left disparity (pixels, > 0), no grad."""
        _check_pair(left, right)
        out = [self.disparity_numpy(_to_grey_u8(l), _to_grey_u8(r)) for l, r in zip(left, right)]
        return torch.from_numpy(np.stack(out)[:, None]).to(device=left.device, dtype=left.dtype)

    def raw_disparity_numpy(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Grey uint8 ``(H, W)`` pair -> ``(H, W)`` float32 left disparity (pixels), NaN where
        SGBM finds no match (its uniqueness and left-right checks fail)."""
        pad = self.num_disparities
        lp = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        rp = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        raw = self._matcher.compute(lp, rp)[:, pad:].astype(np.float32) / 16.0
        inside = np.arange(raw.shape[1], dtype=np.float32)[None, :] - raw >= 0  # match not in the padding
        return np.where((raw > 0) & inside, raw, np.nan).astype(np.float32)

    def disparity_numpy(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Grey uint8 ``(H, W)`` pair -> ``(H, W)`` float32 filled left disparity (pixels)."""
        return self.filled_disparity_numpy(left, right)[0]

    def filled_disparity_numpy(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grey uint8 ``(H, W)`` pair -> (``(H, W)`` float32 filled left disparity in pixels,
        ``>= DISP_EPS``; ``(H, W)`` bool, True where SGBM itself matched)."""
        raw = self.raw_disparity_numpy(left, right)
        valid = np.isfinite(raw)
        return np.maximum(fill_invalid(np.where(valid, raw, 0), valid), DISP_EPS).astype(np.float32), valid


OCCLUSION_TOLERANCE_PX = 1.0
"""How far (pixels) a background match may lie right of a nearer surface's left edge in the
right image and still count as hidden by it: SGBM's own left-right tolerance
(``disp12MaxDiff``)."""

_DIRECTIONS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))


def fill_invalid(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill the invalid pixels of ``(H, W)`` left disparity ``disp`` (pixels; ``valid`` True
    where it was matched): occluded pixels (:func:`occluded_pixels`) with the row's background
    (:func:`background_fill`), the others (mismatches) with the median of the nearest valid
    disparities in 8 directions (Hirschmüller 2008, sec. 3.5). Returns float32 ``(H, W)``."""
    out = background_fill(disp, valid)
    if valid.all() or not valid.any():
        return out
    mismatched = ~valid & ~occluded_pixels(disp, valid, out)
    if mismatched.any():
        candidates = np.stack([_nearest_valid_along(disp, valid, dy, dx)[mismatched] for dy, dx in _DIRECTIONS])
        found = np.isfinite(candidates).any(0)
        median = np.nanmedian(np.where(found, candidates, 0.0), axis=0)
        out[mismatched] = np.where(found, median, out[mismatched])
    return out


def occluded_pixels(disp: np.ndarray, valid: np.ndarray, background: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: the invalid pixels of the left view that the right camera cannot see.

    An invalid pixel ``x`` (disparity taken as ``background``, the row's background fill) is
    occluded when its match ``x - background`` lies at or right of where a valid pixel
    ``x' > x`` of the same row lands in the right image (``x' - d(x')``, within
    :data:`OCCLUSION_TOLERANCE_PX`): a nearer surface hides it (the ordering constraint
    broken). Matches outside the right image (``x - background < 0``) count as occluded too.
    """
    h, w = disp.shape
    cols = np.arange(w, dtype=np.float32)[None]
    lands = np.where(valid, cols - disp, np.inf)
    leftmost_right_of = np.minimum.accumulate(lands[:, ::-1], axis=1)[:, ::-1]  # min over x' >= x
    leftmost_right_of = np.concatenate([leftmost_right_of[:, 1:], np.full((h, 1), np.inf, np.float32)], 1)
    match = cols - background
    return ~valid & ((leftmost_right_of <= match + OCCLUSION_TOLERANCE_PX) | (match < 0))


def background_fill(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels of ``(H, W)`` disparity row-wise with the smaller of the nearest
    valid values on the left and right (the background); rows with no valid pixel get the
    median of all valid pixels (1.0 if there is none). Returns float32 ``(H, W)``."""
    out = disp.astype(np.float32).copy()
    if not valid.any():
        out[:] = 1.0
        return out
    nearest = np.fmin(_nearest_valid_along(disp, valid, 0, 1), _nearest_valid_along(disp, valid, 0, -1))
    nearest[np.isnan(nearest)] = float(np.median(disp[valid]))  # rows without a valid pixel
    return np.where(valid, out, nearest).astype(np.float32)


def _nearest_valid_along(disp: np.ndarray, valid: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``(H, W)`` float32: for each pixel the nearest valid value of ``disp`` met walking from
    it by steps ``(-dy, -dx)`` (itself if valid), NaN if the walk leaves the image first."""
    out = np.where(valid, disp, np.nan).astype(np.float32)
    if dy == 0:  # along the rows: a running index of the last valid column
        flip = dx < 0
        v, o = (valid[:, ::-1], out[:, ::-1]) if flip else (valid, out)
        last = np.maximum.accumulate(np.where(v, np.arange(v.shape[1])[None], -1), axis=1)
        found = np.where(last >= 0, np.take_along_axis(o, np.maximum(last, 0), 1), np.nan)
        return found[:, ::-1] if flip else found
    rows = range(1, out.shape[0]) if dy > 0 else range(out.shape[0] - 2, -1, -1)
    for y in rows:
        prev = out[y - dy]
        if dx:
            prev = np.roll(prev, dx)
            prev[0 if dx > 0 else -1] = np.nan
        out[y] = np.where(valid[y], out[y], prev)
    return out


def _to_grey_u8(img: torch.Tensor) -> np.ndarray:
    """``(3, H, W)`` tensor in [0, 1] -> ``(H, W)`` uint8 grey (ITU-R 601 weights)."""
    a = img.detach().float().cpu().clamp(0, 1).numpy()
    grey = 0.299 * a[0] + 0.587 * a[1] + 0.114 * a[2]
    return (grey * 255.0 + 0.5).astype(np.uint8)
