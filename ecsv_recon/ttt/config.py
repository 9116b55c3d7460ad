"""Settings of test-time training (no torch import: the pipeline configuration embeds them).

:class:`TTTConfig` is the trainer's settings; :class:`ecsv_recon.config.Config` holds them as
its ``ttt`` section (with ``enabled``), so every value, default or not, is in ``config.yaml``
and in the ``ttt`` stage's cache key.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, fields, replace

import numpy as np

from ..errors import ConfigError

LOSS_NAMES = ("lr", "t", "ms", "c", "a", "s")
FRAME_LOSSES = ("lr", "ms", "c", "a", "s")  # scored per frame (the others per temporal pair)
FLOW_KEYS = ("losses", "joint_mask", "edge_source", "pairs", "keyframe_stride", "flow_preset", "fb_threshold",
             "flow_scale", "stereo_tol", "lr_sgbm")
"""The settings that decide which flows TTT reads and how they are computed (the flow cache's key)."""
FREEZE_MODES = ("none", "features", "coarse")
AUTOCAST_MODES = ("none", "bf16", "auto")
EDGE_SOURCES = ("d0", "stereo", "d0+stereo")
UPSAMPLE_MODES = ("bilinear", "convex")
LATER_SETTINGS_OFF: dict[str, object] = {"freeze": "none", "autocast": "none", "step_budget": 0.0,
                                         "channels_last": False, "row_crop": 1.0, "parallel_halves": False,
                                         "edge_source": "d0", "lr_warmup": 0, "upsample": "bilinear"}
"""Settings added after runs were first cached, each with the value that behaves as before it:
at that value a setting is left out of the run key and the flow stage's key, so the runs
before it keep their keys (:func:`without_later_settings_off`)."""
DEFAULT_SCALES: tuple[int, ...] = (1, 2, 4, 6, 8)
"""Gradient spacings ``h`` (pixels) of L^MS and L^C."""
EPOCHS = 20
"""The paper's epochs: what ``epochs`` None starts from."""


@dataclass
class TTTConfig:
    """Settings of one test-time-training run (paper defaults; see ``docs/depth_ttt.md``)."""

    losses: tuple[str, ...] = ("lr", "t", "ms", "c", "a")
    """Enabled losses, a subset of ``lr`` (L^LR), ``t`` (L^T), ``ms`` (L^MS), ``c`` (L^C),
    ``a`` (L^A, the D^0 anchor where no left-right match supervises; not in the paper) and
    ``s`` (L^S, edge-aware smoothness; not in the paper, off by default)."""
    w_lr: float = 1.0
    w_t: float = 1.0
    w_ms: float = 1.0
    w_c: float = 1.0
    w_a: float = 0.1
    """Weight of L^A (see :func:`ecsv_recon.ttt.losses.anchor_loss`)."""
    w_s: float = 0.1
    """Weight of L^S, the edge-aware smoothness (:func:`ecsv_recon.ttt.losses.smoothness_loss`;
    only with ``s`` among the losses)."""
    s_edge_gain: float = 10.0
    """How sharply image edges release L^S's smoothing (``g``)."""
    lam: float = 0.1
    """lambda: weight of the disparity term inside L^LR and L^T."""
    epochs: int | None = None
    """Epochs over the clip. None (the default): the paper's 20, raised on a clip too short
    to give ``min_steps`` optimiser steps in them (one step per temporal pair: fewer than
    ``min_steps / 20 + 1`` frames) to the fewest epochs that do (:meth:`epoch_count`). A
    number: exactly that many (the paper: 20)."""
    min_steps: int = 1320
    """Optimiser steps a run with ``epochs`` None takes at least: 120 epochs of a 12-frame
    clip, 27 of the 51-frame KITTI clip. The fit still improves with every step, and on a short
    clip 20 epochs are few (``docs/depth_ttt.md``, "More steps on short clips"; 660 before
    session 21, which found twice that better on every synthetic clip and on KITTI)."""
    lr: float = 1.28e-3
    """Adam learning rate. The paper's 4e-5 moves our compact net little; see
    ``docs/depth_ttt.md`` for the sweep (4e-5 .. 2.56e-3) on KITTI and synthetic GT."""
    lr_schedule: str = "constant"
    """``constant`` (the paper) or ``cosine``: the rate falls from ``lr`` to 0 over all steps
    of all epochs, ``lr * (1 + cos(pi * s / S)) / 2`` at step ``s`` of ``S``."""
    lr_warmup: int = 12
    """Optimiser steps over which the rate rises linearly from ``lr / lr_warmup`` to ``lr``
    (then ``lr_schedule`` applies); 0 = none (the paper, and the default before session 12).
    Adam's first steps move every weight by about ``lr`` whatever its gradient, which pushed
    the depth away from D^0 in the first epochs (docs/depth_ttt.md, "Warm-up")."""
    size: tuple[int, int] | None = None
    """Working resolution ``(W, H)``; None: the sequence's own size (the pipeline's input is
    already at the processing size)."""
    pairs: str = "consecutive"
    """Temporal pair scheme: ``consecutive`` or ``hierarchical``."""
    keyframe_stride: int = 1
    """TTT trains on every ``k``-th frame only (frames ``0, k, 2k, ...``; temporal pairs between
    consecutive key frames) and the adapted network then gives the depth of every frame; 1:
    every frame (the paper)."""
    pairs_per_step: int = 1
    """Temporal pairs per Adam step: 1 is the paper's step per pair. 2 neighbouring pairs
    cost 3 network passes instead of 4 and take ~0.8x the time, but fitted less well
    (KITTI photometric ratio 0.80 instead of 0.79; see ``docs/depth_ttt.md``)."""
    seed: int = 0
    device: str = "cpu"
    threads: int = 0
    """torch CPU threads during TTT; 0: half the cores this process may use (a third with
    ``parallel_halves``), at least 1. The
    loop runs a background thread (data, right-view pass) beside the main one, and at these
    image sizes a thread per core is faster than more (2-core machine: 1 thread per loop
    thread took 0.65-0.9x the time of torch's default 2). Results are bit-identical for the
    same count only; the previous count is restored afterwards."""
    memory_cache_mb: int = 1024
    """Step inputs kept in memory once read (working-size frames, decoded flows, the temporal
    masks after the joint and rigid checks, the stereo edge depth), so later epochs do not
    read, decode and check them again; the oldest are dropped beyond this many MiB (0: read
    every step). The same values either way: not part of the run key."""
    flow_preset: str = "medium"
    fb_threshold: float = 1.0
    flow_scale: float = 2.0
    """Optical flow is computed at this many times the working size (at most the input's
    size) and averaged down: finer matches than flow at the working size."""
    stereo_tol: float = 1.0
    """Row-aligned rigs: the left-right flow is checked with SGBM (tolerance in pixels,
    :func:`ecsv_recon.ttt.flow.stereo_flow`); 0 turns the stereo check off."""
    lr_sgbm: bool = True
    """With the stereo check: SGBM's matches replace the DIS left-right flow where SGBM has
    one (else DIS is only checked against them)."""
    rigid_tol: float = 0.3
    """L^T pixels must also have a flow within ``max(2 px, rigid_tol * |rigid flow|)`` of the
    flow that D^0 and the poses predict (:func:`rigid_flow_agreement`): drops moving objects
    and gross flow failures (large motion of near objects); 0 turns the check off."""
    joint_mask: bool = True
    """L^T pixels must also be consistent in the left-right flow (the paper's joint mask M)."""
    scales: tuple[int, ...] = DEFAULT_SCALES
    edge_share: float = 0.05
    """alpha: share of pixels per scale taken as edges (global quantile of D^0's gradients)."""
    edge_source: str = "d0+stereo"
    """The depth whose edges L^MS and L^C keep: ``d0`` (the paper: the network's D^0),
    ``stereo``: the left-right flow's depth ``f B / d`` (SGBM's matches, DIS elsewhere) where
    the flow is consistent, D^0 elsewhere; its edges are where the matches put them
    (:func:`ecsv_recon.ttt.step.stereo_edge_depth`); ``d0+stereo``: D^0's edge masks (so no
    edge is added where D^0 has none) with the stereo depth's gradients as L^MS's target (the
    default since session 7: sharper boundaries on the synthetic clips, KITTI as before;
    ``docs/depth_ttt.md``, Edges). L^A still holds D^0."""
    ms_alpha_floor: float = 0.02
    c_alpha_floor: float = 1.05
    contrastive: str = "hinge"
    """L^C form: ``hinge`` (keep edges at least alpha) or ``squared`` (paper's literal formula)."""
    min_disparity: float = 0.05
    """Disparities are clamped to at least this (pixels) before ``D = f B / d``."""
    frame_losses_every_step: bool = True
    """Score the frame losses (L^LR, L^MS, L^C, L^A) on every frame of every step (a frame
    in two steps counts twice per epoch), else once per epoch, in the first step that holds
    the frame. Costs a right-view pass per frame and step."""
    right_view_grad: bool = False
    """Backpropagate through the right-view depth too (the target of L^LR's disparity term).
    Off by default: the right view is then a forward pass without gradient, ~40 % less work."""
    freeze: str = "none"
    """What TTT leaves at the start weights (compact net only; see ``docs/depth_ttt.md``, Speed):
    ``none`` (the whole network adapts), ``features`` (the feature encoder is frozen and its
    features of every frame, left and right view, are computed once and reused, so a step runs
    only the cost volume, aggregation and refinement) or ``coarse`` (encoder and aggregation
    frozen: the coarse disparity of every frame is cached and a step runs only the refinement)."""
    autocast: str = "auto"
    """``none`` (float32; the default before issue 14), ``bf16``: the network's training passes (forward, backward, the
    right-view target) under ``torch.autocast`` with bfloat16 (fast on CPUs with AVX512-BF16 /
    AMX, emulated and slow on others); losses, weights and the inference after TTT stay
    float32. ``auto``: ``bf16`` where the device computes it natively (oneDNN bf16 on the CPU,
    ``torch.cuda.is_bf16_supported()``), else ``none`` (the default: on the 2-core Xeon with
    AMX-BF16 a step took 0.64x the time, KITTI photometric ratio 0.780 instead of 0.781,
    synthetic AbsRel 0.689x as before; ``docs/depth_ttt.md``, Speed)."""
    channels_last: bool = True
    """Convolutions in the channels-last memory layout during TTT (the model is converted for
    the run and back after it). Other rounding, and a larger difference between thread
    counts (see point 8 above), but bit-identical runs for the same thread count; with bf16
    on this CPU a forward + backward pass took 0.76x the time. Default since issue 14 (with
    ``parallel_halves``; quality as before: ``docs/depth_ttt.md``, Speed)."""
    step_budget: float = 0.0
    """0: ``epochs`` full epochs. > 0: at most ``step_budget * N`` optimiser steps on ``N``
    frames (the epochs' steps in order, the last epoch cut short), so the cost per frame is
    fixed whatever ``epochs`` says; ``epochs`` still bounds it."""
    parallel_halves: bool = True
    """Run the step's frames through the network as two halves on two threads, forward and
    backward (their gradients summed in a fixed order, so runs stay bit-identical for the same
    settings): uses the second core that the background thread (data, right-view pass) leaves
    idle. Other rounding than the one batched pass. CPU only (on a GPU the batch runs as one),
    and not with ``right_view_grad`` (the right-view pass is then part of the graph);
    with ``threads`` 0 each of the three loop threads gets a third of the cores."""
    upsample: str = "convex"
    """How the compact net brings its quarter-resolution disparity to full resolution during TTT:
    ``convex`` (the default since session 20): TTT first adds a learned convex-upsampling head
    that starts as bilinear (the start depth is D^0 to ~1e-5 px;
    :meth:`ecsv_recon.depth.compact.CompactStereoNet.add_convex_upsampling`) and learns it with
    the rest, so a depth step can fall inside a coarse pixel instead of ramping over several
    (better AbsRel and boundaries on seven synthetic clips, KITTI as good:
    ``docs/depth_ttt.md``, session 20); ``bilinear``: the net as trained (the paper's networks
    have no such head; ``--config paper``). Other backbones have no head to add: ``convex`` leaves
    them as they are. With ``freeze`` coarse the head is frozen at bilinear with the rest."""
    row_crop: float = 1.0
    """Share of the rows each step trains on: a random horizontal band of ``round(row_crop * H)``
    full-width rows, the same band in every frame of the step (1: whole frames, the paper).
    Rows keep the epipolar lines whole, so the stereo matching and the scale are those of the
    whole frame, at ``row_crop`` of the cost of a step (see ``docs/depth_ttt.md``, Speed)."""
    window: int = 0
    """0: one TTT run over the whole clip. > 0: windows of this many frames, each trained
    by itself from the start weights (a task per window, so a long clip can spread over
    workers) and blended across their overlaps (:mod:`ecsv_recon.ttt.windows`)."""
    window_overlap: int = 8
    """Frames that neighbouring windows share at least (at most ``window / 2``)."""

    def validate(self) -> "TTTConfig":
        bad = [x for x in self.losses if x not in LOSS_NAMES]
        if bad:
            raise ConfigError(f"losses: unknown loss(es) {', '.join(bad)}; choose from {', '.join(LOSS_NAMES)}")
        if self.epochs is not None and self.epochs < 0:
            raise ConfigError(f"epochs must be >= 0 (or null: {EPOCHS}, more on short clips), not {self.epochs}")
        if self.min_steps < 0:
            raise ConfigError(f"min_steps must be >= 0, not {self.min_steps}")
        if self.lr <= 0 or not np.isfinite(self.lr):
            raise ConfigError(f"lr (the learning rate) must be positive, not {self.lr}")
        if self.rigid_tol < 0 or self.stereo_tol < 0:
            raise ConfigError("rigid_tol and stereo_tol must be >= 0 (0 = check off)")
        if self.threads < 0:
            raise ConfigError(f"threads must be >= 0 (0 = half the cores), not {self.threads}")
        if self.memory_cache_mb < 0:
            raise ConfigError(f"memory_cache_mb must be >= 0 (0 = off), not {self.memory_cache_mb}")
        if self.keyframe_stride < 1:
            raise ConfigError(f"keyframe_stride must be >= 1, not {self.keyframe_stride}")
        if self.pairs_per_step < 1:
            raise ConfigError(f"pairs_per_step must be >= 1, not {self.pairs_per_step}")
        if not 0 < self.edge_share < 0.5:
            raise ConfigError(f"edge_share must be in (0, 0.5), not {self.edge_share}")
        if self.edge_source not in EDGE_SOURCES:
            raise ConfigError(f"edge_source must be one of {', '.join(EDGE_SOURCES)}, not {self.edge_source!r}")
        if self.contrastive not in ("hinge", "squared"):
            raise ConfigError(f"contrastive must be 'hinge' or 'squared', not {self.contrastive!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ConfigError(f"lr_schedule must be 'constant' or 'cosine', not {self.lr_schedule!r}")
        if self.lr_warmup < 0:
            raise ConfigError(f"lr_warmup must be >= 0 steps (0 = none), not {self.lr_warmup}")
        if self.size is not None and (len(self.size) != 2 or min(self.size) < 8):
            raise ConfigError(f"size must be (W, H) of at least 8 pixels each, not {self.size}")
        if self.upsample not in UPSAMPLE_MODES:
            raise ConfigError(f"upsample must be one of {', '.join(UPSAMPLE_MODES)}, not {self.upsample!r}")
        if self.freeze not in FREEZE_MODES:
            raise ConfigError(f"freeze must be one of {', '.join(FREEZE_MODES)}, not {self.freeze!r}")
        if self.autocast not in AUTOCAST_MODES:
            raise ConfigError(f"autocast must be one of {', '.join(AUTOCAST_MODES)}, not {self.autocast!r}")
        if self.step_budget < 0 or not np.isfinite(self.step_budget):
            raise ConfigError(f"step_budget must be >= 0 (0 = epochs x steps per epoch), not {self.step_budget}")
        if not 0 < self.row_crop <= 1 or not np.isfinite(self.row_crop):
            raise ConfigError(f"row_crop must be in (0, 1] (1 = whole frames), not {self.row_crop}")
        if self.row_crop < 1 and self.freeze != "none":
            raise ConfigError("row_crop < 1 needs freeze=none (the frozen parts are cached for whole frames)")
        if self.window < 0 or (self.window and self.window < 4):
            raise ConfigError(f"window must be 0 (whole clip) or at least 4 frames, not {self.window}")
        if self.window and not 0 <= 2 * self.window_overlap <= self.window:
            raise ConfigError(f"window_overlap must be in [0, window / 2] = [0, {self.window // 2}], "
                              f"not {self.window_overlap}: --set ttt.window_overlap={self.window // 2}")
        if self.pairs not in ("consecutive", "hierarchical"):
            raise ConfigError(f"pairs must be 'consecutive' or 'hierarchical', not {self.pairs!r}")
        return self

    def epoch_count(self, steps_per_epoch: int) -> int:
        """Epochs a run takes at ``steps_per_epoch`` optimiser steps per epoch: ``epochs``, or
        for None the paper's 20 raised to reach ``min_steps`` steps."""
        if self.epochs is not None:
            return self.epochs
        return max(EPOCHS, -(-self.min_steps // steps_per_epoch)) if steps_per_epoch > 0 else EPOCHS

    def at_size_of(self, seq) -> "TTTConfig":
        """This config with ``size`` set to the sequence's own size where it is None."""
        if self.size is not None:
            return self
        return replace(self, size=(int(seq.rig.width), int(seq.rig.height)))

    def key(self) -> str:
        """Hash of the settings that change the result (not the device or the thread count)."""
        d = {f.name: getattr(self, f.name) for f in fields(TTTConfig)}
        for same_result in ("device", "threads", "memory_cache_mb"):
            d.pop(same_result)
        d = without_later_settings_off(d)
        if d["epochs"] is not None:  # min_steps only acts on the default epochs (runs with a number keep their keys)
            d.pop("min_steps")
        if d["keyframe_stride"] == 1:
            d.pop("keyframe_stride")
        if not d["window"]:
            d.pop("window")
            d.pop("window_overlap")
        if "s" not in d["losses"]:
            d.pop("w_s")
            d.pop("s_edge_gain")
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]


def without_later_settings_off(settings: dict) -> dict:
    """``settings`` (name -> value) without the :data:`LATER_SETTINGS_OFF` that have their off value."""
    return {k: v for k, v in settings.items() if not (k in LATER_SETTINGS_OFF and v == LATER_SETTINGS_OFF[k])}
