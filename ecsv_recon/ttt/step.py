"""One TTT step: the data it reads (:class:`StepLoader`) and its loss (:func:`step_loss`).

Frames and conventions (see also :mod:`ecsv_recon.ttt.trainer`):
- ``Q_ji = inv(T_wc[j]) @ T_wc[i]`` maps camera ``i`` into camera ``j`` (``T_wc``:
  camera-to-world of the left camera); a temporal pair is scored in both directions.
- Right-view depth, the target of L^LR's disparity term (NOTES point 2): the backbone run
  on the flipped, swapped pair (:func:`ecsv_recon.depth.right_view_disparity`), converted
  with the right focal length, ``D_r = f_r * B / d_r``.
- The step loss is ``w_lr * mean(L^LR) + w_t * mean(L^T) + w_ms * mean(L^MS) +
  w_c * mean(L^C) + w_a * mean(L^A)`` over the items of the step.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..depth import right_view_disparity
from ..rig import StereoRig
from . import losses as L
from .config import LOSS_NAMES, TTTConfig
from .data import DepthStore, FrameReader, MemoryCache, pairs_to_tensors
from .flow import FlowCache, PairFlow
from .infer import D0_BATCH, disparity_to_depth_t


FROZEN_MODULES = {"features": ("features",),
                  "coarse": ("features", "agg_in", "agg_down", "agg_up", "agg_out", "cost_gain", "up_mask")}
"""The parts of :class:`ecsv_recon.depth.compact.CompactStereoNet` each ``freeze`` mode keeps at the start
weights (``up_mask`` only where the net upsamples convexly)."""


@dataclass
class FrozenInputs:
    """What the frozen part of the network gives for the frames of a step (see
    :attr:`TTTConfig.freeze`): ``left`` for the left-view pass, ``right`` for the right-view
    pass (the flipped, swapped pair). ``features``: each a pair ``(f_a, f_b)`` of ``(B, C, h, w)``
    features of the padded pair; ``coarse``: each a 1-tuple ``(up,)``, the upsampled coarse
    disparity ``(B, 1, H', W')`` of the padded pair."""

    mode: str
    left: tuple[torch.Tensor, ...]
    right: tuple[torch.Tensor, ...]

    def select(self, idx: list[int]) -> "FrozenInputs":
        return FrozenInputs(self.mode, tuple(t[idx] for t in self.left), tuple(t[idx] for t in self.right))


def frozen_parameters(model: torch.nn.Module, mode: str) -> list[torch.nn.Parameter]:
    """The parameters ``freeze=mode`` keeps fixed (ConfigError-free: the caller checked the model)."""
    out: list[torch.nn.Parameter] = []
    for name in FROZEN_MODULES.get(mode, ()):
        part = getattr(model, name, None)
        if part is not None:
            out += [part] if isinstance(part, torch.nn.Parameter) else list(part.parameters())
    return out


def supports_freeze(model: torch.nn.Module) -> bool:
    """Whether ``model`` exposes the split forward pass ``freeze`` needs (the compact net)."""
    return all(hasattr(model, a) for a in ("pad_pair", "pair_features", "upsampled_coarse", "refine_from_coarse",
                                           "forward_from_features"))


class FrozenStore:
    """The frozen part's outputs of every frame, computed once (from the start weights, float32,
    no gradient) into one ``.npy`` file (:class:`DepthStore`) and read back per step, so memory
    does not grow with the clip. Per frame: ``features``: 4 feature maps (left view: left,
    right; right view: flipped right, flipped left), ``coarse``: 2 upsampled coarse disparities."""

    def __init__(self, model: torch.nn.Module, mode: str, frames: FrameReader, size: tuple[int, int],
                 device: torch.device, path: Path, key: str) -> None:
        W, H = size
        m = model.PAD_MULTIPLE
        self.hp, self.wp = H + (-H) % m, W + (-W) % m
        self.mode, self.device = mode, device
        self.c = model.config.feat_channels
        shape = (4 * self.c * (self.hp // 4), self.wp // 4) if mode == "features" else (2 * self.hp, self.wp)
        self.store = DepthStore(path, (len(frames.seq), *shape))
        if not self.store.valid(key):
            self.store.write(key, self._batches(model, frames))

    @torch.no_grad()
    def _batches(self, model: torch.nn.Module, frames: FrameReader) -> Iterator[np.ndarray]:
        n = len(frames.seq)
        flip = lambda t: torch.flip(t, dims=[-1])  # noqa: E731
        for b0 in range(0, n, D0_BATCH):
            left, right = frames.tensors(list(range(b0, min(b0 + D0_BATCH, n))), self.device)
            lp, rp = model.pad_pair(left, right)
            fl, fr = model.pair_features(lp, rp)
            ql, qr = model.pad_pair(flip(right), flip(left))
            gl, gr = model.pair_features(ql, qr)
            if self.mode == "features":
                out = torch.stack([fl, fr, gl, gr], 1)
            else:
                out = torch.stack([model.upsampled_coarse(lp, rp, fl, fr), model.upsampled_coarse(ql, qr, gl, gr)], 1)
            yield out.reshape(len(left), *self.store.shape[1:]).cpu().numpy()

    def read(self, frames: list[int]) -> FrozenInputs:
        """The frozen inputs of ``frames`` on the training device."""
        a = torch.from_numpy(self.store.read(frames)).to(self.device)
        b = len(frames)
        if self.mode == "features":
            f = a.reshape(b, 4, self.c, self.hp // 4, self.wp // 4).unbind(1)
            return FrozenInputs("features", (f[0], f[1]), (f[2], f[3]))
        u = a.reshape(b, 2, 1, self.hp, self.wp).unbind(1)
        return FrozenInputs("coarse", (u[0],), (u[1],))


def resolve_autocast(autocast: str, device: torch.device) -> str:
    """``none`` or ``bf16``: :attr:`TTTConfig.autocast` on ``device`` (``auto``: ``bf16`` where native)."""
    if autocast != "auto":
        return autocast
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "none"
    try:
        return "bf16" if torch.ops.mkldnn._is_mkldnn_bf16_supported() else "none"
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return "none"


def net_context(autocast: str, device: torch.device):
    """``torch.autocast`` with bfloat16 for ``autocast="bf16"``, else nothing (thread-local:
    enter it on the thread that runs the pass)."""
    if autocast == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def left_disparity(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor,
                   frozen: FrozenInputs | None = None) -> torch.Tensor:
    """The network's left disparity ``(B, 1, H, W)``: ``model(left, right)``, or from the frozen part's outputs."""
    if frozen is None:
        return model(left, right)
    if frozen.mode == "features":
        return model.forward_from_features(left, right, *frozen.left)
    return model.refine_from_coarse(left, right, *frozen.left)


def right_disparity(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor,
                    frozen: FrozenInputs | None = None) -> torch.Tensor:
    """The right-view disparity (:func:`ecsv_recon.depth.right_view_disparity`), or from the frozen outputs."""
    if frozen is None:
        return right_view_disparity(model, left, right)
    flip = lambda t: torch.flip(t, dims=[-1])  # noqa: E731
    if frozen.mode == "features":
        return flip(model.forward_from_features(flip(right), flip(left), *frozen.right))
    return flip(model.refine_from_coarse(flip(right), flip(left), *frozen.right))


@dataclass
class StepData:
    """The inputs of one TTT step (tensors on the training device).

    ``frames`` are the step's frames (``B`` of them), ``own`` those scored by the frame
    losses (``b``), ``P`` the temporal pairs.
    """

    left: torch.Tensor  # (B, 3, H, W) frames of the step, [0, 1]
    right: torch.Tensor
    lr_flow: torch.Tensor | None = None  # (b, H, W, 2) left->right flow of the own frames, pixels
    lr_mask: torch.Tensor | None = None  # (b, H, W) bool
    t_flow: torch.Tensor | None = None  # (2P, H, W, 2) temporal flows, i->j then j->i per pair
    t_mask: torch.Tensor | None = None  # (2P, H, W) bool (joint with the LR masks if asked)
    t_Q: torch.Tensor | None = None  # (2P, 4, 4) source camera -> target camera
    d0: torch.Tensor | None = None  # (b, 1, H, W) D^0 of the own frames, metres
    edges: L.EdgeMasks | None = None
    d_edge: torch.Tensor | None = None  # (b, 1, H, W) the depth whose edges L^MS keeps; None: d0
    frozen: FrozenInputs | None = None  # the frozen part's outputs of the B frames (TTTConfig.freeze)
    row0: int = 0  # first image row of these tensors (TTTConfig.row_crop: a band of rows; H is its height)

    def crop_rows(self, y0: int, y1: int) -> "StepData":
        """The rows ``[y0, y1)`` of every map (flows and masks too; their values are unchanged:
        pixels, with ``row0`` shifted so the intrinsics can follow, :meth:`RigTensors.from_row`)."""
        if self.frozen is not None:
            raise ValueError("the frozen parts' outputs are cached for whole frames: no row band")
        band = lambda t, axis: None if t is None else t.narrow(axis, y0, y1 - y0)  # noqa: E731
        return StepData(band(self.left, 2), band(self.right, 2), band(self.lr_flow, 1), band(self.lr_mask, 1),
                        band(self.t_flow, 1), band(self.t_mask, 1), self.t_Q, band(self.d0, 2), None,
                        band(self.d_edge, 2), None, self.row0 + y0)


@dataclass
class RigTensors:
    """The working-size rig as ``(1, ...)`` tensors: ``K_l``, ``K_r`` (3x3), ``T_rl`` (4x4,
    right-from-left), and the scalars ``f_l``, ``f_r`` (pixels) and ``baseline`` (metres)."""

    K_l: torch.Tensor
    K_r: torch.Tensor
    T_rl: torch.Tensor
    f_l: float
    f_r: float
    baseline: float

    @classmethod
    def of(cls, rig: StereoRig, device: torch.device) -> "RigTensors":
        t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)[None]  # noqa: E731
        return cls(t(rig.K_left), t(rig.K_right), t(rig.T_rl), float(rig.K_left[0, 0]), float(rig.K_right[0, 0]),
                   rig.baseline)

    def from_row(self, row0: int) -> "RigTensors":
        """The rig of the image rows from ``row0`` on (a band: the principal points move up by ``row0``)."""
        if row0 == 0:
            return self
        shift = torch.eye(3, dtype=self.K_l.dtype, device=self.K_l.device)
        shift[1, 2] = -float(row0)
        return RigTensors(shift @ self.K_l, shift @ self.K_r, self.T_rl, self.f_l, self.f_r, self.baseline)


def rigid_flow_agreement(d0: torch.Tensor, flow: torch.Tensor, K: torch.Tensor, Q: torch.Tensor, rel_tol: float,
                         floor_px: float = 2.0) -> torch.Tensor:
    """Where an observed temporal flow agrees with the rigid flow of the initial depth.

    Args:
        d0: ``(B, 1, H, W)`` source depth D^0 (metres); ``flow``: ``(B, H, W, 2)`` observed
            flow source -> target (pixels); ``K``: ``(1, 3, 3)`` intrinsics (both views);
            ``Q``: ``(B, 4, 4)`` target-from-source transforms.
    Returns:
        ``(B, H, W)`` bool: in front of the target camera and
        ``|flow - rigid| <= max(floor_px, rel_tol * |rigid|)``, ``rigid`` the displacement
        that D^0 and ``Q`` give.
    """
    b, _, h, w = d0.shape
    Kb = K.expand(b, 3, 3)
    p, z = L.reproject(d0, Kb, Kb, Q)
    rigid = p - L.pixel_grid(h, w, d0.device, d0.dtype)[None]
    err = torch.linalg.norm(flow - rigid, dim=-1)
    tol = torch.clamp(rel_tol * torch.linalg.norm(rigid, dim=-1), min=floor_px)
    return (z > 0) & (err <= tol) & (d0[:, 0] > 0)


def stereo_edge_depth(d0: np.ndarray, flow_lr: np.ndarray, mask_lr: np.ndarray, focal: float, baseline: float,
                      min_disparity: float) -> np.ndarray:
    """The edge source of ``edge_source="stereo"``: ``(H, W)`` float32 metres, ``f B / d`` of the
    left-right flow's disparity ``d = -flow_x`` (rectified rig, pixels) where its mask holds and
    ``d > min_disparity``, ``d0`` elsewhere (occlusions, failed matches)."""
    disp = -flow_lr[..., 0]
    ok = mask_lr & (disp > min_disparity)
    return np.where(ok, focal * baseline / np.maximum(disp, min_disparity), d0).astype(np.float32)


class StepLoader:
    """Reads everything one step needs: its frames, the flows and masks of its pairs, D^0 of
    its frames and their edge masks (:meth:`load`). Safe to run on a background thread
    (it only reads files and the frozen D^0), one load at a time. What does not change during
    TTT (the working-size frames, the decoded flows, the temporal masks after the joint and
    rigid checks, the stereo edge depth, the edge masks of each step's frames) is kept in
    :attr:`memory` (``cfg.memory_cache_mb``)."""

    def __init__(self, cfg: TTTConfig, frames: FrameReader, flow_frames: FrameReader, cache: FlowCache,
                 read_d0: Callable[[list[int]], np.ndarray], thresholds: L.EdgeThresholds, T_wc: np.ndarray | None,
                 rig: RigTensors, device: torch.device, frozen: FrozenStore | None = None) -> None:
        self.frozen = frozen
        self.cfg, self.frames, self.flow_frames, self.cache = cfg, frames, flow_frames, cache
        self.read_d0, self.thr, self.T_wc, self.rig, self.device = read_d0, thresholds, T_wc, rig, device
        self.size = (cfg.size[1], cfg.size[0])  # (H, W); cfg.size resolved by the trainer
        self.stereo_edges = cfg.edge_source != "d0" and ("ms" in cfg.losses or "c" in cfg.losses)
        # L^A acts where the left-right flow has no match; stereo edges come from that flow
        self.lr_masks = "lr" in cfg.losses or "a" in cfg.losses or self.stereo_edges
        self.d0_losses = any(x in cfg.losses for x in ("ms", "c", "a"))  # the frame losses that read D^0
        self.memory = MemoryCache(cfg.memory_cache_mb << 20)

    def flow(self, key: str, a: int, b: int, side: str) -> PairFlow:
        """One cached pair (recomputed if its file turned out unreadable)."""

        def read() -> PairFlow:
            pf = self.cache.load(key, self.size)
            if pf is None:
                fa, fb = self.flow_frames.pair(a), self.flow_frames.pair(b)
                pf = self.cache.put(key, fa[0], fb[1] if side == "lr" else fb[0])
            return pf

        return self.memory.get(("flow", key), read)

    def q_tensor(self, i: int, j: int) -> torch.Tensor:
        """``Q_ji = inv(T_wc[j]) @ T_wc[i]``: camera ``i`` -> camera ``j``."""
        return torch.as_tensor(np.linalg.inv(self.T_wc[j]) @ self.T_wc[i], dtype=torch.float32, device=self.device)

    def temporal_masks(self, i: int, j: int, pf: PairFlow) -> np.ndarray:
        """``(2, H, W)`` bool: where L^T scores the pair ``(i, j)`` in each direction, ``i -> j``
        then ``j -> i``: the flow's forward-backward check, joint with the left-right masks
        (``joint_mask``) and the rigid-flow check against D^0 (``rigid_tol``)."""
        cfg = self.cfg
        m_ij, m_ji = pf.mask_ab, pf.mask_ba
        if cfg.joint_mask:
            m_ij = m_ij & self.flow(self.cache.key_lr(i), i, i, "lr").mask_ab
            m_ji = m_ji & self.flow(self.cache.key_lr(j), j, j, "lr").mask_ab
        masks = np.stack([m_ij, m_ji])
        if cfg.rigid_tol > 0:
            d0 = torch.from_numpy(self.read_d0([i, j]))[:, None].to(self.device)
            flows = torch.from_numpy(np.stack([pf.flow_ab, pf.flow_ba])).to(self.device)
            Q = torch.stack([self.q_tensor(i, j), self.q_tensor(j, i)])
            masks &= rigid_flow_agreement(d0, flows, self.rig.K_l, Q, cfg.rigid_tol).cpu().numpy()
        return masks

    def load(self, frames: list[int], group: list[tuple[int, int]], own: list[int],
             rows: tuple[int, int] | None = None) -> StepData:
        """The data of a step over ``frames`` with temporal pairs ``group`` and frame-loss frames
        ``own``; ``rows``: only the image rows ``[y0, y1)`` of every map (:attr:`TTTConfig.row_crop`;
        the masks are checked on the whole frames first)."""
        cfg, dev, memory = self.cfg, self.device, self.memory
        left, right = pairs_to_tensors([memory.get(("frame", i), lambda i=i: self.frames.pair(i)) for i in frames],
                                       dev)

        def lr_of(f: int) -> PairFlow:
            return self.flow(self.cache.key_lr(f), f, f, "lr")

        data = StepData(left, right, frozen=self.frozen.read(frames) if self.frozen is not None else None)
        if self.lr_masks and own:
            data.lr_flow = torch.from_numpy(np.stack([lr_of(f).flow_ab for f in own])).to(dev)
            data.lr_mask = torch.from_numpy(np.stack([lr_of(f).mask_ab for f in own])).to(dev)
        if group:
            fls, mks, Qs = [], [], []
            for i, j in group:
                pf = self.flow(self.cache.key_t(i, j), i, j, "t")
                fls += [pf.flow_ab, pf.flow_ba]
                mks.append(memory.get(("t-masks", i, j), lambda i=i, j=j, pf=pf: self.temporal_masks(i, j, pf)))
                Qs += [self.q_tensor(i, j), self.q_tensor(j, i)]
            data.t_flow = torch.from_numpy(np.stack(fls)).to(dev)
            data.t_mask = torch.from_numpy(np.concatenate(mks)).to(dev)
            data.t_Q = torch.stack(Qs)
        if own and self.d0_losses:
            d0_maps = self.read_d0(own)  # (b, H, W) numpy
            data.d0 = torch.from_numpy(d0_maps)[:, None].to(dev)
            if self.stereo_edges:
                rig = self.rig
                data.d_edge = torch.from_numpy(np.stack([memory.get(("edge-depth", f), lambda k=k, f=f: stereo_edge_depth(
                    d0_maps[k], lr_of(f).flow_ab, lr_of(f).mask_ab, rig.f_l, rig.baseline, cfg.min_disparity))
                    for k, f in enumerate(own)]))[:, None].to(dev)
        if rows is not None:
            data = data.crop_rows(*rows)
        if data.d0 is not None:
            masks_of = data.d_edge if data.d_edge is not None and cfg.edge_source == "stereo" else data.d0
            make = lambda: L.edge_masks(masks_of, self.thr)  # noqa: E731
            data.edges = make() if rows is not None else memory.get(("edges", tuple(own)), make)
        return data


def right_view_target(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor,
                      frozen: FrozenInputs | None = None, autocast: str = "none") -> torch.Tensor:
    """Right-view disparity without gradient (grad and autocast modes are per thread: call it on
    the thread that uses it); ``frozen``: the frozen part's outputs of these frames."""
    with torch.no_grad(), net_context(autocast, left.device):
        return right_disparity(model, left, right, frozen).float()


def frame_halves(n: int) -> list[slice]:
    """The step's ``n`` frames cut into (at most) two runs of the network, first half first."""
    return [slice(0, n)] if n < 2 else [slice(0, (n + 1) // 2), slice((n + 1) // 2, n)]


def split_disparity(model: torch.nn.Module, cfg: TTTConfig, data: StepData,
                    twin: Executor) -> list[torch.Tensor]:
    """The left disparities of the step's frames as two network runs, the second half's on
    ``twin`` (another thread, beside this one): ``[(b1, 1, H, W), (b2, 1, H, W)]``, each with its
    own graph, so their backward passes can run side by side too (:func:`split_gradients`)."""

    def run(part: slice) -> torch.Tensor:
        frozen = data.frozen.select(list(range(len(data.left)))[part]) if data.frozen is not None else None
        with net_context(cfg.autocast, data.left.device):
            return left_disparity(model, data.left[part], data.right[part], frozen).float()

    halves = frame_halves(len(data.left))
    second = twin.submit(run, halves[1]) if len(halves) > 1 else None
    return [run(halves[0])] + ([second.result()] if second is not None else [])


def split_gradients(outer: list[torch.Tensor | None], parts: list[torch.Tensor], params: list[torch.nn.Parameter],
                    twin: Executor) -> list[torch.Tensor | None]:
    """``d loss / d params`` through the network runs ``parts`` (:func:`split_disparity`) from the
    loss's gradient ``outer`` at each run's output (:func:`split_step_loss`): each run's backward
    pass on its own thread, summed in a fixed order (so the result does not depend on which
    thread finished first); None for a parameter no run reaches."""

    def back(k: int) -> tuple[torch.Tensor | None, ...]:
        if outer[k] is None:
            return (None,) * len(params)
        return torch.autograd.grad(parts[k], params, outer[k], allow_unused=True)

    second = twin.submit(back, 1) if len(parts) > 1 else None
    grads = [back(0)] + ([second.result()] if second is not None else [])
    out: list[torch.Tensor | None] = []
    for per_run in zip(*grads):
        got = [g for g in per_run if g is not None]
        out.append(None if not got else got[0] if len(got) == 1 else got[0] + got[1])
    return out


TEMPORAL_TERMS = frozenset({"t"})
"""The loss terms of a step's temporal pairs; the others are its frames' (:func:`split_step_loss`)."""


def split_step_loss(model: torch.nn.Module, cfg: TTTConfig, rig: RigTensors, data: StepData,
                    frames: list[int], group: list[tuple[int, int]], own: list[int],
                    right_target: Callable[[], torch.Tensor] | None, parts: list[torch.Tensor],
                    twin: Executor) -> tuple[torch.Tensor, dict[str, torch.Tensor], list[torch.Tensor | None]]:
    """:func:`step_loss` of the network runs ``parts`` (:func:`split_disparity`) and its gradient
    at each run's output, the temporal terms on this thread and the frame terms on ``twin``,
    side by side (each thread its own graph from ``parts`` on); their gradients are summed in a
    fixed order, the loss and its parts are those of :func:`step_loss`. Returns ``(loss, loss
    parts, [d loss / d part])`` for :func:`split_gradients`."""

    def terms(only: frozenset[str]) -> tuple[dict[str, torch.Tensor], tuple[torch.Tensor | None, ...]]:
        loss, got = step_loss(model, cfg, rig, data, frames, group, own, right_target, torch.cat(parts), only)
        grads = (torch.autograd.grad(loss, parts, allow_unused=True) if loss.requires_grad
                 else (None,) * len(parts))
        return got, grads

    frame_terms = frozenset(cfg.losses) - TEMPORAL_TERMS
    second = twin.submit(terms, frame_terms)
    got_t, grad_t = terms(TEMPORAL_TERMS) if group else ({}, (None,) * len(parts))
    got_f, grad_f = second.result()
    got = {**got_t, **got_f}
    parts_in_order = {k: got[k] for k in LOSS_NAMES if k in got}
    loss = weighted_sum(cfg, {k: v.detach() for k, v in parts_in_order.items()}, parts[0].new_zeros(()))
    outer = [None if a is None and b is None else a if b is None else b if a is None else a + b
             for a, b in zip(grad_t, grad_f)]
    return loss, parts_in_order, outer


def weighted_sum(cfg: TTTConfig, parts: dict[str, torch.Tensor], zero: torch.Tensor) -> torch.Tensor:
    """``zero + sum_k w_k parts[k]`` over the loss names in :data:`LOSS_NAMES` order (the float
    addition order every step uses)."""
    weights = {"lr": cfg.w_lr, "t": cfg.w_t, "ms": cfg.w_ms, "c": cfg.w_c, "a": cfg.w_a, "s": cfg.w_s}
    loss = zero
    for k in LOSS_NAMES:
        if k in parts:
            loss = loss + weights[k] * parts[k]
    return loss


def step_loss(model: torch.nn.Module, cfg: TTTConfig, rig: RigTensors, data: StepData,
              frames: list[int], group: list[tuple[int, int]], own: list[int],
              right_target: Callable[[], torch.Tensor] | None = None,
              disparity: torch.Tensor | None = None,
              only: frozenset[str] | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The weighted loss of one step and its parts (each the mean over the step's items).

    Args:
        data: from :meth:`StepLoader.load` for ``frames``, ``group``, ``own``.
        right_target: returns the right-view disparity ``(b, 1, H, W)`` of the own frames
            (a target without gradient, e.g. a background job's result), called after the
            forward pass; None: computed here, with gradient.
        disparity: the network's left disparity ``(B, 1, H, W)`` of the step's frames, already
            computed (e.g. :func:`split_disparity`); None: computed here.
        only: just these of ``cfg.losses`` (the others are left out of the sum and the parts).
    """
    if only is not None:
        cfg = replace(cfg, losses=tuple(x for x in cfg.losses if x in only))
    idx = {f: k for k, f in enumerate(frames)}
    own_idx = [idx[f] for f in own]
    rig = rig.from_row(data.row0)
    if disparity is not None:
        disp = disparity
    else:
        with net_context(cfg.autocast, data.left.device):
            disp = left_disparity(model, data.left, data.right, data.frozen).float()
    depth = disparity_to_depth_t(disp, rig.f_l, rig.baseline, cfg.min_disparity)
    terms: dict[str, list[torch.Tensor]] = {}
    if "lr" in cfg.losses and own:
        if right_target is not None:
            disp_r = right_target()
        else:
            frozen_own = data.frozen.select(own_idx) if data.frozen is not None else None
            with net_context(cfg.autocast, data.left.device):
                disp_r = right_disparity(model, data.left[own_idx], data.right[own_idx], frozen_own).float()
        depth_r = disparity_to_depth_t(disp_r, rig.f_r, rig.baseline, cfg.min_disparity)
        b = len(own)
        terms["lr"] = [L.pair_loss(depth[own_idx], depth_r, data.lr_flow, data.lr_mask, rig.K_l.expand(b, 3, 3),
                                   rig.K_r.expand(b, 3, 3), rig.T_rl.expand(b, 4, 4), cfg.lam).loss]
    if group and "t" in cfg.losses:
        src = [idx[a] for i, j in group for a in (i, j)]
        tgt = [idx[c] for i, j in group for c in (j, i)]
        b = len(src)
        terms["t"] = [L.pair_loss(depth[src], depth[tgt], data.t_flow, data.t_mask, rig.K_l.expand(b, 3, 3),
                                  rig.K_l.expand(b, 3, 3), data.t_Q, cfg.lam).loss]
    if own and data.d0 is not None:
        d_own = depth[own_idx]
        if "ms" in cfg.losses:
            target = data.d_edge if data.d_edge is not None else data.d0
            terms["ms"] = [L.ms_gradient_loss(d_own, target, data.edges)]
        if "c" in cfg.losses:
            terms["c"] = [L.contrastive_loss(d_own, data.edges, cfg.contrastive)]
        if "a" in cfg.losses:
            terms["a"] = [L.anchor_loss(d_own, data.d0, ~data.lr_mask, rig.f_l)]
    if own and "s" in cfg.losses:
        terms["s"] = [L.smoothness_loss(disp[own_idx], data.left[own_idx], cfg.s_edge_gain)]
    parts = {k: torch.cat(terms[k]).mean() for k in LOSS_NAMES if k in terms}  # L^S last
    return weighted_sum(cfg, parts, depth.new_zeros(())), parts
