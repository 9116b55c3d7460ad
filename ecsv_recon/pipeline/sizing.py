"""The processing size of a run without TTT, chosen from the clip's disparities
(``ingest.no_ttt_size: disparity``; an option, not the default: it is better on rooms but not
robust on streets, docs/backbone.md "Processing size without TTT").

With TTT the processing size is a time budget (``ingest.max_pixels``, 384 x 112 of pixels by
default): every pixel is trained on. Without TTT a run only infers, so it can afford far more
pixels, and the shipped nets gave better depth on more of them on the rooms measured, less so
on the streets (docs/backbone.md, "Processing size without TTT"). :func:`size_without_ttt` probes a few frames at the TTT size with the shipped
compact net and picks the largest size, aspect kept, at which the probe's near-surface
disparity (its 99.5th percentile) stays at or below :data:`HELD_DISPARITY_PX`, within
``ingest.no_ttt_max_pixels``, never above the source size and never below the TTT size.

Disparities here are pixels of the named grid; they scale with its width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import IngestConfig

HELD_DISPARITY_PX = 48.0
"""Near-surface disparity (px at the processing size, a quarter of the nets' 192 px range) up
to which more pixels gave better depth on the first six clips measured (four synthetic rooms
improved up to their source size, disparities up to 155 px; two 8-12-frame streets lost AbsRel
beyond ~50 px). A 4-frame street then failed below it (docs/backbone.md, "Processing size
without TTT"), which is why the rule is not the default."""
PROBE_FRAMES = 5
"""Frames the probe infers, evenly spread over the selected ones."""
PROBE_PERCENTILE = 99.5
"""Percentile of a probe frame's disparity taken as its near surfaces (the largest over frames)."""
WIDTH_STEP = 8
"""The chosen width is rounded down to a multiple of this (one size for small probe changes)."""


@dataclass(frozen=True)
class SizeChoice:
    """Processing size of a run without TTT and why.

    ``size`` ``(W, H)``; ``near_disparity_source`` the probe's near-surface disparity in px of
    the source grid; ``limit`` which bound chose the size: ``disparity``, ``pixels``
    (``ingest.no_ttt_max_pixels``), ``source`` or ``ttt-size``."""

    size: tuple[int, int]
    near_disparity_source: float
    limit: str

    def describe(self) -> str:
        w, h = self.size
        return (f"without TTT at {w}x{h} (near surfaces at {self.near_disparity_source:.0f} px of disparity "
                f"at the source size; bound: {self.limit})")


def probe_near_disparity(seq, indices: list[int], size: tuple[int, int], device: str = "cpu") -> float:
    """Near-surface disparity of the clip in px of the source grid: the shipped compact net on up
    to :data:`PROBE_FRAMES` of the source frames ``indices`` resized to ``size`` ``(W, H)``, the
    largest per-frame :data:`PROBE_PERCENTILE` percentile, scaled by ``W_source / W``."""
    import torch

    from ..depth import load_backbone, predict_disparity

    model = load_backbone("compact", None, device)
    picks = sorted({indices[int(round(k))] for k in np.linspace(0, len(indices) - 1, min(PROBE_FRAMES, len(indices)))})
    near = 0.0
    with torch.inference_mode():
        for i in picks:
            fr = seq.frame(i)
            disp = predict_disparity(model, fr.left, fr.right, size)
            near = max(near, float(np.percentile(disp, PROBE_PERCENTILE)))
    return near * seq.rig.width / size[0]


def size_without_ttt(seq, indices: list[int], cfg: IngestConfig, ttt_size: tuple[int, int],
                     device: str = "cpu") -> SizeChoice:
    """The processing size ``(W, H)`` of a run without TTT on ``seq`` (source frames ``indices``):
    the largest width whose near-surface disparity is at most :data:`HELD_DISPARITY_PX`, within
    ``cfg.no_ttt_max_pixels`` and the source size, at least ``ttt_size`` (the size TTT would
    use, where the probe runs); the height follows the source aspect."""
    sw, sh = seq.rig.width, seq.rig.height
    near = probe_near_disparity(seq, indices, ttt_size, device)
    bounds = {"source": float(sw), "disparity": sw * HELD_DISPARITY_PX / max(near, 1e-6)}
    if cfg.no_ttt_max_pixels is not None:
        bounds["pixels"] = sw * (cfg.no_ttt_max_pixels / (sw * sh)) ** 0.5
    limit = min(bounds, key=bounds.get)
    width = sw if limit == "source" else int(bounds[limit] // WIDTH_STEP * WIDTH_STEP)
    if width <= ttt_size[0]:
        return SizeChoice(ttt_size, near, "ttt-size")
    return SizeChoice((width, int(round(sh * width / sw))), near, limit)


def resolve_size(cfg, source, device: str = "cpu") -> SizeChoice | None:
    """``ingest.no_ttt_size: disparity`` made concrete (in place: ``ingest.width`` and ``height``
    set to :func:`size_without_ttt`'s choice) for a run without TTT that gives neither; returns
    the choice, or None where the rule does not apply (TTT on, a size given, GT depth, a clip
    already at or below the TTT size). Raises InputError on a bad clip."""
    from ..io.readers import open_sequence
    from .stages import frame_indices, processing_size

    ic = cfg.ingest
    if cfg.ttt.enabled or ic.width or ic.height or ic.no_ttt_size != "disparity" or cfg.depth.backend == "gt":
        return None
    seq = open_sequence(source, ic.layout)
    ttt_size = processing_size((seq.rig.width, seq.rig.height), ic)
    if ttt_size == (seq.rig.width, seq.rig.height):
        return None
    choice = size_without_ttt(seq, frame_indices(len(seq), ic, source), ic, ttt_size, device)
    ic.width, ic.height = choice.size
    return choice
