"""Test-time training of the stereo backbone (the paper's L^LR, L^T, L^MS, L^C).

Public API: :func:`run_ttt`, :class:`TTTConfig`, :class:`TTTResult`, :func:`infer_depth`, :func:`predict_depth`
(:mod:`.trainer`); flow preprocessing and pair schemes (:mod:`.flow`); the losses
(:mod:`.losses`). See ``docs/depth_ttt.md``.
"""

from .flow import FlowCache, PairFlow, consecutive_pairs, hierarchical_pairs, make_pairs
from .trainer import TTTConfig, TTTResult, infer_depth, predict_depth, run_ttt

__all__ = [
    "FlowCache", "PairFlow", "TTTConfig", "TTTResult", "consecutive_pairs", "hierarchical_pairs",
    "infer_depth", "make_pairs", "predict_depth", "run_ttt",
]
