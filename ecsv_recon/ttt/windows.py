"""Test-time training over windows of a long clip: which frames each window holds, how the
windows' depth maps are blended where they overlap, and how consistent the result is at the
window borders.

Each window is trained by itself from the same start weights (so the windows can run on
different workers, and one needs memory for one window only). In the overlap of two
windows each frame's depth is the blend of both windows' maps with weights that fall
linearly across the overlap, in inverse depth (disparity, what the network predicts), so
the depth moves from one window's network to the next over ``overlap`` frames instead of
jumping at one frame.

Convention: windows are half-open frame ranges ``[start, stop)`` of the ingested sequence.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from ..errors import ConfigError
from ..metrics.depth import consecutive_temporal_inconsistency

Window = tuple[int, int]


def plan_windows(n: int, length: int, overlap: int) -> list[Window]:
    """Windows ``[start, stop)`` of ``length`` frames covering ``n`` frames, the fewest with
    neighbours sharing at least ``overlap`` frames, their starts spread evenly from 0 to
    ``n - length`` (so every overlap is about equal). ``length <= 0`` or ``length >= n``:
    one window, the whole clip."""
    if length <= 0 or length >= n:
        return [(0, n)]
    if not 0 <= 2 * overlap <= length:
        raise ConfigError(f"ttt.window_overlap must be in [0, window / 2], not {overlap} for window {length}")
    count = 1 + -(-(n - length) // (length - overlap))  # ceil: starts at most length - overlap apart
    starts = np.floor(np.linspace(0, n - length, count)).astype(int)
    return [(int(s), int(s) + length) for s in starts]


def blend_weights(windows: Sequence[Window], n: int) -> np.ndarray:
    """``(len(windows), n)`` float64 weights, each column summing to 1: window ``k``'s weight
    of frame ``i``. Inside one window only it is 1; across the overlap of two neighbours
    it falls linearly from one to the other (frame centres, so no frame takes 0 or 1 from
    both)."""
    w = np.zeros((len(windows), n))
    idx = np.arange(n) + 0.5
    for k, (s, e) in enumerate(windows):
        ramp = np.ones(n)
        if k > 0 and windows[k - 1][1] > s:  # overlap with the previous window: rises over it
            ramp = np.minimum(ramp, (idx - s) / (windows[k - 1][1] - s))
        if k + 1 < len(windows) and windows[k + 1][0] < e:  # falls over the next one's overlap
            ramp = np.minimum(ramp, (e - idx) / (e - windows[k + 1][0]))
        inside = (np.arange(n) >= s) & (np.arange(n) < e)
        w[k] = np.where(inside, np.clip(ramp, 0.0, 1.0), 0.0)
    total = w.sum(0)
    if np.any(total <= 0):
        raise ValueError("windows do not cover every frame")
    return w / total


def blend_depth(maps: Sequence[np.ndarray], weights: Sequence[float]) -> np.ndarray:
    """One frame's depth ``(H, W)`` (metres, 0 = none) from the windows' maps: the weighted
    mean of their inverse depths where every map has a depth, else the map of largest weight."""
    stack = np.stack([np.asarray(m, np.float64) for m in maps])
    wts = np.asarray(weights, np.float64)[:, None, None]
    ok = np.all(np.isfinite(stack) & (stack > 0), axis=0)
    inv = np.where(ok, (wts / np.where(ok, stack, 1.0)).sum(0), 1.0)
    fallback = stack[int(np.argmax(weights))]
    return np.where(ok, 1.0 / inv, np.where(np.isfinite(fallback) & (fallback > 0), fallback, 0)).astype(np.float32)


def border_pairs(windows: Sequence[Window]) -> set[int]:
    """Consecutive pairs ``(i-1, i)``, named by ``i``, that touch a frame of two windows."""
    shared = {f for (_, e), (s, _) in zip(windows[:-1], windows[1:]) for f in range(s, e)}
    return {i for i in range(1, windows[-1][1]) if i - 1 in shared or i in shared}


def border_consistency(depths: Sequence[np.ndarray], T_wc: np.ndarray, K: np.ndarray, windows: Sequence[Window],
                       masks: Callable[[int], np.ndarray | None] | None = None) -> dict[str, float]:
    """Temporal inconsistency (:func:`ecsv_recon.metrics.depth.consecutive_temporal_inconsistency`,
    pixel-weighted over consecutive pairs) at the window borders (pairs touching an overlap)
    and inside the windows (the others), and their ratio ``border / inside``.

    ``depths``: ``N`` maps ``(H, W)`` metres; ``T_wc``: ``(N, 4, 4)`` camera-to-world (pairs
    with a non-finite pose are skipped); ``masks(i-1)``: pixels of frame ``i-1`` to score.
    """
    border = border_pairs(windows)
    sums = {"border": [0.0, 0], "inside": [0.0, 0]}
    for i, m, c in consecutive_temporal_inconsistency(depths, T_wc, K, masks):
        s = sums["border" if i in border else "inside"]
        s[0] += m * c
        s[1] += c
    out = {k: (v[0] / v[1] if v[1] else float("nan")) for k, v in sums.items()}
    out["ratio"] = out["border"] / out["inside"] if out["inside"] > 0 else float("nan")
    return out
