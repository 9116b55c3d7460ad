"""What test-time training does, decided once: the frames that need left-right flow, the
temporal pairs, the steps of each epoch and the learning rate of each step.

:func:`ttt_plan` is the one place that derives the flow TTT needs from its settings and
the poses; the pipeline's flow stage and the trainer both call it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..sequence import StereoSequence
from .config import FRAME_LOSSES, TTTConfig
from .data import valid_pose_mask
from .flow import FlowCache, make_pairs, sequence_flow_cache


@dataclass
class TTTPlan:
    """Flow inputs of a TTT run on ``n`` frames.

    ``frames``: the frames TTT trains on (every ``keyframe_stride``-th); ``lr_frames``: those
    whose left->right flow and masks are read (L^LR and L^A use them, and L^T with
    ``joint_mask``); ``temporal_pairs``: ``(i, j)`` frame pairs of L^T, both with a finite
    pose; ``notes``: what was dropped and why.
    """

    n: int
    frames: list[int]
    lr_frames: list[int]
    temporal_pairs: list[tuple[int, int]]
    notes: list[str] = field(default_factory=list)

    @property
    def needs_lr(self) -> bool:
        return bool(self.lr_frames)

    def within(self, start: int, stop: int) -> "TTTPlan":
        """The part of this plan inside frames ``[start, stop)`` (a TTT window)."""
        if (start, stop) == (0, self.n):
            return self
        inside = range(start, stop)
        return TTTPlan(self.n, [f for f in self.frames if f in inside], [f for f in self.lr_frames if f in inside],
                       [(i, j) for i, j in self.temporal_pairs if i in inside and j in inside], list(self.notes))


def uses_lr_flow(cfg: TTTConfig) -> bool:
    """Whether the losses of ``cfg`` read the left-right flow (L^LR, L^A, L^T's joint mask, or
    the edge losses with stereo edges, ``edge_source`` other than ``d0``)."""
    return ("lr" in cfg.losses or "a" in cfg.losses or ("t" in cfg.losses and cfg.joint_mask)
            or (cfg.edge_source != "d0" and ("ms" in cfg.losses or "c" in cfg.losses)))


def ttt_plan(n: int, T_wc: np.ndarray | None, cfg: TTTConfig) -> TTTPlan:
    """The flows a TTT run with ``cfg`` needs on ``n`` frames with poses ``T_wc (n, 4, 4)``
    (camera-to-world, NaN rows = no pose; may be None when L^T is off)."""
    keys = list(range(0, n, cfg.keyframe_stride))
    lr_frames = list(keys) if uses_lr_flow(cfg) else []
    pairs: list[tuple[int, int]] = []
    notes: list[str] = []
    if "t" in cfg.losses and T_wc is not None:
        ok = valid_pose_mask(T_wc)
        all_pairs = [(keys[i], keys[j]) for i, j in make_pairs(len(keys), cfg.pairs)]
        pairs = [(i, j) for i, j in all_pairs if ok[i] and ok[j]]
        if len(pairs) < len(all_pairs):
            notes.append(f"{len(all_pairs) - len(pairs)} temporal pair(s) dropped: a frame has no pose")
    return TTTPlan(n, keys, lr_frames, pairs, notes)


def step_lr(cfg: TTTConfig, step: int, total_steps: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based) of ``total_steps`` (a pure function
    of the step, so a resumed run continues the same schedule)."""
    warm = min(1.0, (step + 1) / cfg.lr_warmup) if cfg.lr_warmup > 0 else 1.0
    if cfg.lr_schedule == "cosine" and total_steps > 0:
        return warm * cfg.lr * 0.5 * (1.0 + math.cos(math.pi * step / total_steps))
    return warm * cfg.lr


def plan_epoch(frames: int | Sequence[int], tpairs: list[tuple[int, int]], cfg: TTTConfig, rng: np.random.Generator) -> list[tuple[list[int], list[tuple[int, int]], list[int]]]:
    """Steps of one epoch over ``frames`` (a count ``n``: frames ``0..n-1``; or the frames of
    a window): ``(frames, temporal pairs, frames scored for LR/MS/C)``.

    The pairs (sorted by frame) are rotated by a random offset and cut into groups of
    ``pairs_per_step`` neighbouring pairs, so a group of 4 consecutive pairs touches 5
    frames (random groups would touch up to 8); the group order is shuffled.
    """
    frame_losses = any(x in cfg.losses for x in FRAME_LOSSES)
    steps = []
    seen: set[int] = set()
    if "t" in cfg.losses and tpairs:
        ordered = sorted(tpairs)
        off = int(rng.integers(0, cfg.pairs_per_step)) if len(ordered) > cfg.pairs_per_step else 0
        ordered = ordered[off:] + ordered[:off]
        groups = [ordered[k : k + cfg.pairs_per_step] for k in range(0, len(ordered), cfg.pairs_per_step)]
        for g in rng.permutation(len(groups)):
            group = groups[g]
            frames = sorted({f for p in group for f in p})
            own = [f for f in frames if cfg.frame_losses_every_step or f not in seen] if frame_losses else []
            seen.update(frames)
            steps.append((frames, group, own))
    if frame_losses:
        rest = sorted(int(f) for f in (range(frames) if isinstance(frames, int) else frames) if f not in seen)
        per = cfg.pairs_per_step + 1
        chunks = [rest[k : k + per] for k in range(0, len(rest), per)]
        for c in rng.permutation(len(chunks)) if chunks else []:
            steps.append((chunks[c], [], chunks[c]))
    return steps


def ttt_flow_cache(work_dir: str | Path, seq: StereoSequence, cfg: TTTConfig) -> FlowCache:
    """The flow cache ``work_dir/flow`` that TTT with ``cfg`` on ``seq`` reads (keys and
    source tag follow the settings, so changed settings never read stale flow)."""
    cfg = cfg.at_size_of(seq)
    return sequence_flow_cache(work_dir, seq, cfg.size, cfg.flow_preset, cfg.fb_threshold, cfg.flow_scale,
                               cfg.stereo_tol, cfg.lr_sgbm)


def window_dir(work_dir: str | Path, start: int, stop: int) -> Path:
    """``work_dir/ttt/windows/SSSSSS-EEEEEE``: checkpoint and results of the TTT window ``[start, stop)``."""
    return Path(work_dir) / "ttt" / "windows" / f"{start:06d}-{stop:06d}"
