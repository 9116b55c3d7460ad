"""Test-time training (TTT) of a stereo backbone on one sequence, and depth inference.

Pipeline (:func:`run_ttt`): compute DIS flow and consistency masks for the left-right pairs
and the temporal pairs once into the disk cache ``work_dir/flow`` (one npz per pair; the
pipeline's ``flow`` stage usually did this already), predict the initial depth ``D^0`` with
the frozen starting weights a batch of 4 frames at a time into ``work_dir/ttt/d0.npy``
(uncompressed ``(N, H, W)`` float32, key and shape in ``d0.json``), fix the sequence-wide
edge thresholds from ``D^0`` in a streaming pass, then optimise the enabled losses with
Adam for ``epochs`` epochs, writing a checkpoint after every epoch.

Memory
------
Nothing per frame is held for the whole sequence: each step reads its frames (uint8, a
small LRU of :class:`FrameReader`), the flow files of its pairs, the ``D^0`` maps of its
frames (:class:`DepthStore`, a seek and a read) and computes their edge masks on the spot.
Peak memory thus follows the step size (``pairs_per_step``) and the resolution, not ``N``.
The edge thresholds are sequence-wide quantiles (``1 - edge_share`` of ``|g_h[D^0]|`` and
``1 - edge_share / 2`` of the ratio gradients, with floors; see
:func:`ecsv_recon.ttt.losses.edge_thresholds`). They come from a bounded, seeded sample
(:func:`streaming_edge_thresholds`): per frame, scale and statistic all finite values when
there are at most ``max(256, 500000 // N)`` of them, else that many drawn without
replacement with ``numpy.random.default_rng([0, frame, h, stat])``. Short clips thus get
the exact quantile; long ones a deterministic estimate from at most 500 000 values per
scale (rank error ~3e-4 at the 95 % quantile). ``edge_share`` in the result is the exact
selected share, accumulated in a second streaming pass.

Convention
----------
- Depth ``D = f * B / d`` (metres) from the backbone's left disparity ``d`` at the working
  resolution, ``f`` the scaled left focal length, ``B`` the baseline.
- Right-view depth (for the disparity term of L^LR, NOTES point 2): the backbone run on the
  horizontally flipped, swapped pair, ``d_r = flip(net(flip(R), flip(L)))``, converted with
  the right focal length: ``D_r = f_r * B / d_r``. Flipping turns the right view into a
  "left" view whose matches lie to its left, which is what the network was trained on.
  By default it is a target without gradient (``right_view_grad=False``).
- ``Q_ij = inv(T_wc[j]) @ T_wc[i]`` maps camera ``i`` into camera ``j``; a temporal pair is
  scored in both directions (``i -> j`` and ``j -> i``). Frames with a non-finite pose are
  left out of L^T (they still get the frame losses L^LR, L^MS, L^C and L^A).
- A step is a group of ``pairs_per_step`` neighbouring temporal pairs (group order shuffled
  with the seed each epoch) and the frames they touch: every frame's depth is computed once
  per step and reused by all its pairs. Each frame of a step gets its L^LR, L^MS, L^C, L^A
  (``frame_losses_every_step``, default; with 1 pair per step that is the paper's sum over
  the left-right and temporal pairs, a step per temporal pair), or each frame only once per
  epoch, in the first step that contains it. The step loss is ``w_lr * mean(L^LR) +
  w_t * mean(L^T) + w_ms * mean(L^MS) + w_c * mean(L^C) + w_a * mean(L^A)`` over the items
  of the step.
- The model runs in ``eval()`` mode during TTT (no batch statistics, no dropout); the
  gradients still flow to every parameter.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError, InputError
from ..io.atomic import atomic_path, atomic_write_text
from ..io.images import to_rgb
from ..progress import NullProgress, Progress
from ..rig import StereoRig
from ..sequence import StereoSequence
from . import losses as L
from .flow import FlowCache, PairFlow, make_pairs, precompute_flows, resize_image, sequence_flow_cache

LOSS_NAMES = ("lr", "t", "ms", "c", "a")
FRAME_LOSSES = ("lr", "ms", "c", "a")  # scored per frame (the others per temporal pair)


@dataclass
class TTTConfig:
    """Settings of one test-time-training run (paper defaults; see ``docs/depth_ttt.md``)."""

    losses: tuple[str, ...] = ("lr", "t", "ms", "c", "a")
    """Enabled losses, a subset of ``lr`` (L^LR), ``t`` (L^T), ``ms`` (L^MS), ``c`` (L^C)
    and ``a`` (L^A, the D^0 anchor where no left-right match supervises; not in the paper)."""
    w_lr: float = 1.0
    w_t: float = 1.0
    w_ms: float = 1.0
    w_c: float = 1.0
    w_a: float = 0.1
    """Weight of L^A (see :func:`ecsv_recon.ttt.losses.anchor_loss`)."""
    lam: float = 0.1
    """lambda: weight of the disparity term inside L^LR and L^T."""
    epochs: int = 20
    lr: float = 1.28e-3
    """Adam learning rate. The paper's 4e-5 moves our compact net little; see
    ``docs/depth_ttt.md`` for the sweep (4e-5 .. 2.56e-3) on KITTI and synthetic GT."""
    lr_schedule: str = "constant"
    """``constant`` (the paper) or ``cosine``: the rate falls from ``lr`` to 0 over all steps
    of all epochs, ``lr * (1 + cos(pi * s / S)) / 2`` at step ``s`` of ``S``."""
    size: tuple[int, int] = (384, 112)
    """Working resolution ``(W, H)``."""
    pairs: str = "consecutive"
    """Temporal pair scheme: ``consecutive`` or ``hierarchical``."""
    pairs_per_step: int = 1
    """Temporal pairs per Adam step: 1 is the paper's step per pair. 2 neighbouring pairs
    cost 3 network passes instead of 4 and take ~0.8x the time, but fitted less well
    (KITTI photometric ratio 0.80 instead of 0.79; see ``docs/depth_ttt.md``)."""
    seed: int = 0
    device: str = "cpu"
    threads: int = 0
    """torch CPU threads during TTT; 0: half the cores this process may use, at least 1. The
    loop runs a background thread (data, right-view pass) beside the main one, and at these
    image sizes a thread per core is faster than more (2-core machine: 1 thread per loop
    thread took 0.65-0.9x the time of torch's default 2). Results are bit-identical for the
    same count only; the previous count is restored afterwards."""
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
    scales: tuple[int, ...] = L.DEFAULT_SCALES
    edge_share: float = 0.05
    """alpha: share of pixels per scale taken as edges (global quantile of D^0's gradients)."""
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

    def validate(self) -> "TTTConfig":
        bad = [x for x in self.losses if x not in LOSS_NAMES]
        if bad:
            raise ConfigError(f"unknown loss(es) {', '.join(bad)}; choose from {', '.join(LOSS_NAMES)}")
        if self.epochs < 0:
            raise ConfigError(f"epochs must be >= 0, not {self.epochs}")
        if self.lr <= 0 or not np.isfinite(self.lr):
            raise ConfigError(f"learning rate must be positive, not {self.lr}")
        if self.rigid_tol < 0 or self.stereo_tol < 0:
            raise ConfigError("rigid_tol and stereo_tol must be >= 0 (0 = check off)")
        if self.threads < 0:
            raise ConfigError(f"threads must be >= 0 (0 = half the cores), not {self.threads}")
        if self.pairs_per_step < 1:
            raise ConfigError("pairs_per_step must be >= 1")
        if not 0 < self.edge_share < 0.5:
            raise ConfigError(f"edge_share must be in (0, 0.5), not {self.edge_share}")
        if self.contrastive not in ("hinge", "squared"):
            raise ConfigError(f"contrastive must be 'hinge' or 'squared', not {self.contrastive!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ConfigError(f"lr_schedule must be 'constant' or 'cosine', not {self.lr_schedule!r}")
        if self.pairs not in ("consecutive", "hierarchical"):
            raise ConfigError(f"pairs must be 'consecutive' or 'hierarchical', not {self.pairs!r}")
        return self

    def key(self) -> str:
        """Hash of the settings that change the result (not the device or the thread count)."""
        d = asdict(self)
        d.pop("device")
        d.pop("threads")
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]


@dataclass
class TTTResult:
    """What :func:`run_ttt` returns.

    ``epochs``: one dict per epoch (``epoch``, ``loss``, ``lr``/``t``/``ms``/``c`` means,
    ``steps``, ``skipped``, ``seconds``). ``d0``: ``(N, H, W)`` float32 initial depth, a
    read-only memory map of ``work_dir/ttt/d0.npy`` (pages load only as they are touched).
    ``state_dict``: the final weights (CPU tensors).
    """

    epochs: list[dict]
    skipped_steps: int
    timings: dict[str, float]
    state_dict: dict
    d0: np.ndarray
    temporal_pairs: list[tuple[int, int]]
    edge_share: dict[int, tuple[float, float]]
    resumed_from: int | None = None
    notes: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------- helpers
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


def ttt_flow_cache(work_dir: str | Path, seq: StereoSequence, cfg: "TTTConfig") -> FlowCache:
    """The flow cache that :func:`run_ttt` with ``cfg`` uses in ``work_dir``."""
    return sequence_flow_cache(work_dir, seq, cfg.size, cfg.flow_preset, cfg.fb_threshold, cfg.flow_scale, cfg.stereo_tol,
                               cfg.lr_sgbm)


def _to_tensor(imgs: np.ndarray, device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2))).to(device).float() / 255.0


