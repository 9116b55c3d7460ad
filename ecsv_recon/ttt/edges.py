"""Sequence-wide edge thresholds of L^MS and L^C from D^0, in streaming passes.

The thresholds are quantiles (``1 - edge_share`` of ``|g_h[D^0]|`` and ``1 - edge_share / 2``
of the ratio gradients, with floors; see :func:`ecsv_recon.ttt.losses.edge_thresholds`)
over a bounded, seeded sample, so memory does not grow with the clip's length.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from . import losses as L

EDGE_SAMPLE_CAP = 500_000
"""Most gradient values kept per scale and statistic for the sequence-wide edge quantiles."""
EDGE_SAMPLE_MIN = 256
"""Fewest values kept per frame (when ``EDGE_SAMPLE_CAP / N`` is smaller)."""


def streaming_edge_thresholds(
    read: Callable[[list[int]], np.ndarray], n: int, scales: tuple[int, ...], share: float, ms_floor: float, c_floor: float,
    batch: int = 8,
) -> L.EdgeThresholds:
    """Sequence-wide edge thresholds (as :func:`ecsv_recon.ttt.losses.edge_thresholds`) in
    one streaming pass over the ``n`` maps, ``read(frames) -> (b, H, W)``.

    Per frame, scale and statistic (``|g_h|`` for L^MS; the x and y ratio gradients together
    for L^C) the finite values are kept whole when there are at most
    ``k = max(EDGE_SAMPLE_MIN, EDGE_SAMPLE_CAP // n)`` of them, else ``k`` of them drawn
    without replacement with ``numpy.random.default_rng([0, frame, h, stat])``; the quantile
    is taken over the pooled values (numpy's linear interpolation). Memory is bounded by
    ``EDGE_SAMPLE_CAP`` values per scale and statistic, the result is deterministic, and for
    short clips (``n * pixels <= EDGE_SAMPLE_CAP``) it is the exact quantile.
    """
    k = max(EDGE_SAMPLE_MIN, EDGE_SAMPLE_CAP // max(n, 1))
    pools: dict[tuple[int, int], list[np.ndarray]] = {(h, s): [] for h in scales for s in (0, 1)}

    def keep(x: np.ndarray, frame: int, h: int, stat: int) -> np.ndarray:
        x = x[np.isfinite(x)]
        if x.size > k:
            x = x[np.random.default_rng([0, frame, h, stat]).choice(x.size, k, replace=False)]
        return x.astype(np.float32)

    with torch.no_grad():
        for b0 in range(0, n, batch):
            frames = list(range(b0, min(b0 + batch, n)))
            d = torch.from_numpy(read(frames))[:, None]
            for h in scales:
                gx, gy = L.si_gradient(d, h)
                mag = torch.sqrt(gx**2 + gy**2).numpy()
                rx, ry = L.ratio_gradient(d, h)
                rx, ry = rx.numpy(), ry.numpy()
                for k_, f in enumerate(frames):
                    pools[(h, 0)].append(keep(mag[k_].ravel(), f, h, 0))
                    pools[(h, 1)].append(keep(np.concatenate([rx[k_].ravel(), ry[k_].ravel()]), f, h, 1))

    def quantile(vals: list[np.ndarray], q: float) -> float:
        x = np.concatenate(vals) if vals else np.empty(0, np.float32)
        return float(np.quantile(x.astype(np.float64), q)) if x.size else float("inf")

    ms = {h: max(ms_floor, quantile(pools[(h, 0)], 1.0 - share)) for h in scales}
    c = {h: max(c_floor, quantile(pools[(h, 1)], 1.0 - share / 2)) for h in scales}
    return L.EdgeThresholds(tuple(scales), ms, c)


def streaming_edge_share(read: Callable[[list[int]], np.ndarray], n: int, thr: L.EdgeThresholds, batch: int = 8) -> dict[int, tuple[float, float]]:
    """Share of the sequence's pixels selected per scale, ``(L^MS mask, L^C x-or-y mask)``,
    accumulated over batches of maps ``read(frames) -> (b, H, W)``."""
    sums = {h: [0.0, 0.0] for h in thr.scales}
    count = {h: 0 for h in thr.scales}
    for b0 in range(0, n, batch):
        frames = list(range(b0, min(b0 + batch, n)))
        em = L.edge_masks(torch.from_numpy(read(frames))[:, None], thr)
        for h in thr.scales:
            sums[h][0] += float(em.ms[h].sum())
            sums[h][1] += float((em.cx[h] | em.cy[h]).sum())
            count[h] += em.ms[h].numel()
    return {h: (sums[h][0] / count[h], sums[h][1] / count[h]) if count[h] else (0.0, 0.0) for h in thr.scales}
