"""Test-time training (TTT) of a stereo backbone on one sequence: the loop and its checkpoints.

:func:`run_ttt` computes the flows of its plan (:func:`ecsv_recon.ttt.plan.ttt_plan`) into
the disk cache ``work_dir/flow`` (the pipeline's ``flow`` stage usually did this already),
takes the frozen initial depth ``D^0`` (from the caller, or predicted a batch at a time
into ``work_dir/ttt/d0.npy``), fixes the sequence-wide edge thresholds from it
(:mod:`ecsv_recon.ttt.edges`), then optimises the enabled losses with Adam for ``epochs``
epochs (:func:`ecsv_recon.ttt.step.step_loss`), writing a checkpoint after every epoch.
A rerun with the same settings, start weights and sequence resumes after the last one.

Memory: each step reads its frames (a small LRU), the flow files of its pairs and the
``D^0`` maps of its frames; peak memory follows ``pairs_per_step`` and the resolution, not
the clip's length.

Convention
----------
- Depth ``D = f * B / d`` (metres) from the backbone's left disparity ``d`` at the working
  resolution (:mod:`ecsv_recon.ttt.infer`); poses ``T_wc`` are camera-to-world of the left
  camera, frames with a non-finite pose are left out of L^T (they keep the frame losses).
- A step is a group of ``pairs_per_step`` neighbouring temporal pairs and the frames they
  touch (:func:`ecsv_recon.ttt.plan.plan_epoch`); every frame's depth is computed once per
  step and reused by all its pairs.
- The model runs in ``eval()`` mode during TTT (no batch statistics, no dropout); the
  gradients still flow to every parameter.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError, InputError
from ..io.atomic import atomic_path
from ..progress import NullProgress, Progress
from ..sequence import StereoSequence
from .config import LOSS_NAMES, TTTConfig
from .data import DepthStore, FrameReader, MapSequence, check_poses
from .edges import streaming_edge_share, streaming_edge_thresholds
from .flow import precompute_flows
from .infer import initial_depth_batches, torch_threads, weights_fingerprint
from .plan import plan_epoch, step_lr, ttt_flow_cache, ttt_plan, window_dir
from .step import (FrozenStore, RigTensors, StepLoader, frozen_parameters, resolve_autocast, right_view_target,
                   split_disparity, split_gradients, split_step_loss, step_loss, stereo_edge_depth, supports_freeze)

D0Reader = Callable[[list[int]], np.ndarray]
"""``read(frames) -> (len(frames), H, W)`` float32 D^0 maps (metres, working size)."""


@dataclass
class TTTResult:
    """What :func:`run_ttt` returns.

    ``epochs``: one dict per epoch (``epoch``, ``loss``, ``lr``/``t``/``ms``/``c``/``a`` means,
    ``steps``, ``skipped``, ``seconds``). ``d0``: the ``N`` initial depth maps ``(H, W)``
    float32, read as they are indexed (a memory map of ``work_dir/ttt/d0.npy``, or the
    caller's maps). ``state_dict``: the final weights (CPU tensors).
    """

    epochs: list[dict]
    skipped_steps: int
    timings: dict[str, float]
    state_dict: dict
    d0: Sequence[np.ndarray]
    temporal_pairs: list[tuple[int, int]]
    edge_share: dict[int, tuple[float, float]]
    resumed_from: int | None = None
    notes: list[str] = field(default_factory=list)


def _cpu_count() -> int:
    """CPU cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_ttt(
    seq: StereoSequence,
    T_wc: np.ndarray | None,
    model: torch.nn.Module,
    config: TTTConfig,
    work_dir: str | Path,
    progress: Progress | None = None,
    flow_seq: StereoSequence | None = None,
    d0: D0Reader | None = None,
    resume_tag: str = "",
    window: tuple[int, int] | None = None,
) -> TTTResult:
    """Fine-tune ``model`` in place on ``seq`` with the losses of ``config``.

    Args:
        seq: the stereo sequence (its rig is used, scaled to ``config.size``; None: its size).
        T_wc: ``(N, 4, 4)`` camera-to-world poses of the left camera (NaN rows = unknown);
            required when ``"t"`` is among the losses.
        model: a backbone (``forward(left, right) -> (B, 1, H, W)`` left disparity).
        work_dir: run folder; ``flow/`` and ``ttt/`` (D^0, checkpoints) go below it.
        progress: receives ``start("ttt", total_steps)`` and ``advance(loss=...)``.
        flow_seq: the same frames at a higher resolution (e.g. the source of a resized
            sequence), used for the optical flow (:attr:`TTTConfig.flow_scale`); default ``seq``.
        d0: the initial depth of ``model``'s start weights at the working size, as the
            pipeline's depth stage stored it (:func:`ecsv_recon.ttt.infer.initial_depth_batches`);
            None: predicted here into ``work_dir/ttt/d0.npy``.
        resume_tag: part of the checkpoint's key besides the settings, start weights and
            sequence (e.g. a digest of the poses and flows): a checkpoint with another tag is
            not resumed.
        window: train on frames ``[start, stop)`` only (:mod:`ecsv_recon.ttt.windows`):
            their frame losses and the temporal pairs inside, edge thresholds from their
            D^0, the checkpoint in ``work_dir/ttt/windows/SSSSSS-EEEEEE/``; None: all frames.

    Returns:
        :class:`TTTResult`. An existing checkpoint for the same settings and sequence is
        resumed at the next epoch. A step whose loss or gradient is not finite is skipped
        (no optimiser step) and counted in ``skipped_steps``.
    """
    cfg = config.at_size_of(seq).validate()
    if cfg.autocast == "auto":  # the mode this device computes natively (the run key follows it)
        cfg = replace(cfg, autocast=resolve_autocast(cfg.autocast, torch.device(cfg.device)))
    loop_threads = 3 if cfg.parallel_halves else 2  # this one, the background one (and the twin)
    with torch_threads(cfg.threads or max(1, _cpu_count() // loop_threads)):
        return _TTTRun(seq, T_wc, model, cfg, Path(work_dir), progress or NullProgress(), flow_seq,
                       window).run(d0, resume_tag)


def row_bands(cfg: TTTConfig, epoch: int, steps: int) -> list[tuple[int, int] | None]:
    """The image rows ``[y0, y1)`` each of an epoch's ``steps`` trains on (:attr:`TTTConfig.row_crop`;
    None: whole frames): bands of ``round(row_crop * H)`` rows (at least 8) starting at a
    uniformly random row, a pure function of the seed and the epoch (so a resumed run draws the same)."""
    H = cfg.size[1]
    h = min(H, max(8, round(cfg.row_crop * H)))
    if h >= H:
        return [None] * steps
    starts = np.random.default_rng([cfg.seed, epoch, 1]).integers(0, H - h + 1, size=steps)
    return [(int(y0), int(y0) + h) for y0 in starts]


def budget_plans(plans: list[list], budget: int) -> list[list]:
    """The epochs' step lists ``plans`` cut to ``budget`` steps in all (in order; the last
    epoch kept is cut short, later ones dropped)."""
    out, left = [], budget
    for p in plans:
        if left <= 0:
            break
        out.append(p[:left])
        left -= len(out[-1])
    return out


class _Checkpoint:
    """``work_dir/ttt/checkpoint.pt``: weights, optimiser, history after an epoch, for one run key."""

    def __init__(self, path: Path, key: str) -> None:
        self.path, self.key = path, key

    def resume(self, model: torch.nn.Module, optim: torch.optim.Optimizer, device) -> tuple[int, list[dict], int] | None:
        """Load a matching checkpoint into ``model`` and ``optim``: ``(next epoch, history,
        skipped steps)``, or None (no checkpoint, another run's, or unreadable)."""
        if not self.path.is_file():
            return None
        try:
            ck = torch.load(self.path, map_location=device, weights_only=False)
        except Exception:  # noqa: BLE001 - an unreadable checkpoint is ignored and overwritten
            return None
        if ck.get("key") != self.key:
            return None
        model.load_state_dict(ck["model"])
        optim.load_state_dict(ck["optim"])
        return int(ck["epoch"]) + 1, list(ck["history"]), int(ck.get("skipped", 0))

    def save(self, epoch: int, model: torch.nn.Module, optim: torch.optim.Optimizer, history: list[dict],
             skipped: int) -> None:
        with atomic_path(self.path) as tmp:
            torch.save({"key": self.key, "epoch": epoch, "model": model.state_dict(), "optim": optim.state_dict(),
                        "history": history, "skipped": skipped}, tmp)


class _TTTRun:
    """One call of :func:`run_ttt` (``cfg`` validated, its size resolved)."""

    def __init__(self, seq: StereoSequence, T_wc: np.ndarray | None, model: torch.nn.Module, cfg: TTTConfig,
                 work_dir: Path, progress: Progress, flow_seq: StereoSequence | None,
                 window: tuple[int, int] | None = None) -> None:
        n = len(seq)
        if n == 0:
            raise InputError("sequence has no frames", seq.root)
        start, stop = window if window is not None else (0, n)
        if not 0 <= start < stop <= n:
            raise ValueError(f"window {window} is not inside the sequence's {n} frames")
        if "t" in cfg.losses:
            if T_wc is None:
                raise InputError("the temporal loss needs poses (give poses or drop 't' from the losses)", seq.root)
            T_wc = check_poses(T_wc, n)
        self.seq, self.T_wc, self.model, self.cfg, self.work_dir, self.progress = seq, T_wc, model, cfg, work_dir, progress
        self.n = n
        self.device = torch.device(cfg.device)
        self.rig = seq.rig.scaled(*cfg.size)
        self.frames = FrameReader(seq, cfg.size, capacity=2 * (cfg.pairs_per_step + 1) + 2)
        self.flow_frames = FrameReader(flow_seq if flow_seq is not None else seq, None, capacity=4)
        if cfg.freeze != "none" and not supports_freeze(model):
            raise ConfigError(f"ttt.freeze={cfg.freeze} needs the compact backbone (a split forward pass); "
                              f"{type(model).__name__} has none: use freeze=none")
        if len(self.flow_frames.seq) != n:
            raise ValueError(f"flow_seq has {len(self.flow_frames.seq)} frames, the sequence {n}")
        self.timings: dict[str, float] = {}
        self.window = range(start, stop)
        self.plan = ttt_plan(n, T_wc, cfg).within(start, stop)
        self.cache = ttt_flow_cache(work_dir, seq, cfg)
        self.ckpt_dir = work_dir / "ttt" if window is None else window_dir(work_dir, start, stop)
        # a GPU runs one batch faster; with right_view_grad the right-view pass is in the graph too
        self.halves = cfg.parallel_halves and self.device.type == "cpu" and not cfg.right_view_grad

    def run(self, d0: D0Reader | None, resume_tag: str = "") -> TTTResult:
        cfg, model = self.cfg, self.model
        torch.manual_seed(cfg.seed)
        t0 = time.perf_counter()
        precompute_flows(self.cache, self.flow_frames.pair, self.n, self.plan.needs_lr, self.plan.temporal_pairs,
                         lr_frames=self.plan.lr_frames)
        self.timings["flow_s"] = time.perf_counter() - t0
        self.timings["flow_cache_hits"] = float(self.cache.hits)
        model.eval()
        clip_key = f"{cfg.key()}|{weights_fingerprint(model)}|{self.seq.root}|{self.n}" + (f"|{resume_tag}" if resume_tag else "")
        run_key = clip_key if len(self.window) == self.n else f"{clip_key}|window {self.window.start}-{self.window.stop}"
        t0 = time.perf_counter()
        read_d0, d0_maps = self._initial_depth(d0, clip_key)  # one D^0 store for every window of the clip
        self.timings["d0_s"] = time.perf_counter() - t0
        if cfg.upsample == "convex" and hasattr(model, "add_convex_upsampling"):  # the compact net; after D^0
            model.add_convex_upsampling(cfg.seed)  # and the key, both of the start weights
        t0 = time.perf_counter()
        s0 = self.window.start
        read_window = lambda frames: read_d0([s0 + f for f in frames])  # noqa: E731 - the window's maps, 0-based
        read_edges = self._stereo_edge_reader(read_window) if cfg.edge_source == "stereo" else read_window
        thr = streaming_edge_thresholds(read_edges, len(self.window), cfg.scales, cfg.edge_share,
                                        cfg.ms_alpha_floor, cfg.c_alpha_floor)
        edge_share = streaming_edge_share(read_edges, len(self.window), thr)
        self.timings["edges_s"] = time.perf_counter() - t0
        rig_t = RigTensors.of(self.rig, self.device)
        frozen = frozen_parameters(model, cfg.freeze)
        was = [p.requires_grad for p in frozen]
        try:
            if cfg.channels_last:
                model.to(memory_format=torch.channels_last)
            for p in frozen:
                p.requires_grad_(False)
            store = None
            if cfg.freeze != "none":
                t0 = time.perf_counter()
                store = FrozenStore(model, cfg.freeze, self.frames, cfg.size, self.device,
                                    self.work_dir / "ttt" / f"frozen-{cfg.freeze}.npy", run_key)
                self.timings["frozen_s"] = time.perf_counter() - t0
            loader = StepLoader(cfg, self.frames, self.flow_frames, self.cache, read_d0, thr, self.T_wc, rig_t,
                                self.device, store)
            history, skipped, resumed_from = self._train(loader, rig_t,
                                                         _Checkpoint(self.ckpt_dir / "checkpoint.pt", run_key))
        finally:
            for p, w in zip(frozen, was):
                p.requires_grad_(w)
            if cfg.channels_last:
                model.to(memory_format=torch.contiguous_format)
        self.timings["read_frames_s"] = self.frames.seconds
        if skipped:
            self.progress.warn(f"{skipped} TTT step(s) skipped: non-finite loss or gradient")
        state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        return TTTResult(history, skipped, self.timings, state, d0_maps, self.plan.temporal_pairs, edge_share,
                         resumed_from, list(self.plan.notes))

    def _stereo_edge_reader(self, read_window: D0Reader) -> D0Reader:
        """``read(frames)`` of the window's :func:`ecsv_recon.ttt.step.stereo_edge_depth` maps (the
        edge source of ``edge_source="stereo"``), from D^0 and the cached left-right flows."""
        W, H = self.cfg.size
        f, b, s0 = float(self.rig.K_left[0, 0]), self.rig.baseline, self.window.start

        def read(frames: list[int]) -> np.ndarray:
            out = read_window(frames).copy()
            for k, i in enumerate(frames):
                pf = self.cache.load(self.cache.key_lr(s0 + i), (H, W))
                if pf is not None:
                    out[k] = stereo_edge_depth(out[k], pf.flow_ab, pf.mask_ab, f, b, self.cfg.min_disparity)
            return out

        return read

    def _initial_depth(self, d0: D0Reader | None, run_key: str) -> tuple[D0Reader, Sequence[np.ndarray]]:
        """(reader, maps) of D^0: the caller's, or the store ``work_dir/ttt/d0.npy`` (filled if stale)."""
        if d0 is not None:
            return d0, MapSequence(self.n, lambda i: d0([i])[0])
        W, H = self.cfg.size
        store = DepthStore(self.work_dir / "ttt" / "d0.npy", (self.n, H, W))
        if not store.valid(run_key):
            store.write(run_key, initial_depth_batches(self.model, self.frames, self.rig, self.device,
                                                       self.cfg.min_disparity))
        return store.read, store.array()

    def _train(self, loader: StepLoader, rig_t: RigTensors, ckpt: _Checkpoint) -> tuple[list[dict], int, int | None]:
        """All epochs after the last checkpoint: ``(history, skipped steps, resumed-from epoch)``."""
        cfg, model = self.cfg, self.model
        optim = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        resumed = ckpt.resume(model, optim, self.device)
        start_epoch, history, skipped_total = resumed if resumed else (0, [], 0)

        def plan(e: int) -> list:
            return plan_epoch(self.plan.frames, self.plan.temporal_pairs, cfg, np.random.default_rng([cfg.seed, e]))

        first = plan(0)  # its length sets the epochs when they are None (at least min_steps steps)
        n_epochs = cfg.epoch_count(len(first))
        plans = [first, *(plan(e) for e in range(1, n_epochs))][:n_epochs]
        if cfg.step_budget > 0:
            plans = budget_plans(plans, max(1, round(cfg.step_budget * len(self.window))))
        all_steps = sum(len(p) for p in plans)
        global_step = sum(len(p) for p in plans[:start_epoch])
        self.progress.start("ttt", total=sum(len(p) for p in plans[start_epoch:]))
        t_train = time.perf_counter()
        # One background thread reads the next step's data and computes the right-view targets
        # while this step's forward and backward pass run (the weights only change after both).
        prefetch = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ttt-prefetch")
        # parallel_halves: the second half of each step's frames runs through the net on this thread
        twin = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ttt-twin")
        try:
            for epoch in range(start_epoch, len(plans)):
                rec = self._epoch(epoch, plans[epoch], loader, rig_t, optim, (prefetch, twin), global_step,
                                  all_steps)
                global_step += len(plans[epoch])
                history.append(rec)
                skipped_total += rec["skipped"]
                ckpt.save(epoch, model, optim, history, skipped_total)
        finally:
            prefetch.shutdown(wait=True, cancel_futures=True)
            twin.shutdown(wait=True, cancel_futures=True)
        self.progress.end()
        self.timings["train_s"] = time.perf_counter() - t_train
        return history, skipped_total, (start_epoch if resumed else None)

    def _epoch(self, epoch: int, plan: list, loader: StepLoader, rig_t: RigTensors, optim: torch.optim.Optimizer,
               pools: tuple[ThreadPoolExecutor, ThreadPoolExecutor], global_step: int, all_steps: int) -> dict:
        """One epoch of steps ``plan`` (from :func:`plan_epoch`); returns its history record.
        ``pools``: the background thread (data, right-view targets) and the twin (``parallel_halves``)."""
        cfg, model = self.cfg, self.model
        prefetch, twin = pools
        params = [p for p in model.parameters() if p.requires_grad]
        torch.manual_seed(cfg.seed * 1000 + epoch)
        te = time.perf_counter()
        sums = {k: 0.0 for k in ("loss", *LOSS_NAMES)}
        counts = {k: 0 for k in sums}
        skipped = 0
        bands = row_bands(cfg, epoch, len(plan))
        nxt = prefetch.submit(loader.load, *plan[0], bands[0]) if plan else None
        for k_step, (frames, group, own) in enumerate(plan):
            data = nxt.result()
            right_job = None
            if "lr" in cfg.losses and own and not cfg.right_view_grad:
                # the right-view target (no gradient) runs beside this step's forward pass
                own_idx = [frames.index(f) for f in own]
                right_job = prefetch.submit(right_view_target, model, data.left[own_idx], data.right[own_idx],
                                            data.frozen.select(own_idx) if data.frozen is not None else None,
                                            cfg.autocast)
            nxt = prefetch.submit(loader.load, *plan[k_step + 1], bands[k_step + 1]) if k_step + 1 < len(plan) else None
            right = right_job.result if right_job is not None else None
            optim.zero_grad(set_to_none=True)
            if self.halves:  # forward, loss and backward each on two threads
                halves = split_disparity(model, cfg, data, twin)
                loss, parts, outer = split_step_loss(model, cfg, rig_t, data, frames, group, own, right,
                                                     halves, twin)
                ok = bool(torch.isfinite(loss)) and any(g is not None for g in outer)
                if ok:
                    for p, g in zip(params, split_gradients(outer, halves, params, twin)):
                        p.grad = g
            else:
                loss, parts = step_loss(model, cfg, rig_t, data, frames, group, own, right)
                ok = bool(torch.isfinite(loss)) and loss.requires_grad
                if ok:
                    loss.backward()
            if ok:
                ok = all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params)
            if ok:
                for group_ in optim.param_groups:
                    group_["lr"] = step_lr(cfg, global_step + k_step, all_steps)
                optim.step()
                sums["loss"] += float(loss.detach())
                counts["loss"] += 1
                for k, v in parts.items():
                    sums[k] += float(v.detach())
                    counts[k] += 1
            else:
                optim.zero_grad(set_to_none=True)
                skipped += 1
            self.progress.advance(1, epoch=epoch + 1, loss=float(loss.detach()) if ok else float("nan"))
        rec = {"epoch": epoch + 1, "steps": len(plan), "skipped": skipped, "seconds": time.perf_counter() - te}
        for k in sums:
            rec[k] = sums[k] / counts[k] if counts[k] else None
        return rec