def disparity_to_depth_t(disp: torch.Tensor, focal: float, baseline: float, min_disp: float) -> torch.Tensor:
    """``D = f B / max(d, min_disp)`` for ``(B, 1, H, W)`` tensors."""
    return focal * baseline / disp.clamp(min=min_disp)


def predict_right_disparity(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Right-view disparity ``flip(net(flip(R), flip(L)))`` (``(B, 1, H, W)``, pixels, > 0)."""
    return torch.flip(model(torch.flip(right, dims=[-1]), torch.flip(left, dims=[-1])), dims=[-1])


def valid_pose_mask(T_wc: np.ndarray) -> np.ndarray:
    """``(N,)`` True where the pose is finite."""
    return np.all(np.isfinite(T_wc.reshape(len(T_wc), -1)), axis=1)


def _check_poses(T_wc: np.ndarray, n: int) -> np.ndarray:
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.shape != (n, 4, 4):
        raise InputError(f"poses have shape {T_wc.shape}, expected ({n}, 4, 4) for this sequence")
    return T_wc


def weights_fingerprint(model: torch.nn.Module) -> str:
    """Short hash of a model's weights (so caches of D^0 and checkpoints follow the start weights)."""
    h = hashlib.sha1()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def _atomic_torch_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def step_lr(cfg: TTTConfig, step: int, total_steps: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based) of ``total_steps`` (a pure function
    of the step, so a resumed run continues the same schedule)."""
    if cfg.lr_schedule == "cosine" and total_steps > 0:
        return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * step / total_steps))
    return cfg.lr


def _plan_epoch(n: int, tpairs: list[tuple[int, int]], cfg: TTTConfig, rng: np.random.Generator) -> list[tuple[list[int], list[tuple[int, int]], list[int]]]:
    """Steps of one epoch: ``(frames, temporal pairs, frames scored for LR/MS/C)``.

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
        rest = sorted(int(f) for f in range(n) if f not in seen)
        per = cfg.pairs_per_step + 1
        chunks = [rest[k : k + per] for k in range(0, len(rest), per)]
        for c in rng.permutation(len(chunks)) if chunks else []:
            steps.append((chunks[c], [], chunks[c]))
    return steps


# ----------------------------------------------------------------------------- streaming storage
class FrameReader:
    """Working-size uint8 RGB frames ``(H, W, 3)`` read on demand from ``seq`` (resized to
    ``size``; ``None`` keeps the input size), with a small LRU of the last ``capacity`` frames: memory O(capacity), not O(N).
    ``seconds`` accumulates the reading time."""

    def __init__(self, seq: StereoSequence, size: tuple[int, int] | None, capacity: int = 12) -> None:
        self.seq, self.size, self.capacity = seq, size, max(1, capacity)
        self._lru: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.seconds = 0.0

    def pair(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` of frame ``i``."""
        if i in self._lru:
            self._lru.move_to_end(i)
            return self._lru[i]
        t0 = time.perf_counter()
        f = self.seq.frame(i)
        if self.size is None:
            p = (to_rgb(f.left), to_rgb(f.right))
        else:
            p = (to_rgb(resize_image(f.left, self.size)), to_rgb(resize_image(f.right, self.size)))
        self.seconds += time.perf_counter() - t0
        self._lru[i] = p
        while len(self._lru) > self.capacity:
            self._lru.popitem(last=False)
        return p

    def tensors(self, frames: list[int], device) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 3, H, W)`` float tensors in [0, 1] (left, right) of ``frames``."""
        ps = [self.pair(i) for i in frames]
        return _to_tensor(np.stack([p[0] for p in ps]), device), _to_tensor(np.stack([p[1] for p in ps]), device)


class DepthStore:
    """``(N, H, W)`` float32 maps in one uncompressed ``.npy`` file, written in order batch by
    batch and read back frame by frame (a seek and a read, nothing mapped), so neither side
    holds more than a batch. A side file ``<name>.json`` records the run key and the shape;
    it is written after the array, so an interrupted write is never taken as complete."""

    def __init__(self, path: Path, shape: tuple[int, int, int]) -> None:
        self.path = Path(path)
        self.meta_path = self.path.with_suffix(".json")
        self.shape = tuple(int(x) for x in shape)
        self._offset: int | None = None

    def valid(self, key: str) -> bool:
        """True when the stored maps belong to ``key`` and have this shape, complete."""
        try:
            meta = json.loads(self.meta_path.read_text())
            if meta.get("key") != key or tuple(meta.get("shape", ())) != self.shape:
                return False
            off = self._header_offset()
        except (OSError, ValueError, KeyError):
            return False
        n, h, w = self.shape
        return self.path.stat().st_size == off + n * h * w * 4

    def _header_offset(self) -> int:
        if self._offset is None:
            with open(self.path, "rb") as f:
                version = np.lib.format.read_magic(f)
                read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, fortran, dtype = read_header(f)
                if tuple(shape) != self.shape or fortran or dtype != np.dtype("<f4"):
                    raise ValueError(f"{self.path}: unexpected array {shape} {dtype}")
                self._offset = f.tell()
        return self._offset

    def write(self, key: str, batches: Iterator[np.ndarray]) -> None:
        """Write the maps from ``batches`` (each ``(b, H, W)``, in frame order), then the key."""
        n, h, w = self.shape
        self.meta_path.unlink(missing_ok=True)
        self._offset = None
        written = 0
        with atomic_path(self.path) as tmp:
            with open(tmp, "wb") as f:
                np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (n, h, w)})
                for b in batches:
                    b = np.ascontiguousarray(b, dtype="<f4")
                    if b.shape[1:] != (h, w):
                        raise ValueError(f"depth batch of shape {b.shape}, expected (b, {h}, {w})")
                    f.write(b.tobytes())
                    written += len(b)
            if written != n:
                raise ValueError(f"{written} depth maps written, expected {n}")
        atomic_write_text(self.meta_path, json.dumps({"key": key, "shape": list(self.shape)}))

    def read(self, frames: list[int]) -> np.ndarray:
        """``(len(frames), H, W)`` float32 maps of ``frames``."""
        n, h, w = self.shape
        off = self._header_offset()
        out = np.empty((len(frames), h, w), np.float32)
        with open(self.path, "rb") as f:
            for k, i in enumerate(frames):
                f.seek(off + int(i) * h * w * 4)
                out[k] = np.frombuffer(f.read(h * w * 4), "<f4").reshape(h, w)
        return out

    def array(self) -> np.ndarray:
        """All maps as a read-only memory map ``(N, H, W)`` (pages load as they are touched)."""
        return np.load(self.path, mmap_mode="r")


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


@dataclass
class _StepData:
    """The inputs of one TTT step (tensors on the training device)."""

    left: torch.Tensor  # (B, 3, H, W) frames of the step
    right: torch.Tensor
    lr_flow: torch.Tensor | None = None  # (b, H, W, 2) left->right flow of the own frames
    lr_mask: torch.Tensor | None = None  # (b, H, W) bool
    t_flow: torch.Tensor | None = None  # (2P, H, W, 2) temporal flows, i->j then j->i per pair
    t_mask: torch.Tensor | None = None  # (2P, H, W) bool (joint with the LR masks if asked)
    t_Q: torch.Tensor | None = None  # (2P, 4, 4) source camera -> target camera
    d0: torch.Tensor | None = None  # (b, 1, H, W) D^0 of the own frames
    edges: L.EdgeMasks | None = None


def _cpu_count() -> int:
    """CPU cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


# ----------------------------------------------------------------------------- TTT
def run_ttt(
    seq: StereoSequence,
    T_wc: np.ndarray | None,
    model: torch.nn.Module,
    config: TTTConfig,
    work_dir: str | Path,
    progress: Progress | None = None,
    flow_seq: StereoSequence | None = None,
) -> TTTResult:
    """Fine-tune ``model`` in place on ``seq`` with the losses of ``config``.

    Args:
        seq: the stereo sequence (its rig is used, scaled to ``config.size``).
        T_wc: ``(N, 4, 4)`` camera-to-world poses of the left camera (NaN rows = unknown);
            required when ``"t"`` is among the losses.
        model: a backbone (``forward(left, right) -> (B, 1, H, W)`` left disparity).
        config: :class:`TTTConfig`.
        work_dir: run folder; ``flow/`` and ``ttt/`` (D^0, checkpoints) go below it.
        progress: receives ``start("ttt", total_steps)`` and ``advance(loss=...)``.
        flow_seq: the same frames at a higher resolution (e.g. the source of a resized
            sequence), used for the optical flow (:attr:`TTTConfig.flow_scale`); default ``seq``.

    Returns:
        :class:`TTTResult`. An existing checkpoint for the same settings and sequence is
        resumed at the next epoch. A step whose loss or gradient is not finite is skipped
        (no optimiser step) and counted in ``skipped_steps``.
    """
    cfg = config.validate()
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads or max(1, _cpu_count() // 2))
    try:
        return _run_ttt(seq, T_wc, model, cfg, Path(work_dir), progress or NullProgress(), flow_seq)
    finally:
        torch.set_num_threads(previous_threads)


def _run_ttt(seq: StereoSequence, T_wc: np.ndarray | None, model: torch.nn.Module, cfg: TTTConfig, work_dir: Path,
             progress: Progress, flow_seq: StereoSequence | None) -> TTTResult:
    """:func:`run_ttt` with the torch thread count set."""
    device = torch.device(cfg.device)
    n = len(seq)
    if n == 0:
        raise InputError("sequence has no frames", seq.root)
    if "t" in cfg.losses:
        if T_wc is None:
            raise InputError("the temporal loss needs poses (give poses or drop 't' from the losses)", seq.root)
        T_wc = _check_poses(T_wc, n)
    torch.manual_seed(cfg.seed)
    timings: dict[str, float] = {}
    notes: list[str] = []
    W, H = cfg.size
    rig = seq.rig.scaled(W, H)

    # --- preprocessing: flows and masks, computed once into the disk cache (nothing kept)
    frames_io = FrameReader(seq, cfg.size, capacity=2 * (cfg.pairs_per_step + 1) + 2)
    flow_frames = FrameReader(flow_seq if flow_seq is not None else seq, None, capacity=4)
    if len(flow_frames.seq) != n:
        raise ValueError(f"flow_seq has {len(flow_frames.seq)} frames, the sequence {n}")
    t0 = time.perf_counter()
    cache = ttt_flow_cache(work_dir, seq, cfg)
    lr_masks = "lr" in cfg.losses or "a" in cfg.losses  # L^A acts where the left-right flow has no match
    need_lr = lr_masks or ("t" in cfg.losses and cfg.joint_mask)
    tpairs: list[tuple[int, int]] = []
    if "t" in cfg.losses:
        ok = valid_pose_mask(T_wc)
        all_pairs = make_pairs(n, cfg.pairs)
        tpairs = [(i, j) for i, j in all_pairs if ok[i] and ok[j]]
        if len(tpairs) < len(all_pairs):
            notes.append(f"{len(all_pairs) - len(tpairs)} temporal pair(s) dropped: a frame has no pose")
    precompute_flows(cache, flow_frames.pair, n, need_lr, tpairs)
    timings["flow_s"] = time.perf_counter() - t0
    timings["flow_cache_hits"] = float(cache.hits)

    def load_flow(key: str, a: int, b: int, side: str) -> PairFlow:
        """One cached pair (recomputed if its file turned out unreadable)."""
        pf = cache.load(key, (H, W))
        if pf is None:
            img_b = flow_frames.pair(b)[1] if side == "lr" else flow_frames.pair(b)[0]
            pf = cache.put(key, flow_frames.pair(a)[0], img_b)
        return pf

    f_l, f_r, base = float(rig.K_left[0, 0]), float(rig.K_right[0, 0]), rig.baseline

    # --- D^0 (frozen, on disk, predicted a batch at a time) and the edge thresholds
    model.eval()
    run_key = f"{cfg.key()}|{weights_fingerprint(model)}|{seq.root}|{n}"
    ttt_dir = work_dir / "ttt"
    d0_store = DepthStore(ttt_dir / "d0.npy", (n, H, W))
    t0 = time.perf_counter()
    if not d0_store.valid(run_key):

        def d0_batches(batch: int = 4) -> Iterator[np.ndarray]:
            with torch.no_grad():
                for b0 in range(0, n, batch):
                    fr = list(range(b0, min(b0 + batch, n)))
                    il, ir = frames_io.tensors(fr, device)
                    disp0 = model(il, ir)
                    yield disparity_to_depth_t(disp0, f_l, base, cfg.min_disparity)[:, 0].cpu().numpy().astype(np.float32)

        d0_store.write(run_key, d0_batches())
    timings["d0_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    thr = streaming_edge_thresholds(d0_store.read, n, cfg.scales, cfg.edge_share, cfg.ms_alpha_floor, cfg.c_alpha_floor)
    edge_share = streaming_edge_share(d0_store.read, n, thr)
    timings["edges_s"] = time.perf_counter() - t0

    def q_tensor(i: int, j: int) -> torch.Tensor:
        """``Q_ji = inv(T_wc[j]) @ T_wc[i]``: camera ``i`` -> camera ``j``."""
        return torch.as_tensor(np.linalg.inv(T_wc[j]) @ T_wc[i], dtype=torch.float32, device=device)

    K_l = torch.as_tensor(rig.K_left, dtype=torch.float32, device=device)[None]
    K_r = torch.as_tensor(rig.K_right, dtype=torch.float32, device=device)[None]
    T_rl = torch.as_tensor(rig.T_rl, dtype=torch.float32, device=device)[None]

    d0_losses = any(x in cfg.losses for x in ("ms", "c", "a"))  # the frame losses that read D^0

    def load_step(frames: list[int], group: list[tuple[int, int]], own: list[int]) -> _StepData:
        """Everything one step reads: its frames, flows and masks, D^0 and edge masks."""
        left, right = frames_io.tensors(frames, device)
        lr_pf: dict[int, PairFlow] = {}

        def lr_of(f: int) -> PairFlow:
            if f not in lr_pf:
                lr_pf[f] = load_flow(cache.key_lr(f), f, f, "lr")
            return lr_pf[f]

        data = _StepData(left, right)
        need_d0 = (bool(group) and cfg.rigid_tol > 0) or (bool(own) and d0_losses)
        d0_step = torch.from_numpy(d0_store.read(frames))[:, None].to(device) if need_d0 else None
        at = {f: k for k, f in enumerate(frames)}
        if lr_masks and own:
            data.lr_flow = torch.from_numpy(np.stack([lr_of(f).flow_ab for f in own])).to(device)
            data.lr_mask = torch.from_numpy(np.stack([lr_of(f).mask_ab for f in own])).to(device)
        if group:
            fls, mks, Qs = [], [], []
            for i, j in group:
                pf = load_flow(cache.key_t(i, j), i, j, "t")
                m_ij, m_ji = pf.mask_ab, pf.mask_ba
                if cfg.joint_mask:
                    m_ij = m_ij & lr_of(i).mask_ab
                    m_ji = m_ji & lr_of(j).mask_ab
                fls += [pf.flow_ab, pf.flow_ba]
                mks += [m_ij, m_ji]
                Qs += [q_tensor(i, j), q_tensor(j, i)]
            data.t_flow = torch.from_numpy(np.stack(fls)).to(device)
            data.t_mask = torch.from_numpy(np.stack(mks)).to(device)
            data.t_Q = torch.stack(Qs)
            if cfg.rigid_tol > 0:
                d0_src = d0_step[[at[a] for i, j in group for a in (i, j)]]
                data.t_mask &= rigid_flow_agreement(d0_src, data.t_flow, K_l, data.t_Q, cfg.rigid_tol)
        if own and d0_losses:
            data.d0 = d0_step[[at[f] for f in own]]
            data.edges = L.edge_masks(data.d0, thr)
        return data

    # --- optimiser, resume
    optim = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ckpt_path = ttt_dir / "checkpoint.pt"
    ckpt_key = run_key
    history: list[dict] = []
    start_epoch = 0
    resumed_from = None
    skipped_total = 0
    if ckpt_path.is_file():
        try:
            ck = torch.load(ckpt_path, map_location=device, weights_only=False)
        except Exception:  # an unreadable checkpoint is ignored and overwritten
            ck = None
        if ck is not None and ck.get("key") == ckpt_key:
            model.load_state_dict(ck["model"])
            optim.load_state_dict(ck["optim"])
            history = list(ck["history"])
            start_epoch = int(ck["epoch"]) + 1
            skipped_total = int(ck.get("skipped", 0))
            resumed_from = start_epoch
    rng_plan = [np.random.default_rng([cfg.seed, e]) for e in range(cfg.epochs)]
    plans = [_plan_epoch(n, tpairs, cfg, r) for r in rng_plan]
    total = sum(len(p) for p in plans[start_epoch:])
    all_steps = sum(len(p) for p in plans)
    global_step = sum(len(p) for p in plans[:start_epoch])
    progress.start("ttt", total=total)
    t_train = time.perf_counter()
    params = [p for p in model.parameters() if p.requires_grad]

    def right_view_target(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():  # grad mode is per thread
            return predict_right_disparity(model, left, right)

    # One background thread reads the next step's data and computes the right-view targets
    # while this step's forward and backward pass run (the weights only change after both).
    prefetch = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ttt-prefetch")
    try:
        for epoch in range(start_epoch, cfg.epochs):
            torch.manual_seed(cfg.seed * 1000 + epoch)
            te = time.perf_counter()
            sums = {k: 0.0 for k in ("loss", *LOSS_NAMES)}
            counts = {k: 0 for k in sums}
            skipped = 0
            plan = plans[epoch]
            nxt = prefetch.submit(load_step, *plan[0]) if plan else None
            for k_step, (frames, group, own) in enumerate(plan):
                data = nxt.result()
                idx = {f: k for k, f in enumerate(frames)}
                own_idx = [idx[f] for f in own]
                step_l, step_r = data.left, data.right
                right_job = None
                if "lr" in cfg.losses and own and not cfg.right_view_grad:
                    # the right-view target (no gradient) runs beside this step's forward pass
                    right_job = prefetch.submit(right_view_target, step_l[own_idx], step_r[own_idx])
                nxt = prefetch.submit(load_step, *plan[k_step + 1]) if k_step + 1 < len(plan) else None
                disp = model(step_l, step_r)
                depth = disparity_to_depth_t(disp, f_l, base, cfg.min_disparity)
                terms: dict[str, list[torch.Tensor]] = {k: [] for k in LOSS_NAMES}
                if "lr" in cfg.losses and own:
                    if right_job is not None:
                        disp_r = right_job.result()
                    else:
                        disp_r = predict_right_disparity(model, step_l[own_idx], step_r[own_idx])
                    depth_r = disparity_to_depth_t(disp_r, f_r, base, cfg.min_disparity)
                    b = len(own)
                    pt = L.pair_loss(depth[own_idx], depth_r, data.lr_flow, data.lr_mask, K_l.expand(b, 3, 3),
                                     K_r.expand(b, 3, 3), T_rl.expand(b, 4, 4), cfg.lam)
                    terms["lr"].append(pt.loss)
                if group:
                    src = [idx[a_] for i, j in group for a_ in (i, j)]
                    tgt = [idx[c_] for i, j in group for c_ in (j, i)]
                    b = len(src)
                    pt = L.pair_loss(depth[src], depth[tgt], data.t_flow, data.t_mask, K_l.expand(b, 3, 3),
                                     K_l.expand(b, 3, 3), data.t_Q, cfg.lam)
                    terms["t"].append(pt.loss)
                if own and d0_losses:
                    d0_own, em = data.d0, data.edges
                    d_own = depth[own_idx]
                    if "ms" in cfg.losses:
                        terms["ms"].append(L.ms_gradient_loss(d_own, d0_own, em))
                    if "c" in cfg.losses:
                        terms["c"].append(L.contrastive_loss(d_own, em, thr, cfg.contrastive))
                    if "a" in cfg.losses:
                        terms["a"].append(L.anchor_loss(d_own, d0_own, ~data.lr_mask, f_l))
                weights = {"lr": cfg.w_lr, "t": cfg.w_t, "ms": cfg.w_ms, "c": cfg.w_c, "a": cfg.w_a}
                loss = depth.new_zeros(())
                parts = {}
                for k, v in terms.items():
                    if v:
                        m = torch.cat(v).mean()
                        parts[k] = m
                        loss = loss + weights[k] * m
                optim.zero_grad(set_to_none=True)
                ok = bool(torch.isfinite(loss)) and loss.requires_grad
                if ok:
                    loss.backward()
                    ok = all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params)
                if ok:
                    for group_ in optim.param_groups:
                        group_["lr"] = step_lr(cfg, global_step, all_steps)
                    optim.step()
                    sums["loss"] += float(loss.detach()); counts["loss"] += 1
                    for k, v in parts.items():
                        sums[k] += float(v.detach()); counts[k] += 1
                else:
                    optim.zero_grad(set_to_none=True)
                    skipped += 1
                global_step += 1
                progress.advance(1, epoch=epoch + 1, loss=float(loss.detach()) if ok else float("nan"))
            rec = {"epoch": epoch + 1, "steps": len(plans[epoch]), "skipped": skipped, "seconds": time.perf_counter() - te}
            for k in sums:
                rec[k] = sums[k] / counts[k] if counts[k] else None
            history.append(rec)
            skipped_total += skipped
            _atomic_torch_save(
                {"key": ckpt_key, "epoch": epoch, "model": model.state_dict(), "optim": optim.state_dict(),
                 "history": history, "skipped": skipped_total},
                ckpt_path,
            )
    finally:
        prefetch.shutdown(wait=True, cancel_futures=True)
    progress.end()
    timings["train_s"] = time.perf_counter() - t_train
    timings["read_frames_s"] = frames_io.seconds
    if skipped_total:
        progress.warn(f"{skipped_total} TTT step(s) skipped: non-finite loss or gradient")
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return TTTResult(history, skipped_total, timings, state, d0_store.array(), tpairs, edge_share, resumed_from, notes)


# ----------------------------------------------------------------------------- inference
@torch.no_grad()
def predict_depth(model: torch.nn.Module, left: np.ndarray, right: np.ndarray, rig: StereoRig, device: str = "cpu",
                  min_disparity: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Metric depth of one stereo pair.

    Args:
        left, right: uint8 images (grey or RGB) of any size; they are resized to the
            size of ``rig``. ``rig``: the rig at the working resolution.

    Returns:
        ``(depth, disparity)``, each ``(H, W)`` float32 at the working resolution:
        ``depth = f * B / d`` in metres, ``d`` the left disparity in pixels of the resized image.
    """
    model.eval()
    size = (rig.width, rig.height)
    dev = torch.device(device)
    l = _to_tensor(to_rgb(resize_image(left, size))[None], dev)
    r = _to_tensor(to_rgb(resize_image(right, size))[None], dev)
    d = model(l, r)
    depth = disparity_to_depth_t(d, rig.focal, rig.baseline, min_disparity)
    return depth[0, 0].cpu().numpy().astype(np.float32), d[0, 0].cpu().numpy().astype(np.float32)


def infer_depth(
    model: torch.nn.Module,
    seq: StereoSequence,
    size: tuple[int, int] = (384, 112),
    rig: StereoRig | None = None,
    device: str = "cpu",
    min_disparity: float = 0.05,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Metric depth of every frame at the working resolution (:func:`predict_depth`).

    Args:
        model: a backbone; ``seq``: the sequence; ``size``: ``(W, H)``.
        rig: the rig at full resolution (default ``seq.rig``); it is scaled to ``size``.

    Yields:
        ``(depth, disparity)`` per frame, each ``(H, W)`` float32.
    """
    rig = (rig or seq.rig).scaled(*size)
    for i in range(len(seq)):
        f = seq.frame(i)
        yield predict_depth(model, f.left, f.right, rig, device, min_disparity)
