"""Test-time training of the stereo backbone (the paper's L^LR, L^T, L^MS, L^C, and L^A).

Modules: :mod:`.config` (settings, no torch), :mod:`.plan` (which flows and pairs, the
steps of an epoch), :mod:`.data` (frames and D^0 on disk), :mod:`.edges` (edge thresholds),
:mod:`.step` (one step's data and loss), :mod:`.trainer` (:func:`run_ttt`: the loop and its
checkpoints), :mod:`.infer` (depth inference), :mod:`.flow` (optical flow and its cache),
:mod:`.losses`, :mod:`.evaluate` (depth metrics of a run). See ``docs/depth_ttt.md``.

Names are imported on first use, so ``from ecsv_recon.ttt import TTTConfig`` does not load torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "TTTConfig": ".config", "TTTResult": ".trainer", "run_ttt": ".trainer", "infer_depth": ".infer",
    "predict_depth": ".infer", "FlowCache": ".flow", "PairFlow": ".flow", "consecutive_pairs": ".flow",
    "hierarchical_pairs": ".flow", "make_pairs": ".flow", "TTTPlan": ".plan", "ttt_plan": ".plan",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
